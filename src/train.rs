//! The in-process runner: actor, replay and learner composed in one
//! process on one schedule (Alg. 2, lines 1–19), greedy tests, metrics and
//! checkpoints. The same seed on the same machine gives the same result.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use actor::{
    EnvConfig, Envs, Features, GridMap, NUM_ACTIONS, Steps, World, WorldConfig, feature_props,
    optimum,
};
use anyhow::{Context, Result, anyhow};
use learner::{
    ChainValues, Dims, Encoding, Head, Learner, LearnerConfig, MoveValues, Relabel, Tables,
    context_seq,
};
use ltl::{Arena, SubtaskId, TaskSet};
use rand::{RngExt, SeedableRng};
use replay::{Ring, Snapshot, Transition};
use serde::{Deserialize, Serialize};

/// The checkpoint format this version writes and reads (3: observations
/// carry per-move and two-goal route values, the network a gated head, and
/// the file a sample of the training replay).
pub const CHECKPOINT_FORMAT: &str = "mqmt-checkpoint-3";

/// The largest replay a run may ask for (transitions).
pub const MAX_REPLAY: usize = 5_000_000;
/// The most transitions a checkpoint may keep.
pub const MAX_CHECKPOINT_REPLAY: usize = 100_000;
/// The longest greedy test episode (steps), which bounds its memory.
pub const MAX_TEST_STEPS: u32 = 10_000;

/// Every setting of a training run. Every field has a documented default;
/// a TOML file may set any of them, and flags override the file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Environment steps to train for. Default 20,000.
    pub steps: u64,
    /// The seed of everything random. Default 0.
    pub seed: u64,
    /// Environments stepped together. Default 1.
    pub envs: usize,
    /// Replay capacity in transitions. Default 25,000 (LPOPL's).
    pub replay_capacity: usize,
    /// Environment steps before the first update. Default 1,000.
    pub learning_starts: u64,
    /// Environment steps per update. Default 1.
    pub train_every: u64,
    /// ε at the start. Default 1.0.
    pub epsilon_start: f64,
    /// ε after `epsilon_steps`. Default 0.02.
    pub epsilon_end: f64,
    /// Environment steps over which ε falls linearly. Default 5,000.
    pub epsilon_steps: u64,
    /// Training episodes end after this many steps. Default 100.
    pub max_episode_steps: u32,
    /// The chance a move slips to a random other one. Default 0.
    pub slip: f32,
    /// Start training episodes at a random free cell (the task's start
    /// distribution μ_i); greedy tests always start at `A`. Default true.
    pub random_start: bool,
    /// The curriculum moves on once the current task's success rate passes
    /// this (the paper's p_succ). Default 0.9.
    pub p_succ: f64,
    /// ... but not before this many steps on the task. Default 1,000.
    pub curriculum_min_steps: u64,
    /// ... and at the latest after this many. Default 50,000.
    pub curriculum_max_steps: u64,
    /// Environment steps between greedy tests. Default 1,000.
    pub eval_every: u64,
    /// Greedy test episodes are capped at this many steps. Default 100.
    pub eval_max_steps: u32,
    /// Shape rewards with Alg. 1's potentials (eq. 2); `false` trains on
    /// the base reward alone (the no-shaping ablation). Default true.
    pub shaping: bool,
    /// Give `local` observations the two-goal route values (the move's
    /// worth for reaching q through p, for every pair); `false` is the
    /// nearest-goal ablation. Default true.
    pub routes: bool,
    /// Slots of three-goal chain values per sub-task and cell (the move's
    /// worth for reaching r through p then q, for each chain of goals
    /// that each move the sub-task; a class with more chains than slots
    /// gets none). Where a row has them, the gated head values it by them
    /// in place of the proposition and route terms (the best chain per
    /// action, `learner.model.chain_max`, with one weight for the chains
    /// that move the task on, `learner.model.chain_weights`): the third
    /// goal decides which first one is best where two-goal routes pick a
    /// nearer first goal.
    /// 0 turns them off; there are none without `routes` or under a plain
    /// head. Default 8 (every chain of the home world's three-sequence
    /// tasks: 6 for `dishes`).
    pub chains: usize,
    /// How the network is told the sub-task: `gains` (the structured
    /// encoding, for formulas never seen too) or `onehot` (the class, for
    /// the DQN baseline; no gated head). Default `gains`.
    pub encoding: EncodingKind,
    /// Observation features. Default `local`.
    pub features: Features,
    /// The egocentric window's radius. Default 2.
    pub window: usize,
    /// Transitions of the replay a checkpoint keeps (the newest), the
    /// D_meta sample that adaptation reweighs. Default 2,000.
    pub checkpoint_replay: usize,
    /// The service's learner uploads a checkpoint every this many updates
    /// (0: only at the end); a job whose learner or replay shard dies goes
    /// on from the newest one, so this bounds the work a crash loses.
    /// Default 5,000.
    pub checkpoint_every: u64,
    /// The update and the network.
    pub learner: LearnerConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            steps: 20_000,
            seed: 0,
            envs: 1,
            replay_capacity: 25_000,
            learning_starts: 1_000,
            train_every: 1,
            epsilon_start: 1.0,
            epsilon_end: 0.02,
            epsilon_steps: 5_000,
            max_episode_steps: 100,
            slip: 0.0,
            random_start: true,
            p_succ: 0.9,
            curriculum_min_steps: 1_000,
            curriculum_max_steps: 50_000,
            eval_every: 1_000,
            eval_max_steps: 100,
            shaping: true,
            routes: true,
            chains: 8,
            encoding: EncodingKind::Gains,
            features: Features::Local,
            window: 2,
            checkpoint_replay: 2_000,
            checkpoint_every: 5_000,
            learner: LearnerConfig::default(),
        }
    }
}

