//! The factored update's view of the network: its parameters in a fixed
//! order and their shapes ([`Spec`]), slices of their storage ([`View`]),
//! and the buffers one pass keeps ([`Pass`], [`Tape`]).

use crate::config::{Head, ModelConfig};
use crate::dims::Dims;
use crate::kernels::{self, SparseRows};

/// A linear layer's place among the parameters (weight at `w`, bias at `w
/// + 1`) and its shape.
#[derive(Clone, Copy, Debug)]
pub(super) struct Lin {
    pub(super) w: usize,
    pub(super) inp: usize,
    pub(super) out: usize,
}

/// The context GRU's place (weight_ih, weight_hh, bias_ih, bias_hh from
/// `at`) and shape.
#[derive(Clone, Copy, Debug)]
pub(super) struct Ctx {
    pub(super) at: usize,
    pub(super) step: usize,
    pub(super) hidden: usize,
    pub(super) len: usize,
}

/// The network's parameters, in a fixed order, and its shape.
#[derive(Clone, Debug)]
pub(super) struct Spec {
    pub(super) names: Vec<String>,
    pub(super) sizes: Vec<usize>,
    /// Observation columns in a batch row, and those the network reads.
    pub(super) obs: usize,
    pub(super) core: usize,
    pub(super) enc: usize,
    pub(super) actions: usize,
    pub(super) ctx: Option<Ctx>,
    pub(super) trunk: Vec<Lin>,
    pub(super) task: [Lin; 2],
    pub(super) out: Lin,
}

impl Spec {
    pub(super) fn new(dims: Dims, cfg: &ModelConfig) -> Option<Spec> {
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

    pub(super) fn width(&self) -> usize {
        self.trunk.last().map_or(0, |l| l.out)
    }
}

/// Rows of a sparse matrix: row i's nonzero entries are `idx`/`val` from
/// `ptr[i]` to `ptr[i + 1]`.
#[derive(Default)]
pub(super) struct Sparse {
    pub(super) ptr: Vec<usize>,
    pub(super) idx: Vec<u32>,
    pub(super) val: Vec<f32>,
}

impl Sparse {
    pub(super) fn clear(&mut self) {
        self.ptr.clear();
        self.ptr.push(0);
        self.idx.clear();
        self.val.clear();
    }

    pub(super) fn push(&mut self, row: &[f32]) {
        kernels::nonzeros(row, &mut self.idx, &mut self.val);
        self.ptr.push(self.idx.len());
    }

    pub(super) fn rows(&self) -> usize {
        self.ptr.len() - 1
    }

    pub(super) fn view(&self) -> SparseRows<'_> {
        SparseRows {
            ptr: &self.ptr,
            idx: &self.idx,
            val: &self.val,
        }
    }
}

/// The parameters of one network, as slices of its variables' storage.
pub(super) struct View<'a> {
    pub(super) p: Vec<&'a [f32]>,
}

impl View<'_> {
    pub(super) fn w(&self, l: Lin) -> &[f32] {
        self.p[l.w]
    }

    pub(super) fn b(&self, l: Lin) -> &[f32] {
        self.p[l.w + 1]
    }
}

/// Weights the sparse products read transposed (input × output), kept
/// per network.
#[derive(Default)]
pub(super) struct Transposed {
    /// The trunk's first layer over the observation.
    pub(super) w0: Vec<f32>,
    /// The GRU's input weights.
    pub(super) ih: Vec<f32>,
}

impl Transposed {
    pub(super) fn fill(&mut self, spec: &Spec, v: &View<'_>) {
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
pub(super) struct Pass {
    /// The context z (transitions × hidden).
    pub(super) z: Vec<f32>,
    /// Each trunk layer's output (transitions × its width).
    pub(super) acts: Vec<Vec<f32>>,
    /// The task network's hidden units (classes × film_hidden), and each
    /// class's scale and shift (classes × 2·width: scale, then shift).
    pub(super) film_hidden: Vec<f32>,
    pub(super) mods: Vec<f32>,
}

/// The GRU's tape for the window of s: per step, the state before it
/// (transitions × hidden), (r, u, c) and the state's products (3 ×
/// hidden each).
#[derive(Default)]
pub(super) struct Tape {
    pub(super) h: Vec<f32>,
    pub(super) ruc: Vec<f32>,
    pub(super) gh: Vec<f32>,
}
