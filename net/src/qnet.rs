//! The task-conditioned Q-network Q(s, a, z; θ) (Sec. IV-A–B): one θ for
//! every sub-task, fed the observation, the sub-task's encoding and the
//! context z. [`QNet`] is one of three heads ([`Plain`], [`Gated`],
//! [`Film`]), each its own file, and an optional [`Context`].

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::batch::Groups;
use crate::config::{GateInputs, Head, ModelConfig};
use crate::context::Context;
use crate::dims::Dims;
use crate::film::Film;
use crate::gated::Gated;
use crate::plain::Plain;

/// Q(s, a, z; θ).
#[derive(Clone, Debug)]
pub struct QNet {
    head: HeadNet,
    context: Option<Context>,
    cfg: ModelConfig,
    dims: Dims,
}

/// Which head a network has.
#[derive(Clone, Debug)]
enum HeadNet {
    Plain(Plain),
    Gated(Gated),
    Film(Film),
}

impl QNet {
    /// Builds the network's layers under `vb`.
    pub fn new(dims: Dims, cfg: &ModelConfig, vb: VarBuilder) -> Result<QNet> {
        if let Some(m) = dims.moves
            && let Some(r) = m.routes
            && r + m.props * m.props * dims.actions != dims.obs
        {
            candle_core::bail!("the route values must end the observation");
        }
        let width = QNet::input_width(&dims, cfg);
        let head = match (cfg.head, QNet::gated_moves(&dims, cfg)) {
            (Head::Film, _) => HeadNet::Film(Film::new(width, &dims, cfg, &vb)?),
            (_, Some(moves)) => HeadNet::Gated(Gated::new(width, moves, &dims, cfg, &vb)?),
            // The gated head without per-move values is the plain one.
            (_, None) => HeadNet::Plain(Plain::new(width, &cfg.hidden, &dims, &vb)?),
        };
        Ok(QNet {
            head,
            context: Context::new(&dims, cfg, &vb)?,
            cfg: cfg.clone(),
            dims,
        })
    }

    /// The per-move values a gated head weighs, when `cfg` asks for one
    /// and the observation has them.
    fn gated_moves(dims: &Dims, cfg: &ModelConfig) -> Option<crate::MoveValues> {
        dims.moves
            .filter(|m| cfg.head == Head::Gated && m.props > 0)
    }

    /// The MLP's input width: the observation (without route values, and
    /// not at all under a task-gated head), the encoding, the context.
    pub fn input_width(dims: &Dims, cfg: &ModelConfig) -> usize {
        let z = cfg.context_width();
        if cfg.head == Head::Film {
            return dims.core_obs() + z;
        }
        let task_only =
            QNet::gated_moves(dims, cfg).is_some() && cfg.gate_inputs == GateInputs::Task;
        let obs = if task_only { 0 } else { dims.core_obs() };
        obs + dims.enc + z
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// Its input sizes.
    pub fn dims(&self) -> Dims {
        self.dims
    }

    /// The context z of each sequence in `seq` (batch × context_len ×
    /// context step, oldest first, zeros before an episode's start):
    /// batch × context_dim. `None` without a context.
    pub fn context(&self, seq: &Tensor) -> Result<Option<Tensor>> {
        self.context.as_ref().map(|c| c.forward(seq)).transpose()
    }

    /// Q-values (rows × actions) for rows of [observation ⊕ encoding] and,
    /// with a context, z: one per row, or with `groups` one per
    /// transition.
    pub fn q(&self, x: &Tensor, z: Option<&Tensor>, groups: Option<&Groups>) -> Result<Tensor> {
        let dims = &self.dims;
        let rows = |z: Option<&Tensor>| match (z, groups) {
            (Some(z), Some(g)) => z.index_select(&g.transition, 0).map(Some),
            (z, _) => Ok(z.cloned()),
        };
        match &self.head {
            HeadNet::Film(film) => film.forward(x, z, groups, dims),
            HeadNet::Gated(gated) => gated.forward(x, rows(z)?.as_ref(), dims),
            HeadNet::Plain(plain) => plain.forward(x, rows(z)?.as_ref(), dims),
        }
    }
}
