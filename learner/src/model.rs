//! The task-conditioned Q-network Q(s, a, z; θ) (Sec. IV-A–B): one θ for every
//! sub-task, fed the observation, the sub-task's [encoding](crate::encoding)
//! and the context z.

use candle_core::{D, Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::graph::{Gnn, GnnConfig};
use crate::ops::{Gru, Linear, film_rows, linear, sum_mid};
use serde::{Deserialize, Serialize};

/// The name of the gated head's residual layer, which starts at zero.
pub const RESIDUAL: &str = "q_residual";

/// The network's shape. Every field has a documented default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Hidden layer widths of the Q-network's MLP (ReLU between layers;
    /// under the `film` head, its trunk). Default `[256, 256]`: on home-21
    /// with sensor features 2×128 learned none of the twelve tasks in
    /// 20,000 steps where 2×256 began to.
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
    /// Whether the gated head has its per-action residual u_a. Default
    /// false: on the home world it adds enough noise to the moves' order
    /// to cost a sixth of the tasks (83% against 100% success at 20,000
    /// steps); turn it on for dynamics distances cannot capture.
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
    /// different goals and can leave a cell in between the best (an
    /// untrained network stalled there on the home world's `dishes`, which
    /// the maximum finishes optimally). Default true.
    pub chain_max: bool,
    /// How the chain slots are weighed. Default `shared`.
    pub chain_weights: ChainWeights,
    /// With sensor features, whether the gated head learns each
    /// proposition's move values from its view (one network shared by the
    /// propositions, [`Sensed`]); otherwise sensor features get the plain
    /// head. Default false: on the home world it learned less than the
    /// plain head (docs/results.md, 2026-12-20).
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
    /// One output per action.
    Plain,
    /// A baseline b, a weight w_p per proposition, a weight w_pq per pair
    /// when the observation has route values, and a residual u_a per
    /// action: Q(s, a) = b + Σ_p w_p · m_p(s, a) + Σ_pq w_pq · r_pq(s, a) +
    /// u_a, where m_p(s, a) is the observation's value of the cell action a
    /// leads to for reaching p, and r_pq(s, a) for reaching q through p
    /// ([`MoveValues`]). Reaching p alone is then Q = m_p exactly, a
    /// sub-task's Q is the next goals' values scaled by what follows them,
    /// and one weight learnt anywhere orders the moves everywhere on the
    /// map. A weight is masked to 0 unless its goals move the sub-task (a
    /// nonzero gain in the encoding).
    /// The residual (for what distances alone miss: detours around what a
    /// task forbids, slips) starts at zero, so it adds no noise to that
    /// order until the data asks for it.
    /// Where the observation has no such values (LPOPL's features) it is
    /// the plain head.
    Gated,
    /// Feature-wise modulation (FiLM): a trunk (`hidden`) over the
    /// observation and the context, run once per transition; a small
    /// network over the sub-task's encoding, run once per class, gives
    /// each trunk unit a scale and a shift; the modulated units (then
    /// `joint` layers) give one output per action. Only the modulation
    /// and the last layers run once per (transition, sub-task) row.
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

    /// The gated head's outputs for `chains` chain slots.
    fn chain_outputs(&self, chains: usize) -> usize {
        match (chains, self.chain_weights) {
            (0, _) => 0,
            (_, ChainWeights::Shared) => 2,
            (n, ChainWeights::Slot) => n,
        }
    }
}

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
    /// proposition's one-step gain in the [encoding](crate::encoding), in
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
    /// encoding ([`ChainValues`](crate::ChainValues)): slot k's sign at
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

/// Q(s, a, z; θ).
#[derive(Clone, Debug)]
pub struct QNet {
    layers: Vec<Linear>,
    /// The gated head's per-move values, when it is used.
    moves: Option<MoveValues>,
    /// The gated head's per-action residual.
    residual: Option<Linear>,
    /// The learned per-proposition move values of a sensor observation.
    trunk: Option<[Linear; 2]>,
    gru: Option<Gru>,
    /// The `film` head's task network and joint layers.
    film: Option<Film>,
    cfg: ModelConfig,
    dims: Dims,
}

/// The `film` head's layers beyond the trunk.
#[derive(Clone, Debug)]
struct Film {
    /// Encoding → hidden → (scale, shift) of every trunk unit.
    task: [Linear; 2],
    /// Modulated units → ... → one output per action.
    joint: Vec<Linear>,
    /// The graph network the encoding rows (syntax trees) go through
    /// first, under GNN_prog.
    gnn: Option<Gnn>,
}

/// How a batch's rows share their work: the rows of one transition share
/// its observation and context, those of one class its encoding. With
/// these the `film` head runs its trunk once per transition and its task
/// network once per class; other heads ignore them.
#[derive(Clone, Debug)]
pub struct Groups {
    /// The first row of each transition (transitions); `None` where the
    /// input has one row per transition already (a compact batch).
    pub first: Option<Tensor>,
    /// Each row's transition (rows).
    pub transition: Tensor,
    /// The encoding of every class (classes × encoding) and each row's
    /// class (rows); the `film` head needs them, the others do not.
    pub classes: Option<(Tensor, Tensor)>,
}