impl TrainConfig {
    /// Reads a TOML file of settings over the defaults.
    pub fn from_toml(path: &Path) -> Result<TrainConfig> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read", path.display()))?;
        toml::from_str(&text).map_err(|e| anyhow!("{}: {e}", path.display()))
    }

    /// Refuses settings that cannot run.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let checks = [
            (self.steps == 0, "steps must be at least 1"),
            (self.envs == 0, "envs must be at least 1"),
            (self.chains > 64, "chains may be at most 64"),
            (
                self.replay_capacity == 0,
                "replay_capacity must be at least 1",
            ),
            (self.train_every == 0, "train_every must be at least 1"),
            (self.eval_every == 0, "eval_every must be at least 1"),
            (
                self.max_episode_steps == 0,
                "max_episode_steps must be at least 1",
            ),
            (!(0.0..=1.0).contains(&self.slip), "slip must lie in [0, 1]"),
            (
                !(0.0..=1.0).contains(&self.epsilon_start),
                "epsilon_start must lie in [0, 1]",
            ),
            (
                !(0.0..=1.0).contains(&self.epsilon_end),
                "epsilon_end must lie in [0, 1]",
            ),
            (
                !(0.0..=1.0).contains(&self.p_succ),
                "p_succ must lie in [0, 1]",
            ),
            (
                !(self.learner.gamma > 0.0 && self.learner.gamma < 1.0),
                "gamma must lie in (0, 1)",
            ),
            (
                self.learner.lr.is_nan() || self.learner.lr <= 0.0,
                "lr must be positive",
            ),
            (
                self.learner.adam_eps.is_nan() || self.learner.adam_eps <= 0.0,
                "adam_eps must be positive",
            ),
            (
                self.learner.batch_size == 0,
                "batch_size must be at least 1",
            ),
            (
                self.replay_capacity > MAX_REPLAY,
                "replay_capacity may be at most 5,000,000",
            ),
            (
                self.eval_max_steps == 0 || self.eval_max_steps > MAX_TEST_STEPS,
                "eval_max_steps must lie in 1..=10,000",
            ),
            (self.envs > 65_536, "envs may be at most 65,536"),
            (
                self.checkpoint_replay > MAX_CHECKPOINT_REPLAY,
                "checkpoint_replay may be at most 100,000",
            ),
            (
                self.learner.model.hidden.len() > 8
                    || self
                        .learner
                        .model
                        .hidden
                        .iter()
                        .any(|&h| h == 0 || h > 4096),
                "hidden may have at most 8 layers of 1..=4096 units",
            ),
            (
                self.learner.model.context_len > 256,
                "context_len may be at most 256",
            ),
            (
                self.learner.model.context_dim > 1024,
                "context_dim may be at most 1,024",
            ),
            (
                self.learner.batch_size > 65_536,
                "batch_size may be at most 65,536",
            ),
        ];
        match checks.iter().find(|(bad, _)| *bad) {
            Some((_, why)) => Err(why.to_string()),
            None => Ok(()),
        }
    }

    /// ε after `step` environment steps.
    pub fn epsilon(&self, step: u64) -> f64 {
        let f = (step as f64 / self.epsilon_steps.max(1) as f64).min(1.0);
        self.epsilon_start + f * (self.epsilon_end - self.epsilon_start)
    }
}

/// A world, its tasks, and everything the learner needs from them.
pub struct Setup {
    /// The formulas.
    pub arena: Arena,
    /// The tasks.
    pub tasks: TaskSet,
    /// The map.
    pub map: GridMap,
    /// The precomputed world.
    pub world: World,
    /// The encoding of every sub-task class.
    pub encoding: Encoding,
    /// Which encoding it is.
    pub kind: EncodingKind,
    /// The fewest steps for each task from `A` (`None`: impossible).
    pub optimal: Vec<Option<usize>>,
    /// The three-goal chain values of every class and cell, when the
    /// network reads them (`TrainConfig::chains`).
    pub chains: Option<ChainValues>,
}

impl Setup {
    /// Builds the world of `map` for `tasks` with the feature layout
    /// `props`.
    pub fn new(
        mut arena: Arena,
        tasks: TaskSet,
        map: GridMap,
        props: &[String],
        cfg: &TrainConfig,
    ) -> Result<Setup> {
        let formulas = tasks.formulas();
        let wcfg = WorldConfig {
            features: cfg.features,
            window: cfg.window,
            gamma: cfg.learner.gamma,
            shaping: cfg.shaping,
            routes: cfg.routes,
            ..Default::default()
        };
        let world = World::new(&map, &mut arena, &formulas, props, &wcfg)?;
        let encoding = match cfg.encoding {
            EncodingKind::Gains => {
                Encoding::for_props(world.subtasks(), world.shaping(), &arena, props)
            }
            EncodingKind::OneHot => Encoding::one_hot(world.subtasks()),
        };
        let optimal = (0..formulas.len())
            .map(|i| optimum(&world, i, world.start()).map(|o| o.steps))
            .collect();
        let chained = cfg.chains > 0
            && cfg.encoding == EncodingKind::Gains
            && cfg.learner.model.head == Head::Gated
            && world.route_values().is_some();
        let chains = chained.then(|| {
            let labels = learner::encoding::prop_labels(world.subtasks(), &arena, props);
            let found = learner::chains(world.subtasks(), world.shaping(), &labels);
            let gamma = cfg.learner.gamma as f32;
            ChainValues::new(&found, cfg.chains, world.num_cells(), NUM_ACTIONS, |c| {
                world.chain_values(c, gamma)
            })
        });
        Ok(Setup {
            arena,
            tasks,
            map,
            world,
            encoding,
            kind: cfg.encoding,
            optimal,
            chains,
        })
    }

