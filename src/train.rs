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
use learner::{Dims, Encoding, Learner, LearnerConfig, MoveValues, Tables, context_seq};
use ltl::{Arena, SubtaskId, TaskSet};
use rand::{RngExt, SeedableRng};
use replay::{Ring, Transition};
use serde::{Deserialize, Serialize};

/// The checkpoint format this version writes and reads (2: observations
/// carry per-move values and the network a gated head).
pub const CHECKPOINT_FORMAT: &str = "mqmt-checkpoint-2";

/// The largest replay a run may ask for (transitions).
pub const MAX_REPLAY: usize = 5_000_000;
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
    /// Observation features. Default `local`.
    pub features: Features,
    /// The egocentric window's radius. Default 2.
    pub window: usize,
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
            features: Features::Local,
            window: 2,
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
            (self.envs == 0, "envs must be at least 1"),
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
    /// The fewest steps for each task from `A` (`None`: impossible).
    pub optimal: Vec<Option<usize>>,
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
            ..Default::default()
        };
        let world = World::new(&map, &mut arena, &formulas, props, &wcfg)?;
        let encoding = Encoding::for_props(world.subtasks(), world.shaping(), &arena, props);
        let optimal = (0..formulas.len())
            .map(|i| optimum(&world, i, world.start()).map(|o| o.steps))
            .collect();
        Ok(Setup {
            arena,
            tasks,
            map,
            world,
            encoding,
            optimal,
        })
    }

    /// The tables the update reads.
    pub fn tables(&self) -> Tables<'_> {
        Tables {
            subtasks: self.world.subtasks(),
            shaping: self.world.shaping(),
            encoding: &self.encoding,
        }
    }

    /// The network's input sizes.
    pub fn dims(&self) -> Dims {
        Dims {
            obs: self.world.obs_dim(),
            enc: self.encoding.dim(),
            actions: NUM_ACTIONS,
            moves: move_values(&self.world),
        }
    }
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
        context_len: usize,
    ) {
        self.x.clear();
        self.ctx.clear();
        let step = setup.dims().context_step();
        for ((&c, &s), last) in envs.cells().iter().zip(envs.subtasks()).zip(last) {
            self.x.extend_from_slice(setup.world.obs(c));
            self.x.extend_from_slice(setup.encoding.row(s));
            if context_len > 0 {
                match last.and_then(|seq| ring.slot_of(seq)) {
                    Some(slot) => {
                        context_seq(ring, slot, context_len, true, NUM_ACTIONS, &mut self.ctx)
                    }
                    None => self.ctx.resize(self.ctx.len() + context_len * step, 0.0),
                }
            }
        }
    }
}

/// Stores environment `i`'s step from `out` in `ring`; returns its sequence
/// number and whether it ended the episode.
fn push_step(
    ring: &mut Ring,
    world: &World,
    out: &Steps,
    action: u8,
    i: usize,
    episode: u64,
) -> (u64, bool) {
    let end = out.done[i] || out.truncated[i];
    let seq = ring.push(&Transition {
        obs: world.obs(out.cell[i]),
        action,
        next_obs: world.obs(out.next_cell[i]),
        next_label: out.label[i].0,
        reward: out.shaped[i],
        terminal: false,
        episode,
        last: end,
    });
    (seq, end)
}

fn argmax(q: &[f32]) -> usize {
    q.iter()
        .enumerate()
        .fold(0, |best, (i, &v)| if v > q[best] { i } else { best })
}