/// Linear layers `{prefix}0`, `{prefix}1`, … of `widths` after an input of
/// `width`, and the last one's width.
fn stack(
    mut width: usize,
    widths: &[usize],
    prefix: &str,
    vb: &VarBuilder,
) -> Result<(Vec<Linear>, usize)> {
    let mut layers = Vec::with_capacity(widths.len() + 1);
    for (i, &h) in widths.iter().enumerate() {
        layers.push(linear(width, h, vb.pp(format!("{prefix}{i}")))?);
        width = h;
    }
    Ok((layers, width))
}

/// The context GRU, when the network reads a context.
fn context_gru(dims: &Dims, cfg: &ModelConfig, vb: &VarBuilder) -> Result<Option<Gru>> {
    cfg.has_context()
        .then(|| Gru::new(dims.context_step(), cfg.context_dim, vb.pp("context")))
        .transpose()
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
        let moves = dims
            .moves
            .filter(|m| cfg.head == Head::Gated && m.props > 0);
        if cfg.head == Head::Film {
            return QNet::film(dims, cfg, vb);
        }
        let (mut layers, width) = stack(QNet::input_width(&dims, cfg), &cfg.hidden, "q", &vb)?;
        let (outputs, residual) = match moves {
            // A baseline and one weight per proposition; the per-action
            // residual is its own layer, zero at the start.
            Some(m) => (
                1 + m.weights() + cfg.chain_outputs(m.chains),
                cfg.residual
                    .then(|| linear(width, dims.actions, vb.pp(RESIDUAL)))
                    .transpose()?,
            ),
            None => (dims.actions, None),
        };
        layers.push(linear(width, outputs, vb.pp("q_out"))?);
        let trunk = match moves.and_then(|m| m.sensed) {
            Some(t) => Some([
                linear(t.input(), t.hidden, vb.pp("sensed0"))?,
                linear(t.hidden, dims.actions, vb.pp("sensed1"))?,
            ]),
            None => None,
        };
        let gru = context_gru(&dims, cfg, &vb)?;
        Ok(QNet {
            layers,
            moves,
            residual,
            trunk,
            gru,
            film: None,
            cfg: cfg.clone(),
            dims,
        })
    }

    /// The `film` head's network: the trunk over [core observation, z],
    /// the task network over the encoding, the joint layers.
    fn film(dims: Dims, cfg: &ModelConfig, vb: VarBuilder) -> Result<QNet> {
        if cfg.hidden.is_empty() || cfg.film_hidden == 0 {
            candle_core::bail!("the film head needs a hidden layer and a film_hidden width");
        }
        let (layers, width) = stack(QNet::input_width(&dims, cfg), &cfg.hidden, "q", &vb)?;
        let gnn = match cfg.gnn {
            Some(g) if g.dim() != dims.enc => {
                candle_core::bail!(
                    "the graph network reads trees of {}, not {}",
                    g.dim(),
                    dims.enc
                )
            }
            Some(g) => Some(Gnn::new(g, vb.pp("gnn"))?),
            None => None,
        };
        let task_input = cfg.gnn.map_or(dims.enc, |g| g.hidden);
        let task = [
            linear(task_input, cfg.film_hidden, vb.pp("film0"))?,
            linear(cfg.film_hidden, 2 * width, vb.pp("film1"))?,
        ];
        let (mut joint, width) = stack(width, &cfg.joint, "joint", &vb)?;
        joint.push(linear(width, dims.actions, vb.pp("q_out"))?);
        let gru = context_gru(&dims, cfg, &vb)?;
        Ok(QNet {
            layers,
            moves: None,
            residual: None,
            trunk: None,
            gru,
            film: Some(Film { task, joint, gnn }),
            cfg: cfg.clone(),
            dims,
        })
    }

    /// The MLP's input width: the observation (without route values, and
    /// not at all under a task-gated head), the encoding, the context.
    pub fn input_width(dims: &Dims, cfg: &ModelConfig) -> usize {
        let gated = dims.moves.is_some_and(|m| m.props > 0) && cfg.head == Head::Gated;
        let obs = if gated && cfg.gate_inputs == GateInputs::Task {
            0
        } else {
            dims.core_obs()
        };
        let z = if cfg.has_context() {
            cfg.context_dim
        } else {
            0
        };
        if cfg.head == Head::Film {
            return dims.core_obs() + z;
        }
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

    /// The `film` head's Q-values: the trunk once per transition, the task
    /// network once per class (with `groups`; once per row without).
    fn film_q(
        &self,
        film: &Film,
        x: &Tensor,
        z: Option<&Tensor>,
        groups: Option<&Groups>,
    ) -> Result<Tensor> {
        let obs = match groups.and_then(|g| g.first.as_ref()) {
            Some(first) => x.index_select(first, 0)?,
            None => x.clone(),
        }
        .narrow(1, 0, self.dims.core_obs())?;
        let mut h = match z {
            Some(z) => Tensor::cat(&[&obs, z], D::Minus1)?,
            None => obs.contiguous()?,
        };
        for layer in &self.layers {
            h = layer.forward(&h)?.relu()?;
        }
        let width = h.dim(1)?;
        let [t0, t1] = &film.task;
        // Scale 1 + s, so an untrained task network leaves the trunk's
        // units as they are.
        let modulation = |enc: &Tensor| -> Result<(Tensor, Tensor)> {
            let embedded;
            let enc = match &film.gnn {
                Some(gnn) => {
                    embedded = gnn.forward(enc)?;
                    &embedded
                }
                None => enc,
            };
            let mods = t1.forward(&t0.forward(enc)?.relu()?)?;
            Ok((
                (mods.narrow(1, 0, width)? + 1.0)?,
                mods.narrow(1, width, width)?,
            ))
        };
        let mut h = match groups {
            Some(g) => {
                let Some((encodings, class)) = &g.classes else {
                    candle_core::bail!("the film head needs the rows' classes");
                };
                let (scale, shift) = modulation(encodings)?;
                film_rows(&h, &scale, &shift, &g.transition, class)?
            }
            None => {
                let enc = x.narrow(1, self.dims.obs, self.dims.enc)?.contiguous()?;
                let (scale, shift) = modulation(&enc)?;
                ((h * scale)? + shift)?.relu()?
            }
        };
        let last = film.joint.len() - 1;
        for (i, layer) in film.joint.iter().enumerate() {
            h = layer.forward(&h)?;
            if i < last {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    /// The context z of each sequence in `seq` (batch × context_len ×
    /// context step, oldest first, zeros before an episode's start):
    /// batch × context_dim. `None` without a context.
    pub fn context(&self, seq: &Tensor) -> Result<Option<Tensor>> {
        let Some(gru) = &self.gru else {
            return Ok(None);
        };
        let (batch, steps, _) = seq.dims3()?;
        let mut h = gru.zero_state(batch)?;
        for t in 0..steps {
            h = gru.step(&seq.narrow(1, t, 1)?.squeeze(1)?, &h)?;
        }
        Ok(Some(h))
    }

    /// Q-values (rows × actions) for rows of [observation ⊕ encoding] and,
    /// with a context, z: one per row, or with `groups` one per
    /// transition.
    pub fn q(&self, x: &Tensor, z: Option<&Tensor>, groups: Option<&Groups>) -> Result<Tensor> {
        if let Some(film) = &self.film {
            return self.film_q(film, x, z, groups);
        }
        let z = match (z, groups) {
            (Some(z), Some(g)) => Some(z.index_select(&g.transition, 0)?),
            (z, _) => z.cloned(),
        };
        let z = z.as_ref();
        let core = self.dims.core_obs();
        let task_only = self.moves.is_some() && self.cfg.gate_inputs == GateInputs::Task;
        let mut parts = if task_only {
            vec![x.narrow(1, self.dims.obs, self.dims.enc)?]
        } else if core < self.dims.obs {
            vec![
                x.narrow(1, 0, core)?,
                x.narrow(1, self.dims.obs, self.dims.enc)?,
            ]
        } else {
            vec![x.narrow(1, 0, self.dims.obs + self.dims.enc)?]
        };
        parts.extend(z.cloned());
        let mut h = if parts.len() == 1 {
            parts.pop().expect("one part")
        } else {
            Tensor::cat(&parts, D::Minus1)?
        };
        let last = self.layers.len() - 1;
        let mut features = None;
        for (i, layer) in self.layers.iter().enumerate() {
            if i == last {
                features = Some(h.clone());
            }
            h = layer.forward(&h)?;
            if i < last {
                h = h.relu()?;
            }
        }
        let (Some(m), Some(features)) = (self.moves, features) else {
            return Ok(h);
        };
        let residual = self.residual.as_ref();
        let (rows, actions) = (x.dim(0)?, self.dims.actions);
        // rows × props × actions: learned from what the agent senses, or
        // read from the observation's columns.
        let values = match (&self.trunk, m.sensed) {
            (Some([l0, l1]), Some(t)) => {
                let (w, p) = (t.window, m.props);
                let walls = x
                    .narrow(1, 0, w)?
                    .unsqueeze(1)?
                    .broadcast_as((rows, p, w))?;
                let channels = x.narrow(1, w, p * w)?.reshape((rows, p, w))?;
                let compass = x
                    .narrow(1, w + p * w, p * t.compass)?
                    .reshape((rows, p, t.compass))?;
                let input = Tensor::cat(&[&walls, &channels, &compass], 2)?
                    .reshape((rows * p, t.input()))?;
                l1.forward(&l0.forward(&input)?.relu()?)?
                    .reshape((rows, p, actions))?
            }
            _ => x
                .narrow(1, m.offset, m.props * m.stride)?
                .reshape((rows, m.props, m.stride))?
                .narrow(2, m.lead, actions)?,
        };
        // Only propositions that move the sub-task (gain ≠ 0) can matter:
        // its value depends on the cell only through the distances to them.
        // (Masking also those after which the sub-task goes on, whose own
        // distance is redundant with their routes, was much worse: 30 %
        // zero-shot on home-25 against 70 %, and slower training.)
        let mask = x
            .narrow(1, m.gains, m.props)?
            .ne(0f32)?
            .to_dtype(x.dtype())?;
        let raw = |t: Tensor| -> Result<Tensor> {
            if self.cfg.signed {
                // softplus(t) = relu(t) + ln(1 + e^−|t|), stable.
                t.relu()? + (t.abs()?.neg()?.exp()? + 1.0)?.log()?
            } else {
                Ok(t)
            }
        };
        let mask = if self.cfg.signed {
            x.narrow(1, m.gains, m.props)?.sign()?
        } else {
            mask
        };
        let weights = (raw(h.narrow(1, 1, m.props)?)? * &mask)?.unsqueeze(2)?;
        let mut gated = sum_mid(&values.broadcast_mul(&weights)?)?;
        if let Some(routes) = m.routes {
            // Pair (p, q) matters when p moves the sub-task and q moves
            // what p leaves: a handful of the P² pairs per row. Gather
            // those (their route values and weights) rather than weighing
            // every pair, which would cost P² · actions per row.
            let pairs = m.props * m.props;
            // One contiguous copy (a block per row) and a slice per row:
            // `to_vec2` on the narrowed view walks it element by element.
            let width = m.props + pairs;
            let flat = x
                .narrow(1, m.gains, width)?
                .contiguous()?
                .flatten_all()?
                .to_vec1::<f32>()?;
            let gains: Vec<&[f32]> = flat.chunks_exact(width).collect();
            // Pairs in ascending k = p · props + q, only for p with g[p] ≠ 0.
            let active: Vec<Vec<u32>> = gains
                .iter()
                .map(|g| {
                    (0..m.props)
                        .filter(|&p| g[p] != 0.0)
                        .flat_map(|p| p * m.props..(p + 1) * m.props)
                        .filter(|&k| g[m.props + k] != 0.0)
                        .map(|k| k as u32)
                        .collect()
                })
                .collect();
            let k = active.iter().map(Vec::len).max().unwrap_or(0);
            if k > 0 {
                let mut pair_idx = Vec::with_capacity(rows * k);
                let mut cols = Vec::with_capacity(rows * k * actions);
                let mut valid = Vec::with_capacity(rows * k);
                for (rows_done, a) in active.iter().enumerate() {
                    for slot in 0..k {
                        let pair = a.get(slot).copied();
                        let sign = match (pair, self.cfg.signed) {
                            (None, _) => 0.0,
                            (Some(_), false) => 1.0,
                            (Some(k), true) => {
                                let g = &gains[rows_done];
                                let p = k as usize / m.props;
                                g[p].signum() * g[m.props + k as usize].signum()
                            }
                        };
                        valid.push(sign);
                        let pair = pair.unwrap_or(0);
                        pair_idx.push(pair);
                        let base = (routes + pair as usize * actions) as u32;
                        cols.extend((0..actions as u32).map(|j| base + j));
                    }
                }
                let dev = x.device();
                let cols = Tensor::from_vec(cols, (rows, k * actions), dev)?;
                let pair_idx = Tensor::from_vec(pair_idx, (rows, k), dev)?;
                let valid = Tensor::from_vec(valid, (rows, k), dev)?.to_dtype(x.dtype())?;
                let values = x.gather(&cols, 1)?.reshape((rows, k, actions))?;
                let weights = (raw(h
                    .narrow(1, 1 + m.props, pairs)?
                    .contiguous()?
                    .gather(&pair_idx, 1)?)?
                    * valid)?
                    .unsqueeze(2)?;
                gated = (gated + sum_mid(&values.broadcast_mul(&weights)?)?)?;
            }
        }
        if m.chains > 0 {
            // Each slot: [sign, value per action]; an empty slot's sign is
            // 0, so it adds nothing whatever its weight.
            let block = x
                .narrow(1, self.dims.obs + self.dims.enc, m.chains * (1 + actions))?
                .reshape((rows, m.chains, 1 + actions))?;
            let sign = block.narrow(2, 0, 1)?;
            let sign = if self.cfg.signed { sign } else { sign.abs()? };
            let values = block.narrow(2, 1, actions)?;
            // A row with chains weighs them alone: the nearer goals' terms
            // would pull towards the first goal nearest in one or two
            // steps, which is what the third goal overrules. (Adding the
            // chains to those terms left the greedy policy where it was on
            // craft maps 5 and 6; replacing them lifted map 5 from 0.943
            // to 1.000 after 20,000 steps.)
            let shallow = (1.0 - sum_mid(&sign.abs()?)?.clamp(0f32, 1f32)?)?;
            gated = gated.broadcast_mul(&shallow)?;
            let at = 1 + m.weights();
            let weights = match self.cfg.chain_weights {
                ChainWeights::Slot => raw(h.narrow(1, at, m.chains)?)?
                    .unsqueeze(2)?
                    .broadcast_mul(&sign)?,
                ChainWeights::Shared => {
                    // rows × 1 × 1 each: the weight of the chains that
                    // move the task on (sign +1), and of those that fail
                    // it (−1).
                    let w = raw(h.narrow(1, at, 2)?)?.unsqueeze(2)?;
                    let on = sign.relu()?.broadcast_mul(&w.narrow(1, 0, 1)?)?;
                    let fail = sign.neg()?.relu()?.broadcast_mul(&w.narrow(1, 1, 1)?)?;
                    (on - fail)?
                }
            };
            let terms = values.broadcast_mul(&weights)?;
            gated = if self.cfg.chain_max && self.cfg.signed {
                // Chains that move the task on are alternative orders of
                // its goals: a move is worth what the best one makes of
                // it. Those that fail it are penalties, and add up.
                let best = terms.relu()?.max(1)?;
                let penalties = sum_mid(&terms.minimum(0f32)?)?;
                ((gated + best)? + penalties)?
            } else {
                (gated + sum_mid(&terms)?)?
            };
        }
        let q = gated.broadcast_add(&h.narrow(1, 0, 1)?)?;
        match residual {
            Some(r) => q + r.forward(&features)?,
            None => Ok(q),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    /// The Q-values of one input row, without a context.
    fn q_of(net: &QNet, x: Vec<f32>) -> Vec<f32> {
        let width = x.len();
        let x = Tensor::from_vec(x, (1, width), &Device::Cpu).unwrap();
        net.q(&x, None, None)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    }

    #[test]
    fn the_gated_head_follows_the_moves_of_the_propositions_that_matter() {
        // Observation: two propositions' blocks [γ^d, m(up), m(right),
        // m(down), m(left)]; encoding: [g(φ), gain(p0), gain(p1)].
        let dims = Dims {
            obs: 10,
            enc: 3,
            actions: 4,
            moves: Some(MoveValues {
                offset: 0,
                props: 2,
                stride: 5,
                lead: 1,
                gains: 11,
                routes: None,
                chains: 0,
                sensed: None,
            }),
        };
        let cfg = ModelConfig {
            hidden: vec![],
            context_len: 0,
            context_dim: 0,
            head: Head::Gated,
            residual: false,
            gate_inputs: GateInputs::Full,
            signed: false,
            chain_max: true,
            chain_weights: ChainWeights::Shared,
            sensed: false,
            film_hidden: 64,
            joint: vec![],
            gnn: None,
        };
        let mut vars = VarMap::new();
        let dev = Device::Cpu;
        let net = QNet::new(dims, &cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
        // Baseline 0.5, both weights 1, whatever the input.
        vars.set_one(
            "q_out.weight",
            Tensor::zeros((3, 13), DType::F32, &dev).unwrap(),
        )
        .unwrap();
        vars.set_one(
            "q_out.bias",
            Tensor::new(&[0.5f32, 1.0, 1.0], &dev).unwrap(),
        )
        .unwrap();
        let m0 = [0.9f32, 0.81, 0.729, 0.81];
        let m1 = [0.5f32, 0.2, 0.3, 0.1];
        let row = |gains: [f32; 2]| {
            let mut x = vec![0.9];
            x.extend(m0);
            x.push(0.4);
            x.extend(m1);
            x.extend([0.9, gains[0], gains[1]]);
            q_of(&net, x)
        };
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
        // Only p0 moves the sub-task: Q = 0.5 + m0, p1's distances ignored.
        let want: Vec<f32> = m0.iter().map(|m| 0.5 + m).collect();
        assert!(close(&row([1.0, 0.0]), &want));
        // Both move it (a failing step counts too): Q = 0.5 + m0 + m1.
        let want: Vec<f32> = m0.iter().zip(m1).map(|(a, b)| 0.5 + a + b).collect();
        assert!(close(&row([1.0, -1.0]), &want));
    }

    #[test]
    fn sensed_move_values_are_one_network_over_each_propositions_view() {
        // A sensor observation of a 1-cell window: [wall, chan p0, chan
        // p1, compass p0 (2), compass p1 (2)]; encoding [g, gain(p0),
        // gain(p1)].
        let dims = Dims {
            obs: 7,
            enc: 3,
            actions: 4,
            moves: Some(MoveValues {
                offset: 0,
                props: 2,
                stride: 0,
                lead: 0,
                gains: 8,
                routes: None,
                chains: 0,
                sensed: Some(Sensed {
                    window: 1,
                    compass: 2,
                    hidden: 8,
                }),
            }),
        };
        let cfg = ModelConfig {
            hidden: vec![16],
            context_len: 0,
            context_dim: 0,
            head: Head::Gated,
            ..ModelConfig::default()
        };
        let vars = VarMap::new();
        let dev = Device::Cpu;
        let net = QNet::new(dims, &cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
        // The MLP reads the task only; the trunk reads [wall, chan, compass].
        assert_eq!(QNet::input_width(&dims, &cfg), 3);
        let row = |p0: [f32; 3], p1: [f32; 3], gains: [f32; 2]| {
            let x = vec![
                0.0, p0[0], p1[0], p0[1], p0[2], p1[1], p1[2], 0.9, gains[0], gains[1],
            ];
            q_of(&net, x)
        };
        let (near, far) = ([1.0, 0.0, 0.0], [0.0, 0.5, -0.5]);
        // Only p0 moves the sub-task: what is sensed of p1 does not matter.
        assert_eq!(row(near, far, [1.0, 0.0]), row(near, near, [1.0, 0.0]));
        assert_ne!(row(near, far, [1.0, 0.0]), row(far, far, [1.0, 0.0]));
        // One network for both goals: [wall, channel, compass] → hidden →
        // a value per action.
        let data = vars.data().lock().unwrap();
        assert_eq!(data["sensed0.weight"].dims(), [8, 4]);
        assert_eq!(data["sensed1.weight"].dims(), [4, 8]);
    }

    #[test]
    fn route_weights_count_only_pairs_whose_both_goals_move_the_sub_task() {
        // Observation: two propositions' blocks of 5, then the four pairs'
        // route values; encoding: [g, gain(p0), gain(p1), gain(p, q) × 4].
        let dims = Dims {
            obs: 26,
            enc: 7,
            actions: 4,
            moves: Some(MoveValues {
                offset: 0,
                props: 2,
                stride: 5,
                lead: 1,
                gains: 27,
                routes: Some(10),
                chains: 0,
                sensed: None,
            }),
        };
        let cfg = ModelConfig {
            hidden: vec![],
            context_len: 0,
            context_dim: 0,
            head: Head::Gated,
            residual: false,
            gate_inputs: GateInputs::Full,
            signed: false,
            chain_max: true,
            chain_weights: ChainWeights::Shared,
            sensed: false,
            film_hidden: 64,
            joint: vec![],
            gnn: None,
        };
        let mut vars = VarMap::new();
        let dev = Device::Cpu;
        let net = QNet::new(dims, &cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
        // Baseline 0.5, every weight 1.
        vars.set_one(
            "q_out.weight",
            Tensor::zeros((7, 17), DType::F32, &dev).unwrap(),
        )
        .unwrap();
        vars.set_one(
            "q_out.bias",
            Tensor::new(&[0.5f32, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0], &dev).unwrap(),
        )
        .unwrap();
        let route = |pair: usize| [0.1f32, 0.2, 0.3, 0.4].map(|v| v + pair as f32);
        let m0 = [0.9f32, 0.8, 0.7, 0.6];
        let q = |first: [f32; 2], second: [f32; 4]| {
            // p0's block carries m0, p1's zeros.
            let mut x = vec![0.5];
            x.extend(m0);
            x.extend([0.0; 5]);
            for pair in 0..4 {
                x.extend(route(pair));
            }
            x.push(0.9);
            x.extend(first);
            x.extend(second);
            q_of(&net, x)
        };
        let close = |a: &[f32], b: [f32; 4]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        // p0 then p1: p0's distance and pair (0, 1) count, not (1, 0)
        // though it has a gain.
        let want: Vec<f32> = route(1).iter().zip(m0).map(|(r, m)| 0.5 + r + m).collect();
        assert!(close(
            &q([1.0, 0.0], [0.0, 2.0, 1.0, 0.0]),
            want.try_into().unwrap()
        ));
        // p1 (whose block is zeros) then p0.
        assert!(close(
            &q([0.0, 1.0], [0.0, 2.0, 1.0, 0.0]),
            route(2).map(|v| v + 0.5)
        ));
        // Nothing moves it: the baseline alone.
        assert!(close(&q([0.0, 0.0], [1.0, 1.0, 1.0, 1.0]), [0.5; 4]));
        // p0 finishes it: its own distance counts, no route.
        assert!(close(&q([1.0, 0.0], [0.0; 4]), m0.map(|v| v + 0.5)));
    }

    #[test]
    fn task_gated_weights_ignore_the_cell_but_its_distances() {
        // One proposition: window flags and γ^d (columns 0–1), the move
        // values (2–5); encoding [g, gain] (6–7).
        let dims = Dims {
            obs: 6,
            enc: 2,
            actions: 4,
            moves: Some(MoveValues {
                offset: 1,
                props: 1,
                stride: 5,
                lead: 1,
                gains: 7,
                routes: None,
                chains: 0,
                sensed: None,
            }),
        };
        let q = |gate_inputs, rows: [[f32; 8]; 2]| {
            let cfg = ModelConfig {
                hidden: vec![8],
                context_len: 0,
                context_dim: 0,
                head: Head::Gated,
                residual: false,
                gate_inputs,
                signed: false,
                chain_max: true,
                chain_weights: ChainWeights::Shared,
                sensed: false,
                film_hidden: 64,
                joint: vec![],
                gnn: None,
            };
            let vars = VarMap::new();
            let dev = Device::Cpu;
            let net =
                QNet::new(dims, &cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
            let x = Tensor::from_vec(rows.concat(), (2, 8), &dev).unwrap();
            net.q(&x, None, None).unwrap().to_vec2::<f32>().unwrap()
        };
        let here = [1.0, 0.9, 0.81, 0.729, 0.81, 0.9, 0.9, 1.0];
        // Another cell (other walls, farther) with the same move values.
        let there = [0.0, 0.5, 0.81, 0.729, 0.81, 0.9, 0.9, 1.0];
        let task = q(GateInputs::Task, [here, there]);
        assert_eq!(task[0], task[1]);
        let full = q(GateInputs::Full, [here, there]);
        assert_ne!(full[0], full[1]);
    }

    #[test]
    fn chain_slots_weigh_the_best_chain_and_empty_ones_nothing() {
        // One proposition's block of 5, encoding [g, gain], then two chain
        // slots of [sign, value per action].
        let dims = Dims {
            obs: 5,
            enc: 2,
            actions: 4,
            moves: Some(MoveValues {
                offset: 0,
                props: 1,
                stride: 5,
                lead: 1,
                gains: 6,
                routes: None,
                chains: 2,
                sensed: None,
            }),
        };
        assert_eq!(dims.width(), 17);
        let q = |signed: bool, chain_weights: ChainWeights, slots: [f32; 10]| {
            let cfg = ModelConfig {
                hidden: vec![],
                context_len: 0,
                context_dim: 0,
                signed,
                chain_weights,
                head: Head::Gated,
                ..ModelConfig::default()
            };
            let mut vars = VarMap::new();
            let dev = Device::Cpu;
            let net =
                QNet::new(dims, &cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
            // Baseline 0.5, the proposition's weight 0, then 2 and 3: the
            // slots' weights, or the shared ones (moving the task on,
            // failing it).
            vars.set_one(
                "q_out.weight",
                Tensor::zeros((4, 2), DType::F32, &dev).unwrap(),
            )
            .unwrap();
            vars.set_one(
                "q_out.bias",
                Tensor::new(&[0.5f32, 0.0, 2.0, 3.0], &dev).unwrap(),
            )
            .unwrap();
            let mut x = vec![0.9, 0.1, 0.2, 0.3, 0.4, 0.9, 1.0];
            x.extend(slots);
            q_of(&net, x)
        };
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        let c = [0.9f32, 0.8, 0.7, 0.6];
        // Slot 0 holds a chain, which replaces the proposition's term;
        // slot 1 is empty (sign 0) whatever it holds.
        let mut slots = [0.0; 10];
        slots[0] = 1.0;
        slots[1..5].copy_from_slice(&c);
        slots[6..10].copy_from_slice(&[5.0; 4]);
        let want: Vec<f32> = c.iter().map(|v| 0.5 + 2.0 * v).collect();
        for w in [ChainWeights::Slot, ChainWeights::Shared] {
            assert!(close(&q(false, w, slots), &want));
        }
        // Signed: softplus of the weight, times the chain's sign; a chain
        // that fails the task takes slot 0's weight, or the shared weight
        // of failing chains.
        let softplus = |v: f32| (1.0 + v.exp()).ln();
        slots[0] = -1.0;
        let m = [0.1f32, 0.2, 0.3, 0.4];
        for (w, fail) in [(ChainWeights::Slot, 2.0), (ChainWeights::Shared, 3.0)] {
            let want: Vec<f32> = c.iter().map(|v| 0.5 - softplus(fail) * v).collect();
            assert!(close(&q(true, w, slots), &want), "{:?}", q(true, w, slots));
            // No chain in the row: the proposition's term alone.
            let want: Vec<f32> = m.iter().map(|m| 0.5 + softplus(0.0) * m).collect();
            assert!(close(&q(true, w, [0.0; 10]), &want));
        }
        // Two chains that move the task on: the better one per action, not
        // their sum; with shared weights, the one whose route is better.
        let d = [0.5f32, 0.95, 0.1, 0.7];
        let mut slots = [0.0; 10];
        slots[0] = 1.0;
        slots[1..5].copy_from_slice(&c);
        slots[5] = 1.0;
        slots[6..10].copy_from_slice(&d);
        let want: Vec<f32> = c
            .iter()
            .zip(d)
            .map(|(a, b)| 0.5 + (softplus(2.0) * a).max(softplus(3.0) * b))
            .collect();
        let got = q(true, ChainWeights::Slot, slots);
        assert!(close(&got, &want), "{got:?}");
        let want: Vec<f32> = c
            .iter()
            .zip(d)
            .map(|(a, b)| 0.5 + softplus(2.0) * a.max(b))
            .collect();
        let got = q(true, ChainWeights::Shared, slots);
        assert!(close(&got, &want), "{got:?}");
    }

    #[test]
    fn signed_weights_follow_the_gains_whatever_the_network_says() {
        // Two propositions' blocks of 5; encoding [g, gain(p0), gain(p1)].
        let dims = Dims {
            obs: 10,
            enc: 3,
            actions: 4,
            moves: Some(MoveValues {
                offset: 0,
                props: 2,
                stride: 5,
                lead: 1,
                gains: 11,
                routes: None,
                chains: 0,
                sensed: None,
            }),
        };
        let cfg = ModelConfig {
            hidden: vec![],
            context_len: 0,
            context_dim: 0,
            head: Head::Gated,
            ..ModelConfig::default()
        };
        let mut vars = VarMap::new();
        let dev = Device::Cpu;
        let net = QNet::new(dims, &cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
        // The network asks for weights −3 (p0) and +2 (p1).
        vars.set_one(
            "q_out.weight",
            Tensor::zeros((3, 3), DType::F32, &dev).unwrap(),
        )
        .unwrap();
        vars.set_one(
            "q_out.bias",
            Tensor::new(&[0.0f32, -3.0, 2.0], &dev).unwrap(),
        )
        .unwrap();
        let m0 = [0.9f32, 0.81, 0.729, 0.81];
        let m1 = [0.5f32, 0.2, 0.3, 0.1];
        let q = |gains: [f32; 2]| {
            let mut x = vec![0.9];
            x.extend(m0);
            x.push(0.4);
            x.extend(m1);
            x.extend([0.9, gains[0], gains[1]]);
            q_of(&net, x)
        };
        let softplus = |v: f32| (1.0 + v.exp()).ln();
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        // p0 moves the task on: its weight is softplus(−3) > 0, not −3.
        let want: Vec<f32> = m0.iter().map(|m| softplus(-3.0) * m).collect();
        assert!(close(&q([1.0, 0.0]), &want));
        // p1 fails the task: its weight is −softplus(2) < 0.
        let want: Vec<f32> = m1.iter().map(|m| -softplus(2.0) * m).collect();
        assert!(close(&q([0.0, -1.0]), &want));
    }

    #[test]
    fn the_film_head_gives_the_same_values_and_gradients_factored_and_row_by_row() {
        // 3 transitions × 2 classes of 4 observation features, a 3-number
        // encoding, a context of 2: the factored forward (trunk once per
        // transition, task network once per class) against every row on
        // its own.
        let (obs, enc, zdim, transitions, classes) = (4, 3, 2, 3, 2);
        let dims = Dims {
            obs,
            enc,
            actions: 4,
            moves: None,
        };
        let cfg = ModelConfig {
            head: Head::Film,
            hidden: vec![8, 6],
            joint: vec![5],
            film_hidden: 7,
            context_len: 2,
            context_dim: zdim,
            ..ModelConfig::default()
        };
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let net = QNet::new(dims, &cfg, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
        let wave =
            |n: usize, k: f32| -> Vec<f32> { (0..n).map(|i| (i as f32 * k).sin()).collect() };
        let o = wave(transitions * obs, 0.7);
        let e = wave(classes * enc, 1.3);
        let zs = wave(transitions * zdim, 2.1);
        let (mut x, mut z_rows, mut of_row, mut class, mut first) =
            (vec![], vec![], vec![], vec![], vec![]);
        for t in 0..transitions {
            first.push((t * classes) as u32);
            for c in 0..classes {
                // Rows of one transition show its classes in another order.
                let c = (c + t) % classes;
                x.extend_from_slice(&o[t * obs..(t + 1) * obs]);
                x.extend_from_slice(&e[c * enc..(c + 1) * enc]);
                z_rows.extend_from_slice(&zs[t * zdim..(t + 1) * zdim]);
                of_row.push(t as u32);
                class.push(c as u32);
            }
        }
        let rows = transitions * classes;
        let x = Tensor::from_vec(x, (rows, obs + enc), &dev).unwrap();
        let groups = Groups {
            first: Some(Tensor::from_vec(first, transitions, &dev).unwrap()),
            transition: Tensor::from_vec(of_row, rows, &dev).unwrap(),
            classes: Some((
                Tensor::from_vec(e, (classes, enc), &dev).unwrap(),
                Tensor::from_vec(class, rows, &dev).unwrap(),
            )),
        };
        let z = Tensor::from_vec(zs, (transitions, zdim), &dev).unwrap();
        let z_rows = Tensor::from_vec(z_rows, (rows, zdim), &dev).unwrap();
        let factored = net.q(&x, Some(&z), Some(&groups)).unwrap();
        let by_row = net.q(&x, Some(&z_rows), None).unwrap();
        let diff = (&factored - &by_row).unwrap().abs().unwrap();
        let worst = diff.max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(worst < 1e-6, "values differ by {worst}");
        // The loss's gradients, weight by weight.
        let w = Tensor::from_vec(wave(rows * 4, 0.3), (rows, 4), &dev).unwrap();
        let loss = |q: &Tensor| (q * &w).unwrap().sum_all().unwrap();
        let (g1, g2) = (
            loss(&factored).backward().unwrap(),
            loss(&by_row).backward().unwrap(),
        );
        let data = vars.data().lock().unwrap();
        let mut compared = 0;
        for (name, var) in data.iter() {
            // The context GRU is not run here (z is given).
            match (g1.get(var), g2.get(var)) {
                (Some(a), Some(b)) => {
                    let worst = (a - b).unwrap().abs().unwrap().max_all().unwrap();
                    let worst = worst.to_scalar::<f32>().unwrap();
                    assert!(worst < 1e-5, "{name}: gradients differ by {worst}");
                    compared += 1;
                }
                (None, None) => assert!(name.starts_with("context"), "{name} has no gradient"),
                _ => panic!("{name} has a gradient one way only"),
            }
        }
        // Trunk (2 layers), task network (2), joint (1), output (1).
        assert_eq!(compared, 12);
        // The task network reads the encoding: another class, other values.
        let q = by_row.to_vec2::<f32>().unwrap();
        assert_ne!(q[0], q[1]);
    }
}