    /// The tables the update reads.
    pub fn tables(&self) -> Tables<'_> {
        Tables {
            subtasks: self.world.subtasks(),
            shaping: self.world.shaping(),
            encoding: &self.encoding,
            chains: self.chains.as_ref(),
        }
    }

    /// The network's input sizes.
    pub fn dims(&self) -> Dims {
        let chains = self.chains.as_ref().map_or(0, ChainValues::slots);
        Dims {
            obs: self.world.obs_dim(),
            enc: self.encoding.dim(),
            actions: NUM_ACTIONS,
            // The gated head reads the gains' columns.
            moves: move_values(&self.world)
                .filter(|_| self.kind == EncodingKind::Gains)
                .map(|m| MoveValues { chains, ..m }),
        }
    }
}

/// How the network is told the sub-task.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EncodingKind {
    /// The structured [`Encoding`] of progression gains.
    #[default]
    Gains,
    /// One entry per sub-task class.
    OneHot,
}

/// Where `world`'s observations hold the per-move values the gated head
/// reads (`None` for features without them).
pub fn move_values(world: &World) -> Option<MoveValues> {
    world.move_values().map(|(offset, stride)| MoveValues {
        offset,
        props: world.props().len(),
        stride,
        lead: 1,
        // The encoding follows the observation: [g(φ)] then the gains.
        gains: world.obs_dim() + 1,
        routes: world.route_values(),
        chains: 0,
    })
}

/// The network's input rows for a batch of environments: observation ⊕
/// encoding per row, and each row's context sequence (its episode so far,
/// from the ring) when the network reads one.
#[derive(Default)]
struct Inputs {
    x: Vec<f32>,
    ctx: Vec<f32>,
}

impl Inputs {
    fn fill(
        &mut self,
        setup: &Setup,
        envs: &Envs,
        last: &[Option<u64>],
        ring: &Ring,
        learner: &Learner,
    ) {
        self.x.clear();
        self.ctx.clear();
        let context_len = learner.config().model.context_len;
        // Without decomposition the network sees the task's whole formula.
        let whole = learner.config().relabel == Relabel::Whole;
        let shape = setup.dims().context_shape(context_len);
        let rows = envs.cells().iter().zip(envs.subtasks()).zip(envs.tasks());
        for (((&c, &s), &task), last) in rows.zip(last) {
            let shown = if whole {
                setup.world.roots()[task as usize]
            } else {
                s
            };
            self.x.extend_from_slice(setup.world.obs(c));
            self.x.extend_from_slice(setup.encoding.row(shown));
            if let Some(chains) = &setup.chains {
                self.x.extend_from_slice(chains.row(shown, c));
            }
            if context_len > 0 {
                match last.and_then(|seq| ring.slot_of(seq)) {
                    Some(slot) => context_seq(ring, slot, shape, true, &mut self.ctx),
                    None => self
                        .ctx
                        .resize(self.ctx.len() + context_len * shape.step(), 0.0),
                }
            }
        }
    }
}

/// Environment `i`'s step from `out` as a transition.
fn transition<'a>(
    world: &'a World,
    out: &Steps,
    action: u8,
    i: usize,
    task: usize,
    episode: u64,
) -> Transition<'a> {
    Transition {
        obs: world.obs(out.cell[i]),
        action,
        next_obs: world.obs(out.next_cell[i]),
        next_label: out.label[i].0,
        reward: out.shaped[i],
        subtask: out.subtask[i].0,
        root: world.roots()[task].0,
        terminal: false,
        episode,
        last: out.done[i] || out.truncated[i],
        cell: out.cell[i],
        next_cell: out.next_cell[i],
    }
}

fn argmax(q: &[f32]) -> usize {
    q.iter()
        .enumerate()
        .fold(0, |best, (i, &v)| if v > q[best] { i } else { best })
}

/// One task's greedy test result.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskResult {
    /// The task's name.
    pub name: String,
    /// The formula.
    pub formula: String,
    /// Whether the greedy policy finished it within the cap.
    pub success: bool,
    /// The steps it took (when it succeeded).
    pub steps: Option<usize>,
    /// γ^(k−1) when it succeeded in k steps, else 0.
    pub discounted_return: f64,
    /// The fewest steps possible.
    pub optimal_steps: Option<usize>,
    /// The return normalised by the optimum's.
    pub normalized: f64,
}

/// Greedy rollouts from `A` for every task, all stepped together.
pub fn evaluate(setup: &Setup, learner: &Learner, max_steps: u32) -> Result<Vec<TaskResult>> {
    let n = setup.tasks.len();
    let cfg = EnvConfig {
        slip: 0.0,
        max_steps,
        random_start: false,
    };
    let mut envs = Envs::new(&setup.world, n, 0, 0, cfg);
    for i in 0..n {
        envs.set_task(&setup.world, i, i);
    }
    let mut ring = Ring::new(n * max_steps as usize + 1, setup.world.obs_dim());
    let mut last: Vec<Option<u64>> = vec![None; n];
    let mut finished: Vec<Option<(bool, usize)>> = vec![None; n];
    let (mut inputs, mut out) = (Inputs::default(), Steps::default());
    let gamma = learner.config().gamma;
    for t in 1..=max_steps as usize {
        inputs.fill(setup, &envs, &last, &ring, learner);
        let q = learner.q_values(&inputs.x, n, &inputs.ctx)?;
        let actions: Vec<u8> = q
            .chunks_exact(NUM_ACTIONS)
            .map(|q| argmax(q) as u8)
            .collect();
        envs.step(&setup.world, &actions, &mut out);
        for i in 0..n {
            if finished[i].is_some() {
                continue;
            }
            let tr = transition(&setup.world, &out, actions[i], i, i, i as u64);
            last[i] = Some(ring.push(&tr));
            if tr.last {
                finished[i] = Some((out.next_subtask[i] == SubtaskId::TRUE, t));
            }
        }
        if finished.iter().all(Option::is_some) {
            break;
        }
    }
    Ok(setup
        .tasks
        .tasks
        .iter()
        .enumerate()
        .map(|(i, task)| {
            let (success, k) = finished[i].unwrap_or((false, max_steps as usize));
            let discounted_return = if success {
                gamma.powi(k as i32 - 1)
            } else {
                0.0
            };
            let optimal_steps = setup.optimal[i];
            let normalized = match optimal_steps {
                Some(best) if success => discounted_return / gamma.powi(best as i32 - 1),
                _ => 0.0,
            };
            TaskResult {
                name: task.name.clone(),
                formula: ltl::print(&setup.arena, task.formula),
                success,
                steps: success.then_some(k),
                discounted_return,
                optimal_steps,
                normalized,
            }
        })
        .collect())
}