/// One task's greedy test result.
#[derive(Clone, Debug, PartialEq, Serialize)]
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
    let h = learner.config().model.context_len;
    let mut ring = Ring::new(n * max_steps as usize + 1, setup.world.obs_dim());
    let mut last: Vec<Option<u64>> = vec![None; n];
    let mut finished: Vec<Option<(bool, usize)>> = vec![None; n];
    let (mut inputs, mut out) = (Inputs::default(), Steps::default());
    let gamma = learner.config().gamma;
    for t in 1..=max_steps as usize {
        inputs.fill(setup, &envs, &last, &ring, h);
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
            let (seq, end) = push_step(&mut ring, &setup.world, &out, actions[i], i, i as u64);
            last[i] = Some(seq);
            if end {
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
    let h = learner.config().model.context_len;
    let mut ring = Ring::new(max_steps as usize + 1, setup.world.obs_dim());
    let mut last = [None];
    let (mut inputs, mut out) = (Inputs::default(), Steps::default());
    let mut path = vec![envs.cells()[0]];
    loop {
        inputs.fill(setup, &envs, &last, &ring, h);
        let q = learner.q_values(&inputs.x, 1, &inputs.ctx)?;
        let action = argmax(&q) as u8;
        envs.step(&setup.world, &[action], &mut out);
        let (seq, end) = push_step(&mut ring, &setup.world, &out, action, 0, 0);
        last[0] = Some(seq);
        path.push(out.next_cell[0]);
        if end {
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
#[derive(Clone, Debug, PartialEq)]
pub struct Metrics {
    /// Environment steps so far.
    pub step: u64,
    /// ε at this step.
    pub epsilon: f64,
    /// The mean loss since the previous row.
    pub loss: f64,
    /// Updates so far.
    pub updates: u64,
    /// Updates per second since the previous row.
    pub updates_per_sec: f64,
    /// The greedy test.
    pub eval: Vec<TaskResult>,
}

impl Metrics {
    /// The mean normalised discounted reward of the test.
    pub fn mean_normalized(&self) -> f64 {
        self.eval.iter().map(|r| r.normalized).sum::<f64>() / self.eval.len().max(1) as f64
    }

    /// The share of tasks the greedy policy finished.
    pub fn success_rate(&self) -> f64 {
        self.eval.iter().filter(|r| r.success).count() as f64 / self.eval.len().max(1) as f64
    }
}

/// The result of a run.
pub struct Trained {
    /// The learner at the end.
    pub learner: Learner,
    /// A row per greedy test.
    pub metrics: Vec<Metrics>,
}

/// Trains on `setup` with `cfg`; `progress` is told after every test.
pub fn train(
    setup: &Setup,
    cfg: &TrainConfig,
    mut progress: impl FnMut(&Metrics),
) -> Result<Trained> {
    cfg.validate().map_err(|e| anyhow!(e))?;
    let tables = setup.tables();
    let mut learner = Learner::new(setup.dims(), cfg.learner.clone(), cfg.seed)?;
    let mut ring = Ring::new(cfg.replay_capacity, setup.world.obs_dim());
    let n = cfg.envs;
    let env_cfg = EnvConfig {
        slip: cfg.slip,
        max_steps: cfg.max_episode_steps,
        random_start: cfg.random_start,
    };
    let mut envs = Envs::new(&setup.world, n, 0, cfg.seed ^ 0xE4E5, env_cfg);
    let mut rng = rand::rngs::SmallRng::seed_from_u64(cfg.seed ^ 0xAC7);
    let mut curriculum = Curriculum {
        tasks: setup.tasks.len(),
        current: 0,
        steps: 0,
        episodes: 0,
        hits: 0,
    };
    let h = cfg.learner.model.context_len;
    let mut last: Vec<Option<u64>> = vec![None; n];
    let mut episode: Vec<u64> = (0..n as u64).collect();
    let mut next_episode = n as u64;
    let (mut inputs, mut out) = (Inputs::default(), Steps::default());
    let mut metrics = Vec::new();
    let (mut loss_sum, mut loss_n) = (0.0f64, 0u64);
    let mut owed = 0u64;
    let mut clock = Instant::now();
    let mut updates_at_clock = 0u64;
    let mut step = 0u64;
    while step < cfg.steps {
        let eps = cfg.epsilon(step);
        inputs.fill(setup, &envs, &last, &ring, h);
        let q = learner.q_values(&inputs.x, n, &inputs.ctx)?;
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
        envs.step(&setup.world, &actions, &mut out);
        for i in 0..n {
            let (seq, end) = push_step(&mut ring, &setup.world, &out, actions[i], i, episode[i]);
            last[i] = Some(seq);
            if end {
                last[i] = None;
                episode[i] = next_episode;
                next_episode += 1;
                if envs.tasks()[i] as usize == curriculum.current {
                    curriculum.record_episode(cfg, out.next_subtask[i] == SubtaskId::TRUE);
                }
                if envs.tasks()[i] as usize != curriculum.current {
                    envs.set_task(&setup.world, i, curriculum.current);
                }
            }
        }
        let before = step;
        step += n as u64;
        curriculum.record_step(cfg, n as u64);
        if step >= cfg.learning_starts {
            owed += n as u64;
            while owed >= cfg.train_every {
                owed -= cfg.train_every;
                if let Some(l) = learner.update(&ring, &tables)? {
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
    Ok(Trained { learner, metrics })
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
    let config: TrainConfig = serde_json::from_str(field("train_config")?)?;
    let dims: Dims = serde_json::from_str(field("dims")?)?;
    let training_steps = field("training_steps")?.parse()?;
    let mut learner = Learner::new(dims, config.learner.clone(), 0)?;
    learner
        .load_weights(&tensors)
        .map_err(|e| anyhow!("{}: {e}", path.display()))?;
    Ok(Checkpoint {
        learner,
        props,
        config,
        training_steps,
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
