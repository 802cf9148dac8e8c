//! The `film` network's update computed by hand, factored: the default
//! network needs many cheap updates, and candle's per-op cost and dense
//! products over mostly-zero inputs made each one several times dearer
//! than its arithmetic.
//!
//! What candle's autograd does row by row, or op by op, this does once per
//! thing it depends on:
//!
//! - per transition: the context GRU and the trunk. The GRU's input
//!   product of a step is computed once and shared by the two windows that
//!   hold it (z for s and z' for s' overlap in all but one step), and the
//!   input is sparse (a window of 0/1 cells, a one-hot action), so the
//!   products over it add only the weight rows of its nonzero entries;
//! - per class: the task network's scale and shift (θ⁻'s kept until θ⁻
//!   is written);
//! - per (transition, sub-task) row only the modulation and the output
//!   row of the action taken, forward and back in one pass over the row,
//!   with no rows × width matrix in memory.
//!
//! The dense products go to the `gemm` crate; every buffer is kept from
//! one update to the next. Its loss and gradients are those of
//! [`QNet::q`](crate::QNet::q) with candle's autograd (tested to 1e-5), so
//! the two paths learn the same. Networks this does not cover (other heads,
//! joint layers) take candle's path.

use candle_core::{CpuStorage, Result, Storage, Tensor};
use candle_nn::VarMap;

use crate::batch::Batch;
use crate::config::ModelConfig;
use crate::dims::Dims;

mod backward;
mod forward;
mod spec;

use self::spec::{Pass, Sparse, Spec, Tape, Transposed, View};

/// The factored update's state: the network's shape, handles on the
/// variables, and buffers kept between updates.
pub struct Factored {
    spec: Spec,
    online: Vec<Tensor>,
    target: Vec<Tensor>,
    /// The transposed weights of θ and θ⁻, and the target epoch θ⁻'s are
    /// of.
    online_t: Transposed,
    target_t: Transposed,
    target_epoch: Option<u64>,
    /// The target epoch and the class encodings θ⁻'s scale and shift in
    /// `pass_target` are of.
    target_mods_of: Option<(Option<u64>, Vec<f32>)>,
    grads: Vec<Vec<f32>>,
    obs_s: Sparse,
    obs_next: Sparse,
    steps: Sparse,
    gi_online: Vec<f32>,
    gi_target: Vec<f32>,
    gh: Vec<f32>,
    h: Vec<f32>,
    /// z of s and of s' under θ, stacked.
    z_online: Vec<f32>,
    pass_s: Pass,
    pass_next: Pass,
    pass_target: Pass,
    tape: Tape,
    y: Vec<f32>,
    q: Vec<f32>,
    u: Vec<f32>,
    d_trunk: Vec<Vec<f32>>,
    d_mods: Vec<f32>,
    d_film: Vec<f32>,
    d_z: Vec<f32>,
    dgi: Vec<f32>,
    dgh: Vec<f32>,
    gt: Vec<f32>,
}

/// `v` as `n` values, whatever they are.
fn sized(v: &mut Vec<f32>, n: usize) -> &mut [f32] {
    v.resize(n, 0.0);
    &mut v[..n]
}

/// `v` as `n` zeros.
fn zeroed(v: &mut Vec<f32>, n: usize) -> &mut [f32] {
    v.clear();
    v.resize(n, 0.0);
    &mut v[..]
}

/// `rows` copies of `b`.
fn fill_rows(y: &mut [f32], b: &[f32]) {
    for row in y.chunks_exact_mut(b.len()) {
        row.copy_from_slice(b);
    }
}

/// The handles of `names` in `vars`, or `None` if one is missing or not a
/// CPU f32 tensor.
fn handles(vars: &VarMap, spec: &Spec) -> Option<Vec<Tensor>> {
    let data = crate::vars::lock(vars);
    spec.names
        .iter()
        .zip(&spec.sizes)
        .map(|(n, &size)| {
            let t = data.get(n)?.as_tensor().clone();
            (t.device().is_cpu() && t.dtype() == candle_core::DType::F32 && t.elem_count() == size)
                .then_some(t)
        })
        .collect()
}