/// The cells the greedy policy visits on task `task` from `A`, up to
/// `max_steps` moves, and whether it finished the task.
pub fn greedy_path(
    setup: &Setup,
    learner: &Learner,
    task: usize,
    max_steps: u32,
) -> Result<(Vec<u32>, bool)> {
    let cfg = EnvConfig {
        slip: 0.0,
        max_steps,
        random_start: false,
    };
    let mut envs = Envs::new(&setup.world, 1, task, 0, cfg);
    let mut ring = Ring::new(max_steps as usize + 1, setup.world.obs_dim());
    let mut last = [None];
    let (mut inputs, mut out) = (Inputs::default(), Steps::default());
    let mut path = vec![envs.cells()[0]];
    loop {
        inputs.fill(setup, &envs, &last, &ring, learner);
        let q = learner.q_values(&inputs.x, 1, &inputs.ctx)?;
        let action = argmax(&q) as u8;
        envs.step(&setup.world, &[action], &mut out);
        let t = transition(&setup.world, &out, action, 0, task, 0);
        last[0] = Some(ring.push(&t));
        path.push(out.next_cell[0]);
        if t.last {
            return Ok((path, out.next_subtask[0] == SubtaskId::TRUE));
        }
    }
}

/// LPOPL's curriculum: round-robin over the tasks, leaving one once its
/// training success rate passes p_succ after a minimum of steps, or after a
/// maximum.
#[derive(Clone, Debug)]
struct Curriculum {
    tasks: usize,
    current: usize,
    steps: u64,
    episodes: u64,
    hits: u64,
}

impl Curriculum {
    fn record_step(&mut self, cfg: &TrainConfig, n: u64) {
        self.steps += n;
        if self.steps >= cfg.curriculum_max_steps {
            self.advance();
        }
    }

    fn record_episode(&mut self, cfg: &TrainConfig, success: bool) {
        self.episodes += 1;
        self.hits += success as u64;
        let rate = self.hits as f64 / self.episodes as f64;
        if self.steps >= cfg.curriculum_min_steps && rate >= cfg.p_succ {
            self.advance();
        }
    }

    fn advance(&mut self) {
        self.current = (self.current + 1) % self.tasks;
        self.steps = 0;
        self.episodes = 0;
        self.hits = 0;
    }
}

/// One row of `metrics.csv`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Environment steps so far.
    pub step: u64,
    /// ε at this step.
    pub epsilon: f64,
    /// The mean loss since the previous row (NaN before any update; JSON
    /// writes it as null).
    #[serde(with = "nan_as_null")]
    pub loss: f64,
    /// Updates so far.
    pub updates: u64,
    /// Updates per second since the previous row.
    pub updates_per_sec: f64,
    /// The greedy test.
    pub eval: Vec<TaskResult>,
}

impl Metrics {
    /// The row of a greedy test before any step: zero-shot.
    pub fn before_any_step(setup: &Setup, learner: &Learner, cfg: &TrainConfig) -> Result<Metrics> {
        Ok(Metrics {
            step: 0,
            epsilon: cfg.epsilon_start,
            loss: f64::NAN,
            updates: 0,
            updates_per_sec: 0.0,
            eval: evaluate(setup, learner, cfg.eval_max_steps)?,
        })
    }

    /// The mean normalised discounted reward of the test.
    pub fn mean_normalized(&self) -> f64 {
        self.eval.iter().map(|r| r.normalized).sum::<f64>() / self.eval.len().max(1) as f64
    }

    /// The share of tasks the greedy policy finished.
    pub fn success_rate(&self) -> f64 {
        self.eval.iter().filter(|r| r.success).count() as f64 / self.eval.len().max(1) as f64
    }
}

/// A float that may be NaN, as JSON (which has no NaN): null.
mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_nan() {
            s.serialize_none()
        } else {
            s.serialize_f64(*v)
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

/// The result of a run.
pub struct Trained {
    /// The learner at the end.
    pub learner: Learner,
    /// A row per greedy test.
    pub metrics: Vec<Metrics>,
    /// The newest `checkpoint_replay` transitions of the run's replay.
    pub replay: Snapshot,
}

/// How a run turns its replay into a gradient step.
pub type UpdateFn<'a> = dyn FnMut(&mut Learner, &Ring, &Tables<'_>) -> Result<Option<f32>> + 'a;

/// Trains on `setup` with `cfg` from a fresh network; `progress` is told
/// after every test.
pub fn train(setup: &Setup, cfg: &TrainConfig, progress: impl FnMut(&Metrics)) -> Result<Trained> {
    let learner = Learner::new(setup.dims(), cfg.learner.clone(), cfg.seed)?;
    run(
        setup,
        cfg,
        learner,
        &mut |l: &mut Learner, ring: &Ring, tables: &Tables<'_>| Ok(l.update(ring, tables)?),
        progress,
    )
}

