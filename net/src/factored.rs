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
use crate::config::{Head, ModelConfig};
use crate::dims::Dims;
use crate::kernels::{self, FilmGrads, FilmRows, GruStep, RowSel, SparseRows, gemm, sum_rows};

/// A linear layer's place among the parameters (weight at `w`, bias at `w
/// + 1`) and its shape.
#[derive(Clone, Copy, Debug)]
struct Lin {
    w: usize,
    inp: usize,
    out: usize,
}

/// The context GRU's place (weight_ih, weight_hh, bias_ih, bias_hh from
/// `at`) and shape.
#[derive(Clone, Copy, Debug)]
struct Ctx {
    at: usize,
    step: usize,
    hidden: usize,
    len: usize,
}

/// The network's parameters, in a fixed order, and its shape.
#[derive(Clone, Debug)]
struct Spec {
    names: Vec<String>,
    sizes: Vec<usize>,
    /// Observation columns in a batch row, and those the network reads.
    obs: usize,
    core: usize,
    enc: usize,
    actions: usize,
    ctx: Option<Ctx>,
    trunk: Vec<Lin>,
    task: [Lin; 2],
    out: Lin,
}

impl Spec {
    fn new(dims: Dims, cfg: &ModelConfig) -> Option<Spec> {
        if cfg.head != Head::Film
            || !cfg.joint.is_empty()
            || cfg.hidden.is_empty()
            || cfg.gnn.is_some()
        {
            return None;
        }
        let mut names = Vec::new();
        let mut sizes = Vec::new();
        let mut lin = |name: &str, inp: usize, out: usize| {
            let w = names.len();
            names.push(format!("{name}.weight"));
            names.push(format!("{name}.bias"));
            sizes.push(inp * out);
            sizes.push(out);
            Lin { w, inp, out }
        };
        let core = dims.core_obs();
        let z = if cfg.has_context() {
            cfg.context_dim
        } else {
            0
        };
        let mut width = core + z;
        let mut trunk = Vec::new();
        for (i, &h) in cfg.hidden.iter().enumerate() {
            trunk.push(lin(&format!("q{i}"), width, h));
            width = h;
        }
        let task = [
            lin("film0", dims.enc, cfg.film_hidden),
            lin("film1", cfg.film_hidden, 2 * width),
        ];
        let out = lin("q_out", width, dims.actions);
        let ctx = cfg.has_context().then(|| {
            let (step, hidden) = (dims.context_step(), cfg.context_dim);
            let at = names.len();
            for (name, size) in [
                ("weight_ih_l0", 3 * hidden * step),
                ("weight_hh_l0", 3 * hidden * hidden),
                ("bias_ih_l0", 3 * hidden),
                ("bias_hh_l0", 3 * hidden),
            ] {
                names.push(format!("context.{name}"));
                sizes.push(size);
            }
            Ctx {
                at,
                step,
                hidden,
                len: cfg.context_len,
            }
        });
        Some(Spec {
            names,
            sizes,
            obs: dims.obs,
            core,
            enc: dims.enc,
            actions: dims.actions,
            ctx,
            trunk,
            task,
            out,
        })
    }

    fn width(&self) -> usize {
        self.trunk.last().map_or(0, |l| l.out)
    }
}

/// Rows of a sparse matrix: row i's nonzero entries are `idx`/`val` from
/// `ptr[i]` to `ptr[i + 1]`.
#[derive(Default)]
struct Sparse {
    ptr: Vec<usize>,
    idx: Vec<u32>,
    val: Vec<f32>,
}

impl Sparse {
    fn clear(&mut self) {
        self.ptr.clear();
        self.ptr.push(0);
        self.idx.clear();
        self.val.clear();
    }

    fn push(&mut self, row: &[f32]) {
        kernels::nonzeros(row, &mut self.idx, &mut self.val);
        self.ptr.push(self.idx.len());
    }

    fn rows(&self) -> usize {
        self.ptr.len() - 1
    }

    fn view(&self) -> SparseRows<'_> {
        SparseRows {
            ptr: &self.ptr,
            idx: &self.idx,
            val: &self.val,
        }
    }
}

/// The parameters of one network, as slices of its variables' storage.
struct View<'a> {
    p: Vec<&'a [f32]>,
}

impl View<'_> {
    fn w(&self, l: Lin) -> &[f32] {
        self.p[l.w]
    }

    fn b(&self, l: Lin) -> &[f32] {
        self.p[l.w + 1]
    }
}

