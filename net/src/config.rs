//! The network's shape ([`ModelConfig`]): which head, how wide, whether it
//! reads a context. A job's settings carry it under `[learner.model]`, and
//! a checkpoint stores it so that a reader rebuilds the same network.

use serde::{Deserialize, Serialize};

use crate::gnn::GnnConfig;

/// The network's shape. Every field has a documented default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Hidden layer widths of the Q-network's MLP (ReLU between layers;
    /// under the `film` head, its trunk). Default `[256, 256]`
    /// (CHANGELOG.md: `learner.model.hidden` 2×128 → 2×256).
    pub hidden: Vec<usize>,
    /// Transitions of history the context GRU reads (Sec. IV-A, as in
    /// Meta-Q-Learning; zero-padded at an episode's start). 0 turns the
    /// context off. Default 8.
    pub context_len: usize,
    /// The context z's size (the GRU's hidden size). Default 32.
    pub context_dim: usize,
    /// How the last layer becomes Q-values. Default `film`, the factored
    /// network for sensor and LPOPL features; the privileged planner
    /// features go with `gated` (configs/planner.toml).
    pub head: Head,
    /// Whether the gated head has its per-action residual u_a, for
    /// dynamics distances cannot capture. Default false: it adds noise to
    /// the moves' order (CHANGELOG.md: the gated head).
    pub residual: bool,
    /// What the gated head's weights are computed from. Default `task`.
    pub gate_inputs: GateInputs,
    /// Whether each gated weight takes the sign of its goals' gains
    /// (softplus of the MLP's output times that sign): a goal that moves
    /// the task on can only make nearing it better, one that fails the
    /// task only worse. Default true.
    pub signed: bool,
    /// Whether the gated head takes, of a row's chains that move the task
    /// on, the best one's term (with signed weights) rather than their
    /// sum: summed, two orders of a conjunction's goals pull towards
    /// different goals and can leave a cell in between the best. Default
    /// true.
    pub chain_max: bool,
    /// How the chain slots are weighed. Default `shared`.
    pub chain_weights: ChainWeights,
    /// With sensor features, whether the gated head learns each
    /// proposition's move values from its view (one network shared by the
    /// propositions, [`Sensed`](crate::Sensed)); otherwise sensor features
    /// get the plain head. Default false: it learned less than the plain
    /// head (CHANGELOG.md: sensor features and `sensed`).
    pub sensed: bool,
    /// Under the `film` head, the hidden width of the small network that
    /// turns the sub-task's encoding into each trunk unit's scale and
    /// shift. Default 64.
    pub film_hidden: usize,
    /// Under the `film` head, widths of hidden layers between the
    /// modulated trunk and the actions' outputs (they run once per
    /// transition and sub-task). Default none.
    pub joint: Vec<usize>,
    /// Under the `film` head, a graph network over the sub-task's syntax
    /// tree in place of the task network's encoding input (GNN_prog; the
    /// run's `encoding` must be `graph`). Default none.
    pub gnn: Option<GnnConfig>,
}

/// How the gated head weighs a row's three-goal chains.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ChainWeights {
    /// Two weights for all of a row's chains: one for those that move the
    /// task on, one for those that fail it. A slot's place says nothing
    /// about its chain (slots follow the chains' order in the proposition
    /// list, which differs from class to class), so with one weight each
    /// the maximum picks the chain whose route is best.
    #[default]
    Shared,
    /// One weight per slot.
    Slot,
}

/// What the MLP under the gated head reads.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GateInputs {
    /// The sub-task's encoding and the context: the weights say how a
    /// sub-task values its goals, the same on every map, and the cell
    /// enters only through the distances they weigh. What a model trained
    /// on one map needs to act on another.
    #[default]
    Task,
    /// The observation (without route values) as well.
    Full,
}

/// The Q-network's output head.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Head {
    /// One output per action ([`Plain`](crate::Plain)).
    Plain,
    /// A baseline b, a weight w_p per proposition, a weight w_pq per pair
    /// when the observation has route values, and a residual u_a per
    /// action: Q(s, a) = b + Σ_p w_p · m_p(s, a) + Σ_pq w_pq · r_pq(s, a) +
    /// u_a, where m_p(s, a) is the observation's value of the cell action a
    /// leads to for reaching p, and r_pq(s, a) for reaching q through p
    /// ([`MoveValues`](crate::MoveValues)). Reaching p alone is then Q =
    /// m_p exactly, a sub-task's Q is the next goals' values scaled by what
    /// follows them, and one weight learnt anywhere orders the moves
    /// everywhere on the map. A weight is masked to 0 unless its goals move
    /// the sub-task (a nonzero gain in the encoding).
    /// The residual (for what distances alone miss: detours around what a
    /// task forbids, slips) starts at zero, so it adds no noise to that
    /// order until the data asks for it.
    /// Where the observation has no such values (LPOPL's features) it is
    /// the plain head ([`Gated`](crate::Gated)).
    Gated,
    /// Feature-wise modulation (FiLM): a trunk (`hidden`) over the
    /// observation and the context, run once per transition; a small
    /// network over the sub-task's encoding, run once per class, gives
    /// each trunk unit a scale and a shift; the modulated units (then
    /// `joint` layers) give one output per action. Only the modulation
    /// and the last layers run once per (transition, sub-task) row
    /// ([`Film`](crate::Film)).
    #[default]
    Film,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            hidden: vec![256, 256],
            context_len: 8,
            context_dim: 32,
            head: Head::Film,
            residual: false,
            gate_inputs: GateInputs::Task,
            signed: true,
            chain_max: true,
            chain_weights: ChainWeights::Shared,
            sensed: false,
            film_hidden: 64,
            joint: Vec::new(),
            gnn: None,
        }
    }
}

impl ModelConfig {
    /// Whether the network reads a context.
    pub fn has_context(&self) -> bool {
        self.context_len > 0 && self.context_dim > 0
    }

    /// The context z's width in a network's input: `context_dim` with a
    /// context, else 0.
    pub fn context_width(&self) -> usize {
        if self.has_context() {
            self.context_dim
        } else {
            0
        }
    }

    /// The gated head's outputs for `chains` chain slots.
    pub(crate) fn chain_outputs(&self, chains: usize) -> usize {
        match (chains, self.chain_weights) {
            (0, _) => 0,
            (_, ChainWeights::Shared) => 2,
            (n, ChainWeights::Slot) => n,
        }
    }
}