/// The in-process loop: acts ε-greedily with `learner` under the
/// curriculum, stores every step in the replay, calls `update` on the
/// training schedule and tests greedily every `eval_every` steps.
pub fn run(
    setup: &Setup,
    cfg: &TrainConfig,
    mut learner: Learner,
    update: &mut UpdateFn<'_>,
    mut progress: impl FnMut(&Metrics),
) -> Result<Trained> {
    cfg.validate().map_err(|e| anyhow!(e))?;
    let tables = setup.tables();
    let mut ring = Ring::new(cfg.replay_capacity, setup.world.obs_dim());
    let n = cfg.envs;
    let mut acting = Acting::new(setup, cfg, cfg.seed, 0);
    let mut metrics = Vec::new();
    let (mut loss_sum, mut loss_n) = (0.0f64, 0u64);
    let mut owed = 0u64;
    let mut clock = Instant::now();
    let mut updates_at_clock = 0u64;
    let mut step = 0u64;
    while step < cfg.steps {
        let eps = cfg.epsilon(step);
        acting.act(setup, cfg, &learner, &mut ring, eps, &mut |_| {})?;
        let before = step;
        step += n as u64;
        if step >= cfg.learning_starts {
            owed += n as u64;
            while owed >= cfg.train_every {
                owed -= cfg.train_every;
                if let Some(l) = update(&mut learner, &ring, &tables)? {
                    loss_sum += l as f64;
                    loss_n += 1;
                }
            }
        }
        if step / cfg.eval_every > before / cfg.eval_every || step >= cfg.steps {
            let eval = evaluate(setup, &learner, cfg.eval_max_steps)?;
            let secs = clock.elapsed().as_secs_f64().max(1e-9);
            let m = Metrics {
                step,
                epsilon: eps,
                loss: if loss_n > 0 {
                    loss_sum / loss_n as f64
                } else {
                    f64::NAN
                },
                updates: learner.updates(),
                updates_per_sec: (learner.updates() - updates_at_clock) as f64 / secs,
                eval,
            };
            progress(&m);
            metrics.push(m);
            (loss_sum, loss_n) = (0.0, 0);
            clock = Instant::now();
            updates_at_clock = learner.updates();
        }
    }
    let replay = ring.snapshot(cfg.checkpoint_replay);
    Ok(Trained {
        learner,
        metrics,
        replay,
    })
}

/// The acting half of a run: `envs` environments stepped together,
/// ε-greedy on the network's Q-values, under the curriculum; what the
/// in-process runner and each actor process do alike.
pub struct Acting {
    envs: Envs,
    rng: rand::rngs::SmallRng,
    curriculum: Curriculum,
    last: Vec<Option<u64>>,
    episode: Vec<u64>,
    next_episode: u64,
    inputs: Inputs,
    out: Steps,
}

impl Acting {
    /// Fresh environments for `cfg`, seeded by `seed` (and `stream`, so
    /// that actors of one run differ).
    pub fn new(setup: &Setup, cfg: &TrainConfig, seed: u64, stream: u64) -> Acting {
        let n = cfg.envs;
        let env_cfg = EnvConfig {
            slip: cfg.slip,
            max_steps: cfg.max_episode_steps,
            random_start: cfg.random_start,
        };
        let mix = stream.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        Acting {
            envs: Envs::new(&setup.world, n, 0, seed ^ 0xE4E5 ^ mix, env_cfg),
            rng: rand::rngs::SmallRng::seed_from_u64(seed ^ 0xAC7 ^ mix),
            curriculum: Curriculum {
                tasks: setup.tasks.len(),
                current: 0,
                steps: 0,
                episodes: 0,
                hits: 0,
            },
            last: vec![None; n],
            episode: (0..n as u64).collect(),
            next_episode: n as u64,
            inputs: Inputs::default(),
            out: Steps::default(),
        }
    }

    /// Steps every environment once with ε = `eps`, storing each step in
    /// `ring` (which also holds the episodes' context) and handing it to
    /// `sent`.
    pub fn act(
        &mut self,
        setup: &Setup,
        cfg: &TrainConfig,
        learner: &Learner,
        ring: &mut Ring,
        eps: f64,
        sent: &mut dyn FnMut(&Transition<'_>),
    ) -> Result<()> {
        let n = cfg.envs;
        self.inputs
            .fill(setup, &self.envs, &self.last, ring, learner);
        let q = learner.q_values(&self.inputs.x, n, &self.inputs.ctx)?;
        let rng = &mut self.rng;
        let actions: Vec<u8> = q
            .chunks_exact(NUM_ACTIONS)
            .map(|q| {
                if rng.random::<f64>() < eps {
                    rng.random_range(0..NUM_ACTIONS) as u8
                } else {
                    argmax(q) as u8
                }
            })
            .collect();
        self.envs.step(&setup.world, &actions, &mut self.out);
        for (i, &action) in actions.iter().enumerate() {
            let task = self.envs.tasks()[i] as usize;
            let t = transition(&setup.world, &self.out, action, i, task, self.episode[i]);
            let seq = ring.push(&t);
            sent(&t);
            self.last[i] = Some(seq);
            if t.last {
                self.last[i] = None;
                self.episode[i] = self.next_episode;
                self.next_episode += 1;
                if task == self.curriculum.current {
                    self.curriculum
                        .record_episode(cfg, self.out.next_subtask[i] == SubtaskId::TRUE);
                }
                if self.envs.tasks()[i] as usize != self.curriculum.current {
                    self.envs.set_task(&setup.world, i, self.curriculum.current);
                }
            }
        }
        self.curriculum.record_step(cfg, n as u64);
        Ok(())
    }
}

/// Writes `metrics.csv`: step, ε, loss, updates, updates/s, the mean
/// normalised reward and success rate, then per task its success and
/// normalised reward.
pub fn write_metrics(path: &Path, names: &[String], rows: &[Metrics]) -> Result<()> {
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
    );
    write!(
        f,
        "step,epsilon,loss,updates,updates_per_sec,mean_normalized,success_rate"
    )?;
    for n in names {
        write!(f, ",success_{n},normalized_{n}")?;
    }
    writeln!(f)?;
    for m in rows {
        write!(
            f,
            "{},{:.4},{:.6},{},{:.1},{:.4},{:.4}",
            m.step,
            m.epsilon,
            m.loss,
            m.updates,
            m.updates_per_sec,
            m.mean_normalized(),
            m.success_rate()
        )?;
        for r in &m.eval {
            write!(f, ",{},{:.4}", r.success as u8, r.normalized)?;
        }
        writeln!(f)?;
    }
    f.flush()?;
    Ok(())
}