/// Weights the sparse products read transposed (input × output), kept
/// per network.
#[derive(Default)]
struct Transposed {
    /// The trunk's first layer over the observation.
    w0: Vec<f32>,
    /// The GRU's input weights.
    ih: Vec<f32>,
}

impl Transposed {
    fn fill(&mut self, spec: &Spec, v: &View<'_>) {
        let l0 = spec.trunk[0];
        self.w0.resize(spec.core * l0.out, 0.0);
        kernels::transpose(v.w(l0), l0.out, spec.core, l0.inp, &mut self.w0);
        if let Some(c) = spec.ctx {
            self.ih.resize(c.step * 3 * c.hidden, 0.0);
            kernels::transpose(v.p[c.at], 3 * c.hidden, c.step, c.step, &mut self.ih);
        }
    }
}

/// What one network's forward pass over a set of transitions keeps.
#[derive(Default)]
struct Pass {
    /// The context z (transitions × hidden).
    z: Vec<f32>,
    /// Each trunk layer's output (transitions × its width).
    acts: Vec<Vec<f32>>,
    /// The task network's hidden units (classes × film_hidden), and each
    /// class's scale and shift (classes × 2·width: scale, then shift).
    film_hidden: Vec<f32>,
    mods: Vec<f32>,
}

/// The GRU's tape for the window of s: per step, the state before it
/// (transitions × hidden), (r, u, c) and the state's products (3 ×
/// hidden each).
#[derive(Default)]
struct Tape {
    h: Vec<f32>,
    ruc: Vec<f32>,
    gh: Vec<f32>,
}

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

    /// The GRU over each transition's windows `offsets[k]..offsets[k] + L`
    /// of the L + 1 steps whose input products are `gi`, from a zero
    /// state, all windows in one product a step: z of window k for
    /// transition i at row k·n + i of `z`. With `tape`, window 0's tape.
    #[allow(clippy::too_many_arguments)]
    fn gru(
        c: Ctx,
        n: usize,
        p: &View<'_>,
        gi: &[f32],
        offsets: &[usize],
        gh: &mut Vec<f32>,
        h: &mut Vec<f32>,
        z: &mut Vec<f32>,
        mut tape: Option<&mut Tape>,
    ) {
        let (hid, g3) = (c.hidden, 3 * c.hidden);
        let rows = offsets.len() * n;
        let (w_hh, b_hh) = (p.p[c.at + 1], p.p[c.at + 3]);
        let state = zeroed(h, rows * hid);
        let next = sized(z, rows * hid);
        if let Some(t) = tape.as_deref_mut() {
            sized(&mut t.h, c.len * n * hid);
            sized(&mut t.ruc, c.len * n * g3);
            sized(&mut t.gh, c.len * n * g3);
        }
        let gh = sized(gh, rows * g3);
        for t in 0..c.len {
            fill_rows(gh, b_hh);
            gemm(
                (rows, g3, hid),
                gh,
                g3,
                true,
                (state, hid, 1),
                (w_hh, 1, hid),
            );
            for (k, &offset) in offsets.iter().enumerate() {
                let (hs, ghs) = (
                    &state[k * n * hid..][..n * hid],
                    &gh[k * n * g3..][..n * g3],
                );
                let step = GruStep {
                    gi: &gi[(offset + t) * g3..],
                    gi_stride: (c.len + 1) * g3,
                    gh: ghs,
                    h: hs,
                    hidden: hid,
                };
                let out = &mut next[k * n * hid..][..n * hid];
                match tape.as_deref_mut().filter(|_| k == 0) {
                    Some(tp) => {
                        tp.h[t * n * hid..][..n * hid].copy_from_slice(hs);
                        tp.gh[t * n * g3..][..n * g3].copy_from_slice(ghs);
                        kernels::gru_step(step, out, Some(&mut tp.ruc[t * n * g3..][..n * g3]));
                    }
                    None => kernels::gru_step(step, out, None),
                }
            }
            state.copy_from_slice(next);
        }
    }

    /// The trunk over the sparse observations `obs` and z, into
    /// `pass.acts`.
    fn trunk(spec: &Spec, p: &View<'_>, wt: &Transposed, obs: &Sparse, n: usize, pass: &mut Pass) {
        pass.acts.resize_with(spec.trunk.len(), Vec::new);
        let (first, rest) = pass.acts.split_at_mut(1);
        let l0 = spec.trunk[0];
        let y = sized(&mut first[0], n * l0.out);
        fill_rows(y, p.b(l0));
        kernels::spmm(obs.view(), RowSel::all(n), &wt.w0, l0.out, y);
        if let Some(c) = spec.ctx {
            gemm(
                (n, l0.out, c.hidden),
                y,
                l0.out,
                true,
                (&pass.z, c.hidden, 1),
                (&p.w(l0)[spec.core..], 1, l0.inp),
            );
        }
        kernels::relu(y);
        let mut prev: &[f32] = &first[0];
        for (l, act) in spec.trunk[1..].iter().zip(rest.iter_mut()) {
            let y = sized(act, n * l.out);
            fill_rows(y, p.b(*l));
            gemm(
                (n, l.out, l.inp),
                y,
                l.out,
                true,
                (prev, l.inp, 1),
                (p.w(*l), 1, l.inp),
            );
            kernels::relu(y);
            prev = y;
        }
    }

    /// Each class's scale (1 + the task network's first half) and shift.
    fn modulation(spec: &Spec, p: &View<'_>, enc: &[f32], classes: usize, pass: &mut Pass) {
        let [t0, t1] = spec.task;
        let f = sized(&mut pass.film_hidden, classes * t0.out);
        fill_rows(f, p.b(t0));
        gemm(
            (classes, t0.out, t0.inp),
            f,
            t0.out,
            true,
            (enc, t0.inp, 1),
            (p.w(t0), 1, t0.inp),
        );
        kernels::relu(f);
        let m = sized(&mut pass.mods, classes * t1.out);
        fill_rows(m, p.b(t1));
        gemm(
            (classes, t1.out, t1.inp),
            m,
            t1.out,
            true,
            (f, t1.inp, 1),
            (p.w(t1), 1, t1.inp),
        );
        let width = t1.out / 2;
        for row in m.chunks_exact_mut(t1.out) {
            for s in &mut row[..width] {
                *s += 1.0;
            }
        }
    }

    /// One network's forward pass over a set of transitions.
    fn pass(&mut self, which: Which, p: &View<'_>, b: &Batch, classes: usize) {
        let spec = &self.spec;
        let n = b.transitions;
        let (pass, wt, obs) = match which {
            Which::OnlineS => (&mut self.pass_s, &self.online_t, &self.obs_s),
            Which::OnlineNext => (&mut self.pass_next, &self.online_t, &self.obs_next),
            Which::TargetNext => (&mut self.pass_target, &self.target_t, &self.obs_next),
        };
        Factored::trunk(spec, p, wt, obs, n, pass);
        match which {
            // θ's scale and shift are those of s.
            Which::OnlineNext => {}
            Which::OnlineS => Factored::modulation(spec, p, &b.encodings, classes, pass),
            // θ⁻'s change only when θ⁻ is written.
            Which::TargetNext => {
                let key = (self.target_epoch, &b.encodings);
                if self.target_mods_of.as_ref().map(|(e, enc)| (*e, enc)) != Some(key) {
                    Factored::modulation(spec, p, &b.encodings, classes, pass);
                    self.target_mods_of = Some((self.target_epoch, b.encodings.clone()));
                }
            }
        }
    }

    /// The GRU's input products of every step, for θ and θ⁻.
    fn input_products(&mut self, o: &View<'_>, t: &View<'_>) {
        let Some(c) = self.spec.ctx else {
            return;
        };
        let rows = self.steps.rows();
        let g3 = 3 * c.hidden;
        for (gi, p, wt) in [
            (&mut self.gi_online, o, &self.online_t),
            (&mut self.gi_target, t, &self.target_t),
        ] {
            let y = sized(gi, rows * g3);
            fill_rows(y, p.p[c.at + 2]);
            kernels::spmm(self.steps.view(), RowSel::all(rows), &wt.ih, g3, y);
        }
    }

    /// Every forward pass, and the targets y.
    fn forward(
        &mut self,
        b: &Batch,
        o: &View<'_>,
        t: &View<'_>,
        gamma: f32,
        bounds: bool,
    ) -> Result<()> {
        let classes = b.encodings.len() / self.spec.enc.max(1);
        self.input_products(o, t);
        if let Some(c) = self.spec.ctx {
            // z for s and s' under θ (with the tape for s), z' under θ⁻.
            let n = b.transitions;
            Factored::gru(
                c,
                n,
                o,
                &self.gi_online,
                &[0, 1],
                &mut self.gh,
                &mut self.h,
                &mut self.z_online,
                Some(&mut self.tape),
            );
            let zs = &self.z_online;
            sized(&mut self.pass_s.z, n * c.hidden).copy_from_slice(&zs[..n * c.hidden]);
            sized(&mut self.pass_next.z, n * c.hidden).copy_from_slice(&zs[n * c.hidden..]);
            Factored::gru(
                c,
                n,
                t,
                &self.gi_target,
                &[1],
                &mut self.gh,
                &mut self.h,
                &mut self.pass_target.z,
                None,
            );
        }
        self.pass(Which::OnlineS, o, b, classes);
        self.pass(Which::OnlineNext, o, b, classes);
        self.pass(Which::TargetNext, t, b, classes);
        let spec = &self.spec;
        let (w, a) = (spec.width(), spec.actions);
        let u = sized(&mut self.u, w);
        let q = sized(&mut self.q, 2 * b.rows * a);
        let (q_online, q_target) = q.split_at_mut(b.rows * a);
        let last = |p: &Pass| -> usize { p.acts.len() - 1 };
        fn rows<'a>(
            h: &'a [f32],
            mods: &'a [f32],
            p: &'a View<'_>,
            out: Lin,
            b: &'a Batch,
        ) -> FilmRows<'a> {
            FilmRows {
                h,
                mods,
                w: p.w(out),
                b: p.b(out),
                transition: &b.transition,
                class: &b.next_class,
            }
        }
        let (hn, ht) = (
            &self.pass_next.acts[last(&self.pass_next)],
            &self.pass_target.acts[last(&self.pass_target)],
        );
        kernels::film_q_rows(rows(hn, &self.pass_s.mods, o, spec.out, b), u, q_online);
        kernels::film_q_rows(
            rows(ht, &self.pass_target.mods, t, spec.out, b),
            u,
            q_target,
        );
        let bounded = bounds && !b.low.is_empty();
        let y = sized(&mut self.y, b.rows);
        for (r, (qo, qt)) in q_online
            .chunks_exact(a)
            .zip(q_target.chunks_exact(a))
            .enumerate()
        {
            // The first of the greatest, as candle's argmax.
            let mut best = 0;
            for (k, &v) in qo.iter().enumerate() {
                if v > qo[best] {
                    best = k;
                }
            }
            let mut v = b.reward[r] + (qt[best] * b.bootstrap[r]) * gamma;
            if bounded {
                v = v.max(b.low[r]).min(b.high[r]);
            }
            y[r] = v;
        }
        Ok(())
    }

    /// The loss, and every gradient into `self.grads`.
    fn backward(&mut self, b: &Batch, o: &View<'_>, huber: f32, classes: usize) -> f32 {
        let spec = self.spec.clone();
        let n = b.transitions;
        let (w, rows) = (spec.width(), b.rows as f32);
        for g in &mut self.grads {
            g.fill(0.0);
        }
        // Rows: the Q-value of the action taken, its loss, and its
        // derivatives, in one pass.
        let last = self.pass_s.acts.len() - 1;
        let hs = &self.pass_s.acts[last];
        self.d_trunk.resize_with(spec.trunk.len(), Vec::new);
        let dh = zeroed(&mut self.d_trunk[last], n * w);
        let dm = zeroed(&mut self.d_mods, classes * 2 * w);
        let u = sized(&mut self.u, w);
        let (gw, rest) = self.grads.split_at_mut(spec.out.w + 1);
        let loss = kernels::film_loss_rows(
            FilmRows {
                h: hs,
                mods: &self.pass_s.mods,
                w: o.w(spec.out),
                b: o.b(spec.out),
                transition: &b.transition,
                class: &b.class,
            },
            &b.action,
            &self.y,
            huber,
            1.0 / rows,
            u,
            FilmGrads {
                dh,
                dmods: dm,
                dw: &mut gw[spec.out.w],
                db: &mut rest[0],
            },
        );
        self.film_backward(o, &b.encodings, classes);
        self.trunk_backward(o, n);
        self.gru_backward(o, n);
        (loss / b.rows as f64) as f32
    }

    /// The task network's gradients from the scale's and shift's.
    fn film_backward(&mut self, o: &View<'_>, enc: &[f32], classes: usize) {
        let [t0, t1] = self.spec.task;
        let dm = &self.d_mods;
        let f = &self.pass_s.film_hidden;
        sum_rows(dm, &mut self.grads[t1.w + 1]);
        gemm(
            (t1.out, t1.inp, classes),
            &mut self.grads[t1.w],
            t1.inp,
            true,
            (dm, 1, t1.out),
            (f, t1.inp, 1),
        );
        let df = sized(&mut self.d_film, classes * t1.inp);
        gemm(
            (classes, t1.inp, t1.out),
            df,
            t1.inp,
            false,
            (dm, t1.out, 1),
            (o.w(t1), t1.inp, 1),
        );
        kernels::relu_backward(df, f);
        sum_rows(df, &mut self.grads[t0.w + 1]);
        gemm(
            (t0.out, t0.inp, classes),
            &mut self.grads[t0.w],
            t0.inp,
            true,
            (df, 1, t0.out),
            (enc, t0.inp, 1),
        );
    }

    /// The trunk's gradients from its output's, and z's into `d_z`.
    fn trunk_backward(&mut self, o: &View<'_>, n: usize) {
        let spec = &self.spec;
        let acts = &self.pass_s.acts;
        for k in (0..spec.trunk.len()).rev() {
            let l = spec.trunk[k];
            let (lower, upper) = self.d_trunk.split_at_mut(k);
            let d = &mut upper[0];
            kernels::relu_backward(d, &acts[k]);
            sum_rows(d, &mut self.grads[l.w + 1]);
            if k > 0 {
                gemm(
                    (l.out, l.inp, n),
                    &mut self.grads[l.w],
                    l.inp,
                    true,
                    (d, 1, l.out),
                    (&acts[k - 1], l.inp, 1),
                );
                let prev = sized(&mut lower[k - 1], n * l.inp);
                gemm(
                    (n, l.inp, l.out),
                    prev,
                    l.inp,
                    false,
                    (d, l.out, 1),
                    (o.w(l), l.inp, 1),
                );
                continue;
            }
            // The observation's part, sparse, through its transpose.
            let gt = zeroed(&mut self.gt, spec.core * l.out);
            kernels::spmm_t(self.obs_s.view(), RowSel::all(n), d, l.out, gt);
            kernels::add_transposed(gt, l.out, spec.core, &mut self.grads[l.w], l.inp);
            if let Some(c) = spec.ctx {
                let z = &self.pass_s.z;
                gemm(
                    (l.out, c.hidden, n),
                    &mut self.grads[l.w][spec.core..],
                    l.inp,
                    true,
                    (d, 1, l.out),
                    (z, c.hidden, 1),
                );
                let dz = sized(&mut self.d_z, n * c.hidden);
                gemm(
                    (n, c.hidden, l.out),
                    dz,
                    c.hidden,
                    false,
                    (d, l.out, 1),
                    (&o.w(l)[spec.core..], l.inp, 1),
                );
            }
        }
    }

    /// The GRU's gradients through its window for s, from z's.
    fn gru_backward(&mut self, o: &View<'_>, n: usize) {
        let Some(c) = self.spec.ctx else {
            return;
        };
        let (hid, g3) = (c.hidden, 3 * c.hidden);
        let w_hh = o.p[c.at + 1];
        let dh = &mut self.d_z;
        let dgi = sized(&mut self.dgi, n * g3);
        let dgh = sized(&mut self.dgh, n * g3);
        let gt = zeroed(&mut self.gt, c.step * g3);
        let [g_ih, g_hh, gb_ih, gb_hh] = &mut self.grads[c.at..c.at + 4] else {
            unreachable!("the GRU has four parameters");
        };
        for t in (0..c.len).rev() {
            let tape_h = &self.tape.h[t * n * hid..][..n * hid];
            kernels::gru_step_backward(
                hid,
                dh,
                &self.tape.ruc[t * n * g3..][..n * g3],
                tape_h,
                &self.tape.gh[t * n * g3..][..n * g3],
                dgi,
                dgh,
            );
            // dh += dgh · W_hh; dW_hh += dghᵀ · h.
            gemm((n, hid, g3), dh, hid, true, (dgh, g3, 1), (w_hh, hid, 1));
            gemm(
                (g3, hid, n),
                g_hh,
                hid,
                true,
                (dgh, 1, g3),
                (tape_h, hid, 1),
            );
            sum_rows(dgh, gb_hh);
            sum_rows(dgi, gb_ih);
            let rows = RowSel {
                first: t,
                stride: c.len + 1,
                count: n,
            };
            kernels::spmm_t(self.steps.view(), rows, dgi, g3, gt);
        }
        kernels::add_transposed(gt, g3, c.step, g_ih, c.step);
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
