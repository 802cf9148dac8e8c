//! The network's input sizes ([`Dims`]), fixed by the world and the
//! encoding, and where in an input row the gated head finds its per-move
//! values ([`MoveValues`]) and the context its steps ([`ContextShape`]).

use serde::{Deserialize, Serialize};

/// Input sizes, fixed by the world and the encoding.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Dims {
    /// Observation features.
    pub obs: usize,
    /// Sub-task encoding length.
    pub enc: usize,
    /// Actions.
    pub actions: usize,
    /// Where the observation holds per-move values (for the gated head).
    #[serde(default)]
    pub moves: Option<MoveValues>,
}

/// Where an observation holds, for each proposition p and action a, the
/// value m_p(s, a) of the cell a leads to for reaching p: at index
/// `offset + p · stride + lead + a`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct MoveValues {
    /// The first proposition's block.
    pub offset: usize,
    /// Propositions.
    pub props: usize,
    /// One proposition's block length.
    pub stride: usize,
    /// Where in a block the first action's value is.
    pub lead: usize,
    /// The input column (observation ⊕ encoding) of the first
    /// proposition's one-step gain in the sub-task encoding, in
    /// the same proposition order: a proposition whose gain is 0 leaves
    /// the sub-task where it is, so its weight is masked to 0. The
    /// encoding's two-step gains follow, pair (p, q) at `gains + props +
    /// p · props + q`.
    pub gains: usize,
    /// Where the observation holds the two-goal route values r_pq(s, a)
    /// (through p, then on to q), pair (p, q)'s action a at `routes + (p ·
    /// props + q) · actions + a`; `None` without them.
    #[serde(default)]
    pub routes: Option<usize>,
    /// Slots of three-goal chain values each row carries after the
    /// encoding (the world's chain values): slot k's sign at
    /// `obs + enc + k · (1 + actions)`, then its value per action. 0:
    /// none.
    #[serde(default)]
    pub chains: usize,
    /// The observation does not hold the values: the network learns them
    /// from what it senses of each proposition ([`Sensed`]).
    #[serde(default)]
    pub sensed: Option<Sensed>,
}

/// A sensor observation's layout (`features = "sensor"`): a wall window
/// of `window` cells at 0, one channel of `window` cells per proposition
/// after it, then a compass of `compass` numbers per proposition. The
/// gated head's m_p(s, ·) is then a learned function of the walls, p's
/// channel and p's compass, one network shared by every proposition:
/// what is learned of heading for one goal holds for every goal.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Sensed {
    /// Cells of the window.
    pub window: usize,
    /// Numbers of one proposition's compass.
    pub compass: usize,
    /// The trunk's hidden width.
    pub hidden: usize,
}

impl Sensed {
    /// One proposition's input to the trunk: walls, its channel, its
    /// compass.
    pub fn input(&self) -> usize {
        2 * self.window + self.compass
    }
}

impl MoveValues {
    /// The gated head's weights: one per proposition, and one per pair
    /// when the observation has route values.
    pub fn weights(&self) -> usize {
        self.props + self.routes.map_or(0, |_| self.props * self.props)
    }
}

impl Dims {
    /// The chain slots a row carries after the encoding (0 without).
    pub fn chain_slots(&self) -> usize {
        self.moves.map_or(0, |m| m.chains)
    }

    /// One input row's length: observation, encoding, chain values.
    pub fn width(&self) -> usize {
        self.obs + self.enc + self.chain_slots() * (1 + self.actions)
    }
}

impl Dims {
    /// The observation's features before its route values (all of them
    /// without): what the MLP and the context read. The route values, the
    /// bulk of a planner observation, only feed the gated head's sum.
    pub fn core_obs(&self) -> usize {
        self.moves.and_then(|m| m.routes).unwrap_or(self.obs)
    }

    /// One context step: core observation, one-hot action, reward.
    pub fn context_step(&self) -> usize {
        self.core_obs() + self.actions + 1
    }

    /// How a context sequence of `len` steps is laid out.
    pub fn context_shape(&self, len: usize) -> ContextShape {
        ContextShape {
            len,
            obs: self.core_obs(),
            actions: self.actions,
        }
    }
}

/// The layout of a context sequence: `len` steps of [the first `obs`
/// observation features, one-hot action (`actions`), reward].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ContextShape {
    /// Steps (0: no context).
    pub len: usize,
    /// Observation features per step.
    pub obs: usize,
    /// Actions.
    pub actions: usize,
}

impl ContextShape {
    /// One step's length.
    pub fn step(&self) -> usize {
        self.obs + self.actions + 1
    }
}