/// What a checkpoint's reader needs to rebuild everything.
pub fn checkpoint_metadata(
    setup: &Setup,
    cfg: &TrainConfig,
    props: &[String],
    steps: u64,
) -> Result<HashMap<String, String>> {
    let subtasks: Vec<String> = setup
        .world
        .subtasks()
        .ids()
        .map(|s| ltl::print(&setup.arena, setup.world.subtasks().formula(s)))
        .collect();
    let tasks: Vec<(String, String)> = setup
        .tasks
        .tasks
        .iter()
        .map(|t| (t.name.clone(), ltl::print(&setup.arena, t.formula)))
        .collect();
    Ok(HashMap::from([
        ("format".to_string(), CHECKPOINT_FORMAT.to_string()),
        (
            "mqmt_version".to_string(),
            env!("CARGO_PKG_VERSION").to_string(),
        ),
        ("propositions".to_string(), serde_json::to_string(props)?),
        (
            "features".to_string(),
            serde_json::to_string(&cfg.features)?,
        ),
        ("window".to_string(), cfg.window.to_string()),
        ("gamma".to_string(), cfg.learner.gamma.to_string()),
        ("learner".to_string(), serde_json::to_string(&cfg.learner)?),
        ("dims".to_string(), serde_json::to_string(&setup.dims())?),
        ("subtasks".to_string(), serde_json::to_string(&subtasks)?),
        ("tasks".to_string(), serde_json::to_string(&tasks)?),
        ("training_steps".to_string(), steps.to_string()),
        ("train_config".to_string(), serde_json::to_string(cfg)?),
    ]))
}

/// The tensors a checkpoint stores its replay sample under.
const REPLAY_TENSORS: [&str; 9] = [
    "replay.obs",
    "replay.next_obs",
    "replay.action",
    "replay.next_label",
    "replay.reward",
    "replay.terminal",
    "replay.prev",
    "replay.subtask",
    "replay.root",
];

/// Writes a run's checkpoint: θ, the replay sample, and the metadata.
pub fn save_checkpoint(
    path: &Path,
    setup: &Setup,
    cfg: &TrainConfig,
    props: &[String],
    steps: u64,
    trained: &Trained,
) -> Result<()> {
    save_learner(
        path,
        setup,
        cfg,
        props,
        steps,
        &trained.learner,
        &trained.replay,
        None,
    )
}

/// [`save_checkpoint`] of a learner and a replay sample that a run still
/// holds (a checkpoint in the middle of training); with `resume`, also
/// everything the run needs to go on from it ([`load_resume`]).
#[allow(clippy::too_many_arguments)]
pub fn save_learner(
    path: &Path,
    setup: &Setup,
    cfg: &TrainConfig,
    props: &[String],
    steps: u64,
    learner: &Learner,
    replay: &Snapshot,
    resume: Option<&ResumePoint>,
) -> Result<()> {
    let mut meta = checkpoint_metadata(setup, cfg, props, steps)?;
    // Labels are alphabet indices of this map: keep their propositions, so
    // another map's alphabet can read them.
    let alphabet = setup.world.subtasks().alphabet();
    let labels: Vec<Vec<String>> = alphabet
        .iter()
        .map(|(_, l)| {
            l.props()
                .map(|p| setup.arena.prop_name(p).to_string())
                .collect()
        })
        .collect();
    meta.insert("replay_labels".to_string(), serde_json::to_string(&labels)?);
    let r = replay;
    let (n, d) = (r.len(), r.obs_dim);
    let floats = |v: &mut dyn Iterator<Item = f32>| v.collect::<Vec<f32>>();
    let extra = vec![
        (REPLAY_TENSORS[0].to_string(), vec![n, d], r.obs.clone()),
        (
            REPLAY_TENSORS[1].to_string(),
            vec![n, d],
            r.next_obs.clone(),
        ),
        (
            REPLAY_TENSORS[2].to_string(),
            vec![n],
            floats(&mut r.action.iter().map(|&a| a as f32)),
        ),
        (
            REPLAY_TENSORS[3].to_string(),
            vec![n],
            floats(&mut r.next_label.iter().map(|&l| l as f32)),
        ),
        (REPLAY_TENSORS[4].to_string(), vec![n], r.reward.clone()),
        (
            REPLAY_TENSORS[5].to_string(),
            vec![n],
            floats(&mut r.terminal.iter().map(|&t| t as u8 as f32)),
        ),
        (
            REPLAY_TENSORS[6].to_string(),
            vec![n],
            floats(&mut r.prev.iter().map(|&p| p as f32)),
        ),
        (
            REPLAY_TENSORS[7].to_string(),
            vec![n],
            floats(&mut r.subtask.iter().map(|&c| c as f32)),
        ),
        (
            REPLAY_TENSORS[8].to_string(),
            vec![n],
            floats(&mut r.root.iter().map(|&c| c as f32)),
        ),
    ];
    let mut extra = extra;
    if let Some(point) = resume {
        let (state, state_meta) = learner.resume_state()?;
        extra.extend(state);
        meta.extend(state_meta);
        extra.extend(resume_columns(&point.replay));
        meta.insert("resume.inserted".into(), point.inserted.to_string());
        meta.insert("resume.instance".into(), point.instance.to_string());
        meta.insert(
            "resume.shards".into(),
            serde_json::to_string(&point.shards)?,
        );
        meta.insert(
            "resume.metrics".into(),
            serde_json::to_string(&point.metrics)?,
        );
    }
    learner
        .save(path, &extra, meta)
        .with_context(|| format!("writing {}", path.display()))
}

