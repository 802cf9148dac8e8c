//! The update's settings ([`LearnerConfig`], `[learner]` in a job's TOML):
//! the discount, the optimiser's schedule, the batch, the target network,
//! which sub-tasks a transition teaches ([`Relabel`]) and the network
//! ([`ModelConfig`]).

use net::ModelConfig;
use serde::{Deserialize, Serialize};

/// The update's settings. Every field has a documented default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    /// The learner's discount γ. Default 0.95; the paper gives none. Scores
    /// discount at `metric_gamma` whatever this is, and a grid task's
    /// optimal policies do not depend on it; configs/planner.toml keeps
    /// LPOPL's 0.9 (CHANGELOG.md: `learner.gamma` 0.9 → 0.95).
    pub gamma: f64,
    /// Adam's learning rate. Default 3e-4; configs/planner.toml keeps
    /// LPOPL's 1e-4 (CHANGELOG.md: `learner.lr` 1e-4 → 3e-4).
    pub lr: f64,
    /// Adam's ε. Default 1e-8 (Adam's and LPOPL's own): a larger ε, above
    /// gradients this small, turns Adam into plain SGD with a tiny step.
    /// configs/planner.toml keeps 1.5e-4 (CHANGELOG.md: `learner.adam_eps`
    /// 1.5e-4 → 1e-8).
    pub adam_eps: f64,
    /// Updates over which the decayed step size halves: update t uses
    /// lr / (1 + max(0, t − lr_decay_after) / lr_decay), the Robbins–Monro
    /// schedule, which depends on the update's number and not on the run's
    /// length; it keeps a long run's loss from turning up. 0 keeps lr
    /// constant; adaptation keeps its own constant rate. Default 3,000,
    /// after `lr_decay_after` (CHANGELOG.md: the later decay 15,000/3,000).
    pub lr_decay: u64,
    /// Updates made at the full lr before `lr_decay` starts; 0 starts the
    /// decay at once. Default 15,000.
    pub lr_decay_after: u64,
    /// Transitions per update. Default 64, twice LPOPL's (CHANGELOG.md:
    /// `learner.batch_size` 32 → 64).
    pub batch_size: usize,
    /// Sub-tasks updated per transition: 0 means all of Φ̃, otherwise a
    /// random subset of this size per batch. Default 0.
    pub subtasks_per_batch: usize,
    /// Updates between copies of θ into the target network θ⁻. Default 100.
    pub target_sync: u64,
    /// The Huber loss's threshold. Default 1.0.
    pub huber: f32,
    /// Clamp each target y into the range every policy's value of the
    /// row's sub-task φ̃ lies in, known in closed form: the base reward
    /// is 1 at most once, so the unshaped value is in [0, 1], and eq. 2's
    /// potentials add v*(φ̃) and take off at most γᵀv* ≤ 1 where an
    /// episode ends inside a sub-task: [v*(φ̃) − 1, 1 + v*(φ̃)] with them,
    /// [0, 1] without. Default true: the bootstrap cannot then feed on
    /// values no policy has (CHANGELOG.md: `learner.bound_targets = true`).
    pub bound_targets: bool,
    /// Which sub-tasks a transition updates. Default `all` (eq. 4); the
    /// others are the baselines'.
    pub relabel: Relabel,
    /// Whether the `film` network's update is computed by hand, factored
    /// (`net::factored`; its loss and gradients are candle's to 1e-5,
    /// several times faster). Default true; false takes candle's
    /// autograd, the reference. Other networks always take candle's.
    pub factored: bool,
    /// The network.
    pub model: ModelConfig,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        LearnerConfig {
            gamma: 0.95,
            lr: 3e-4,
            adam_eps: 1e-8,
            lr_decay: 3_000,
            lr_decay_after: 15_000,
            batch_size: 64,
            subtasks_per_batch: 0,
            target_sync: 100,
            huber: 1.0,
            bound_targets: true,
            relabel: Relabel::All,
            factored: true,
            model: ModelConfig::default(),
        }
    }
}

/// Which sub-tasks a sampled transition teaches.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Relabel {
    /// Every sub-task of Φ̃ (or a random subset), the simultaneous update
    /// of eq. 4.
    #[default]
    All,
    /// Only the sub-task the actor was solving (no sharing between
    /// sub-tasks: plain DQN over the product with the task's automaton).
    Acting,
    /// Only the acting sub-task, with the network shown the task's whole
    /// formula rather than its progression (no LTL decomposition, as in
    /// Meta-Q-Learning: the context has to tell how far the task got).
    Whole,
}