/// Runs `f` on slices of the tensors' storage.
fn with_view<R>(tensors: &[Tensor], f: impl FnOnce(&View<'_>) -> Result<R>) -> Result<R> {
    let guards: Vec<_> = tensors.iter().map(|t| t.storage_and_layout()).collect();
    let mut p = Vec::with_capacity(guards.len());
    for (storage, layout) in &guards {
        let (Storage::Cpu(CpuStorage::F32(data)), Some((a, b))) =
            (&**storage, layout.contiguous_offsets())
        else {
            candle_core::bail!("factored update: a variable is not contiguous CPU f32");
        };
        p.push(&data[a..b]);
    }
    f(&View { p })
}

impl Factored {
    /// The factored update of the network `cfg` over `online` (θ) and
    /// `target` (θ⁻), or `None` where it does not cover that network.
    pub fn new(dims: Dims, cfg: &ModelConfig, online: &VarMap, target: &VarMap) -> Option<Self> {
        let spec = Spec::new(dims, cfg)?;
        let (online, target) = (handles(online, &spec)?, handles(target, &spec)?);
        let grads = spec.sizes.iter().map(|&n| vec![0.0; n]).collect();
        Some(Factored {
            spec,
            online,
            target,
            online_t: Transposed::default(),
            target_t: Transposed::default(),
            target_epoch: None,
            target_mods_of: None,
            grads,
            obs_s: Sparse::default(),
            obs_next: Sparse::default(),
            steps: Sparse::default(),
            gi_online: Vec::new(),
            gi_target: Vec::new(),
            gh: Vec::new(),
            h: Vec::new(),
            z_online: Vec::new(),
            pass_s: Pass::default(),
            pass_next: Pass::default(),
            pass_target: Pass::default(),
            tape: Tape::default(),
            y: Vec::new(),
            q: Vec::new(),
            u: Vec::new(),
            d_trunk: Vec::new(),
            d_mods: Vec::new(),
            d_film: Vec::new(),
            d_z: Vec::new(),
            dgi: Vec::new(),
            dgh: Vec::new(),
            gt: Vec::new(),
        })
    }

    /// The variables' names, in the order of [`Factored::grads`].
    pub fn names(&self) -> &[String] {
        &self.spec.names
    }

    /// The last batch's gradients.
    pub fn grads(&self) -> &[Vec<f32>] {
        &self.grads
    }

    /// The mean Huber TD loss of batch `b` (compact), its gradients by θ
    /// left in [`Factored::grads`]. `target_epoch` names θ⁻'s current
    /// values (it changes whenever θ⁻ is written). `bounds` clamps each
    /// target into the batch's `[low, high]` where it has them.
    pub fn loss_and_grads(
        &mut self,
        b: &Batch,
        gamma: f32,
        huber: f32,
        bounds: bool,
        target_epoch: u64,
    ) -> Result<f32> {
        let spec = self.spec.clone();
        if !b.compact
            || b.x.len() != b.transitions * spec.obs
            || b.next_x.len() != b.x.len()
            || b.encodings.len() % spec.enc.max(1) != 0
        {
            candle_core::bail!(
                "factored update: the batch is not laid out compact for this network"
            );
        }
        let n = b.transitions;
        let classes = b.encodings.len() / spec.enc.max(1);
        if b.class
            .iter()
            .chain(&b.next_class)
            .any(|&c| c as usize >= classes)
            || b.transition.iter().any(|&t| t as usize >= n)
            || b.action.iter().any(|&a| a as usize >= spec.actions)
        {
            candle_core::bail!("factored update: a row's index is out of range");
        }
        self.sparse_inputs(b)?;
        let online = self.online.clone();
        let target = self.target.clone();
        with_view(&target, |t| {
            if self.target_epoch != Some(target_epoch) {
                self.target_t.fill(&spec, t);
                self.target_epoch = Some(target_epoch);
            }
            with_view(&online, |o| {
                self.online_t.fill(&spec, o);
                self.forward(b, o, t, gamma, bounds)?;
                Ok(self.backward(b, o, huber, classes))
            })
        })
    }

    /// The observations and context steps as sparse rows: the context of
    /// s and that of s' share all but one step, so transition i's L + 1
    /// steps are kept once (rows i·(L+1) + t).
    fn sparse_inputs(&mut self, b: &Batch) -> Result<()> {
        if let Some(rows) = &b.sparse {
            return self.take_sparse(b, rows);
        }
        let spec = &self.spec;
        self.obs_s.clear();
        self.obs_next.clear();
        for (s, s2) in
            b.x.chunks_exact(spec.obs)
                .zip(b.next_x.chunks_exact(spec.obs))
        {
            self.obs_s.push(&s[..spec.core]);
            self.obs_next.push(&s2[..spec.core]);
        }
        self.steps.clear();
        if let Some(c) = spec.ctx {
            let window = c.len * c.step;
            if b.context.len() != b.transitions * window || b.next_context.len() != b.context.len()
            {
                candle_core::bail!("factored update: the batch's contexts do not fit the network");
            }
            for (w, w2) in b
                .context
                .chunks_exact(window)
                .zip(b.next_context.chunks_exact(window))
            {
                // The window of s' is that of s moved on by one step.
                if w[c.step..] != w2[..window - c.step] {
                    candle_core::bail!(
                        "factored update: a context of s' is not that of s moved on"
                    );
                }
                for step in w.chunks_exact(c.step) {
                    self.steps.push(step);
                }
                self.steps.push(&w2[window - c.step..]);
            }
        }
        Ok(())
    }

    /// The batch's own sparse rows ([`Batch::sparse`]), checked against
    /// the network's shape.
    fn take_sparse(&mut self, b: &Batch, rows: &crate::batch::SparseRows) -> Result<()> {
        let spec = &self.spec;
        let n = b.transitions;
        let steps = spec.ctx.map_or(0, |c| n * (c.len + 1));
        if rows.rows() != 2 * n + steps || rows.ptr.windows(2).any(|w| w[0] > w[1]) {
            candle_core::bail!("factored update: the batch's sparse rows do not fit the network");
        }
        let widest = |from: usize, to: usize| {
            rows.idx[rows.ptr[from]..rows.ptr[to]]
                .iter()
                .max()
                .map_or(0, |&j| j as usize + 1)
        };
        let step = spec.ctx.map_or(0, |c| c.step);
        if widest(0, 2 * n) > spec.core || widest(2 * n, 2 * n + steps) > step {
            candle_core::bail!("factored update: a sparse row has a column past its input");
        }
        for (into, range) in [
            (&mut self.obs_s, 0..n),
            (&mut self.obs_next, n..2 * n),
            (&mut self.steps, 2 * n..2 * n + steps),
        ] {
            into.clear();
            let base = rows.ptr[range.start];
            into.idx
                .extend_from_slice(&rows.idx[base..rows.ptr[range.end]]);
            into.val
                .extend_from_slice(&rows.val[base..rows.ptr[range.end]]);
            into.ptr.extend(
                rows.ptr[range.start + 1..=range.end]
                    .iter()
                    .map(|p| p - base),
            );
        }
        Ok(())
    }
}

/// Which forward pass.
#[derive(Clone, Copy)]
enum Which {
    /// θ on s, with the tape.
    OnlineS,
    /// θ on s' (for the argmax; shares θ's modulation).
    OnlineNext,
    /// θ⁻ on s'.
    TargetNext,
}