/// The most transitions of the replay a checkpoint keeps to resume from
/// (a larger replay goes on from its newest this many): what one sampled
/// message carries well under gRPC's message limit.
pub const MAX_RESUME_REPLAY: usize = 1_000_000;

/// The tensors a checkpoint stores the replay to resume from under
/// (cells, not features: what a replay shard holds).
const RESUME_TENSORS: [&str; 9] = [
    "resume.replay.cell",
    "resume.replay.next_cell",
    "resume.replay.action",
    "resume.replay.next_label",
    "resume.replay.reward",
    "resume.replay.subtask",
    "resume.replay.root",
    "resume.replay.terminal",
    "resume.replay.prev",
];

fn resume_columns(r: &Snapshot) -> Vec<learner::Extra> {
    let n = r.len();
    let col = |name: &str, v: Vec<f32>| (name.to_string(), vec![n], v);
    let f = |v: &[u32]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    vec![
        col(RESUME_TENSORS[0], f(&r.cell)),
        col(RESUME_TENSORS[1], f(&r.next_cell)),
        col(
            RESUME_TENSORS[2],
            r.action.iter().map(|&a| a as f32).collect(),
        ),
        col(
            RESUME_TENSORS[3],
            r.next_label.iter().map(|&l| l as f32).collect(),
        ),
        col(RESUME_TENSORS[4], r.reward.clone()),
        col(RESUME_TENSORS[5], f(&r.subtask)),
        col(RESUME_TENSORS[6], f(&r.root)),
        col(
            RESUME_TENSORS[7],
            r.terminal.iter().map(|&t| t as u8 as f32).collect(),
        ),
        col(
            RESUME_TENSORS[8],
            r.prev.iter().map(|&p| p as f32).collect(),
        ),
    ]
}

/// Where a run stood at a checkpoint it can go on from.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ResumePoint {
    /// Transitions the run had taken in.
    pub inserted: u64,
    /// The replay: cells and episode links, oldest first.
    pub replay: Snapshot,
    /// The run of the shard the replay is from (0: unknown).
    pub instance: u64,
    /// What the learner had of every run of every shard.
    pub shards: Vec<ShardRecord>,
    /// The greedy tests so far.
    pub metrics: Vec<Metrics>,
}

/// What a learner had of one run of a replay shard at a checkpoint.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardRecord {
    /// The shard's run.
    pub instance: u64,
    /// Transitions it had taken in.
    pub inserted: u64,
    /// Batches from it the learner had used.
    pub taken: u64,
}

/// A checkpoint to go on from: its tensors and metadata (for
/// [`Learner::resume`]), the updates it had made, and the run's point.
pub struct Resume {
    /// Every tensor of the file.
    pub tensors: HashMap<String, candle_core::Tensor>,
    /// Its metadata.
    pub meta: HashMap<String, String>,
    /// Updates made.
    pub updates: u64,
    /// Transitions, replay and tests.
    pub point: ResumePoint,
}

/// The (transitions, updates) a checkpoint to resume from stood at,
/// reading only its header; `None` for a checkpoint that cannot be
/// resumed from (a final one, or an older format).
pub fn resume_counts(path: &Path) -> Result<Option<(u64, u64)>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let meta = learner::read_metadata(&bytes)
        .map_err(|e| anyhow!("{}: not a readable checkpoint: {e}", path.display()))?;
    let count = |k: &str| meta.get(k).and_then(|v| v.parse::<u64>().ok());
    Ok(count("resume.inserted").zip(count("resume.updates")))
}

/// Reads a checkpoint written with a [`ResumePoint`], checked.
pub fn load_resume(path: &Path) -> Result<Resume> {
    let (tensors, meta) = learner::load_file(path)
        .map_err(|e| anyhow!("{}: not a readable checkpoint: {e}", path.display()))?;
    let bad = |what: &str| anyhow!("{}: cannot resume from it: {what}", path.display());
    let count = |k: &str| {
        meta.get(k)
            .and_then(|v| v.parse::<u64>().ok())
            .ok_or_else(|| bad(&format!("no '{k}'")))
    };
    let (inserted, updates) = (count("resume.inserted")?, count("resume.updates")?);
    let metrics: Vec<Metrics> = serde_json::from_str(
        meta.get("resume.metrics")
            .ok_or_else(|| bad("no 'resume.metrics'"))?,
    )
    .map_err(|e| bad(&format!("its tests: {e}")))?;
    let instance = count("resume.instance").unwrap_or(0);
    let shards: Vec<ShardRecord> = match meta.get("resume.shards") {
        Some(text) => serde_json::from_str(text).map_err(|e| bad(&format!("its shards: {e}")))?,
        None => Vec::new(),
    };
    let mut cols = Vec::new();
    for name in RESUME_TENSORS {
        let t = tensors
            .get(name)
            .ok_or_else(|| bad(&format!("no tensor '{name}'")))?;
        cols.push(t.flatten_all()?.to_vec1::<f32>()?);
    }
    let n = cols[0].len();
    let whole = |v: f32| v.fract() == 0.0 && (0.0..16_777_216.0).contains(&v);
    if cols.iter().any(|c| c.len() != n)
        || !cols[..4]
            .iter()
            .chain(&cols[5..8])
            .flatten()
            .all(|&v| whole(v))
        || !cols[2].iter().all(|&a| a < NUM_ACTIONS as f32)
        || !cols[3].iter().all(|&l| l <= u16::MAX as f32)
        || !cols[8]
            .iter()
            .enumerate()
            .all(|(i, &p)| p == -1.0 || (whole(p) && (p as usize) < i))
    {
        return Err(bad("its replay is malformed"));
    }
    let u = |c: &[f32]| c.iter().map(|&v| v as u32).collect::<Vec<u32>>();
    let replay = Snapshot {
        obs_dim: 0,
        cell: u(&cols[0]),
        next_cell: u(&cols[1]),
        action: cols[2].iter().map(|&a| a as u8).collect(),
        next_label: cols[3].iter().map(|&l| l as u16).collect(),
        reward: cols[4].clone(),
        subtask: u(&cols[5]),
        root: u(&cols[6]),
        terminal: cols[7].iter().map(|&t| t != 0.0).collect(),
        prev: cols[8].iter().map(|&p| p as i64).collect(),
        ..Snapshot::default()
    };
    Ok(Resume {
        tensors,
        meta,
        updates,
        point: ResumePoint {
            inserted,
            replay,
            instance,
            shards,
            metrics,
        },
    })
}

/// The replay sample a checkpoint carries: transitions whose labels are
/// named by their propositions.
#[derive(Clone, Debug, Default)]
pub struct ReplaySample {
    /// The transitions; `next_label` indexes `labels`.
    pub snapshot: Snapshot,
    /// Each label's propositions.
    pub labels: Vec<Vec<String>>,
}

/// A loaded checkpoint: the learner and what it was trained with.
pub struct Checkpoint {
    /// The network, ready to act.
    pub learner: Learner,
    /// The feature layout's propositions.
    pub props: Vec<String>,
    /// The run's settings.
    pub config: TrainConfig,
    /// Environment steps it was trained for.
    pub training_steps: u64,
    /// The training replay's sample (empty when it kept none).
    pub replay: ReplaySample,
    /// The training sub-tasks' formulas, class 2 first (0 and 1 are
    /// `true` and `false`), as the replay sample's class ids count them.
    pub subtask_formulas: Vec<String>,
    /// The training tasks: (name, formula).
    pub task_formulas: Vec<(String, String)>,
}

/// Reads the replay sample back from a checkpoint's tensors.
fn read_replay(
    tensors: &HashMap<String, candle_core::Tensor>,
    meta: &HashMap<String, String>,
    obs_dim: usize,
) -> Result<ReplaySample> {
    let labels: Vec<Vec<String>> = match meta.get("replay_labels") {
        Some(text) => serde_json::from_str(text)?,
        None => return Ok(ReplaySample::default()),
    };
    let mut columns = Vec::new();
    for name in REPLAY_TENSORS {
        let t = tensors
            .get(name)
            .ok_or_else(|| anyhow!("the checkpoint has no tensor '{name}'"))?;
        columns.push(t.flatten_all()?.to_vec1::<f32>()?);
    }
    let n = columns[2].len();
    let whole = |v: f32, below: f32| v.fract() == 0.0 && v >= 0.0 && v < below;
    if columns[0].len() != n * obs_dim
        || columns[1].len() != n * obs_dim
        || !columns[2].iter().all(|&a| whole(a, NUM_ACTIONS as f32))
        || !columns[3].iter().all(|&l| whole(l, labels.len() as f32))
        || !columns[6].iter().all(|&p| p == -1.0 || whole(p, n as f32))
        || !columns[7..]
            .iter()
            .flatten()
            .all(|&c| whole(c, u32::MAX as f32))
    {
        return Err(anyhow!("the checkpoint's replay sample is malformed"));
    }
    let snapshot = Snapshot {
        obs_dim,
        obs: std::mem::take(&mut columns[0]),
        next_obs: std::mem::take(&mut columns[1]),
        action: columns[2].iter().map(|&a| a as u8).collect(),
        next_label: columns[3].iter().map(|&l| l as u16).collect(),
        reward: std::mem::take(&mut columns[4]),
        terminal: columns[5].iter().map(|&t| t != 0.0).collect(),
        prev: columns[6].iter().map(|&p| p as i64).collect(),
        subtask: columns[7].iter().map(|&c| c as u32).collect(),
        root: columns[8].iter().map(|&c| c as u32).collect(),
        // Cells belong to the training map; a checkpoint keeps the features.
        cell: Vec::new(),
        next_cell: Vec::new(),
    };
    Ok(ReplaySample { snapshot, labels })
}

/// Reads a checkpoint written by `mqmt train`.
pub fn load_checkpoint(path: &Path) -> Result<Checkpoint> {
    let (tensors, meta) = learner::load_file(path)
        .map_err(|e| anyhow!("{}: not a readable checkpoint: {e}", path.display()))?;
    let field = |k: &str| {
        meta.get(k)
            .ok_or_else(|| anyhow!("{}: the checkpoint has no '{k}' metadata", path.display()))
    };
    if field("format")? != CHECKPOINT_FORMAT {
        return Err(anyhow!(
            "{}: unknown checkpoint format '{}'",
            path.display(),
            field("format")?
        ));
    }
    let props: Vec<String> = serde_json::from_str(field("propositions")?)?;
    let mut config: TrainConfig = serde_json::from_str(field("train_config")?)?;
    let dims: Dims = serde_json::from_str(field("dims")?)?;
    // The network's shape decides, whatever a setting's default was when
    // the checkpoint was written (one from before chains has none).
    config.chains = dims.chain_slots();
    let training_steps = field("training_steps")?.parse()?;
    let mut learner = Learner::new(dims, config.learner.clone(), 0)?;
    learner
        .load_weights(&tensors)
        .map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let replay =
        read_replay(&tensors, &meta, dims.obs).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let subtask_formulas = serde_json::from_str(field("subtasks")?)?;
    let task_formulas = serde_json::from_str(field("tasks")?)?;
    Ok(Checkpoint {
        learner,
        props,
        config,
        training_steps,
        replay,
        subtask_formulas,
        task_formulas,
    })
}

/// The feature layout for a run on `map`: its propositions and the tasks'.
pub fn layout(map: &GridMap, arena: &Arena, tasks: &TaskSet) -> Vec<String> {
    feature_props(map, arena, &tasks.formulas())
}

/// Where a run writes its files.
pub fn out_paths(dir: &Path) -> (PathBuf, PathBuf) {
    (dir.join("checkpoint.safetensors"), dir.join("metrics.csv"))
}
