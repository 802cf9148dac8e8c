//! A run's settings ([`TrainConfig`]: every knob of a job, from a TOML
//! file) and what they build on a map and its tasks ([`Setup`]: the world,
//! the sub-task encoding, the exact optima).

use std::path::Path;

use actor::{ActingConfig, Exploration};
use ltl::{Arena, SubtaskId, TaskSet};
use serde::{Deserialize, Serialize};
use world::{Features, GridMap, NUM_ACTIONS, World, WorldConfig, feature_props, optimum};

use crate::{ChainValues, Dims, Encoding, Head, LearnerConfig, MoveValues, Tables};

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
    /// Environment steps to train for. Default 30,000: the default job
    /// (the local service) scores 0.83 on home-21 by then (0.54 at 20,000)
    /// and finishes in about 7½ minutes here; the suite's last task comes
    /// in process at 40,000–50,000 (docs/results.md).
    pub steps: u64,
    /// The seed of everything random. Default 0.
    pub seed: u64,
    /// Environments stepped together. Default 1.
    pub envs: usize,
    /// Replay capacity in transitions. Default 25,000 (LPOPL's).
    pub replay_capacity: usize,
    /// Environment steps before the first update. Default 1,000.
    pub learning_starts: u64,
    /// Environment steps per update. Default 1. The replay ratio (updates
    /// per environment step) is `replay_ratio / train_every`.
    pub train_every: u64,
    /// Updates per environment step once learning starts, as Reverb's
    /// samples per insert (to a thousandth). Default 1.0, LPOPL's and the
    /// paper's one update a step. Below 1 the learner makes fewer updates
    /// than the actors take steps, so more actors make a run faster until
    /// the cores run out; above 1 each transition is replayed more often.
    pub replay_ratio: f64,
    /// ε at the start. Default 1.0.
    pub epsilon_start: f64,
    /// ε after `epsilon_steps`. Default 0.3: with less, the sensor agent
    /// explores only through its greedy policy changing from update to
    /// update, and a service actor, whose weights are hundreds of updates
    /// old, loops where the in-process one would not (docs/results.md,
    /// "policy lag"). LPOPL's is 0.02.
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
    /// The discount of the normalised reward the greedy tests report,
    /// γ^(k−1) / γ^(k*−1) for k steps against the optimum's k*: the
    /// benchmark's (LPOPL's 0.9), whatever γ the learner discounts with.
    /// Default 0.9.
    pub metric_gamma: f64,
    /// Environment steps between greedy tests. Default 1,000.
    pub eval_every: u64,
    /// Greedy test episodes are capped at this many steps. Default 100.
    pub eval_max_steps: u32,
    /// Shape rewards with Alg. 1's potentials (eq. 2); `false` trains on
    /// the base reward alone (the no-shaping ablation). Default true.
    pub shaping: bool,
    /// Give `planner` observations the two-goal route values (the move's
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
    /// How many goals ahead the `gains` encoding describes (blocks of P,
    /// P², P³… entries over P propositions). Default: 3 with sensor and
    /// LPOPL features, where with two the sub-tasks that share their next
    /// two goals look alike (home-21's `water` and `feed`, which differ in
    /// the third room only); 2 with planner features, whose chain values
    /// tell the third goal.
    pub encoding_depth: Option<usize>,
    /// Observation features: `sensor` (what the agent senses: its window
    /// and a compass per proposition), `planner` (privileged: path
    /// distances, per-move and route values computed from the whole map's
    /// walls) or `lpopl` (LPOPL's distances to every object). Default
    /// `sensor`.
    pub features: Features,
    /// The egocentric window's radius. Default 2.
    pub window: usize,
    /// In process: updates between refreshes of the weights the
    /// environments are stepped with (0: the learner's own, always fresh).
    /// A service actor acts on weights some hundreds of updates old (the
    /// broadcast interval, the shard's lead and its queue); this lets the
    /// in-process runner act the same way, to measure what that lag costs.
    /// Default 0.
    pub policy_lag: u64,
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
    /// How the service's processes run the job (the `[service]` table).
    pub service: ServiceConfig,
}

/// How the service's processes run a job: knobs of its roles that belong
/// to the job, so that every host runs it alike. A role's flag of the
/// same name overrides one for that process.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// The learner broadcasts the weights every this many updates.
    /// Default 25.
    pub publish_every: u64,
    /// Batches the learner may fall behind a replay shard before its
    /// actors wait. Default 32.
    pub max_lead: u64,
    /// Ape-X's exponent: actor i of N explores with ε^(1 + α i / (N − 1)),
    /// from the schedule's ε down to ε^(1+α). Default 1 (ε 0.3 to 0.09 at
    /// the end of the schedule); Ape-X's 7 is for its base of 0.4 and
    /// hundreds of actors, and leaves two actors one greedy.
    pub apex_alpha: f64,
    /// What an actor does when its shard's queue is full: `block` (wait)
    /// or `drop` (drop the batch). Default `block`.
    pub backpressure: replay::shm::Backpressure,
    /// The learner fails when no replay shard has been reachable for this
    /// many seconds. Default 300.
    pub shard_timeout_secs: u64,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            publish_every: 25,
            max_lead: 32,
            apex_alpha: 1.0,
            backpressure: replay::shm::Backpressure::Block,
            shard_timeout_secs: 300,
        }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            steps: 30_000,
            seed: 0,
            envs: 1,
            replay_capacity: 25_000,
            learning_starts: 1_000,
            train_every: 1,
            replay_ratio: 1.0,
            epsilon_start: 1.0,
            epsilon_end: 0.3,
            epsilon_steps: 5_000,
            max_episode_steps: 100,
            slip: 0.0,
            random_start: true,
            p_succ: 0.9,
            curriculum_min_steps: 1_000,
            curriculum_max_steps: 50_000,
            metric_gamma: 0.9,
            eval_every: 1_000,
            eval_max_steps: 100,
            shaping: true,
            routes: true,
            chains: 8,
            encoding: EncodingKind::Gains,
            encoding_depth: None,
            features: Features::Sensor,
            window: 2,
            policy_lag: 0,
            checkpoint_replay: 2_000,
            checkpoint_every: 5_000,
            learner: LearnerConfig::default(),
            service: ServiceConfig::default(),
        }
    }
}

/// Why settings or a world could not be had. Each names the file.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    /// The settings file cannot be read.
    #[error("{}: cannot read: {source}", path.display())]
    Read {
        /// The file.
        path: std::path::PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The settings file is not valid settings.
    #[error("{}: {source}", path.display())]
    Settings {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong, where.
        source: toml::de::Error,
    },
    /// The map and tasks make no world.
    #[error(transparent)]
    World(#[from] world::WorldError),
    /// A sub-task cannot be encoded as the settings ask.
    #[error("{0}")]
    Encoding(String),
}

impl TrainConfig {
    /// Reads a TOML file of settings over the defaults.
    pub fn from_toml(path: &Path) -> Result<TrainConfig, SetupError> {
        let text = std::fs::read_to_string(path).map_err(|source| SetupError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        toml::from_str(&text).map_err(|source| SetupError::Settings {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Refuses settings that cannot run.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let checks = [
            (self.steps == 0, "steps must be at least 1"),
            (self.envs == 0, "envs must be at least 1"),
            (self.chains > 64, "chains may be at most 64"),
            (
                !(1..=4).contains(&self.encoding_depth()),
                "encoding_depth must lie in 1..=4",
            ),
            (
                self.replay_capacity == 0,
                "replay_capacity must be at least 1",
            ),
            (self.train_every == 0, "train_every must be at least 1"),
            (
                !(self.replay_ratio.is_finite() && (0.001..=1000.0).contains(&self.replay_ratio)),
                "replay_ratio must be between 0.001 and 1000",
            ),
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
                !(self.metric_gamma > 0.0 && self.metric_gamma <= 1.0),
                "metric_gamma must lie in (0, 1]",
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
            (
                self.service.publish_every == 0,
                "service.publish_every must be at least 1",
            ),
            (
                self.service.max_lead == 0,
                "service.max_lead must be at least 1",
            ),
            (
                !(self.service.apex_alpha >= 0.0 && self.service.apex_alpha.is_finite()),
                "service.apex_alpha must be a finite number ≥ 0",
            ),
            (
                self.service.shard_timeout_secs == 0,
                "service.shard_timeout_secs must be at least 1",
            ),
            (
                (self.encoding == EncodingKind::Graph)
                    != (self.learner.model.gnn.is_some() && self.learner.model.head == Head::Film),
                "encoding = \"graph\" goes with learner.model.gnn under the film head",
            ),
        ];
        if let Some((_, why)) = checks.iter().find(|(bad, _)| *bad) {
            return Err(why.to_string());
        }
        self.learner.model.gnn.map_or(Ok(()), |g| g.validate())
    }

    /// The `gains` encoding's depth (see [`TrainConfig::encoding_depth`]).
    pub fn encoding_depth(&self) -> usize {
        self.encoding_depth.unwrap_or(match self.features {
            Features::Planner => 2,
            _ => 3,
        })
    }

    /// ε after `step` environment steps.
    pub fn epsilon(&self, step: u64) -> f64 {
        self.exploration().epsilon(step)
    }

    /// The exploration schedule.
    pub fn exploration(&self) -> Exploration {
        Exploration {
            start: self.epsilon_start,
            end: self.epsilon_end,
            steps: self.epsilon_steps,
        }
    }

    /// The update schedule: the batches due after so many transitions,
    /// which the in-process runner makes and a replay shard serves.
    pub fn schedule(&self) -> replay::shard::Limiter {
        replay::shard::Limiter {
            learning_starts: self.learning_starts,
            ratio: self.replay_ratio(),
            max_lead: 0,
            total: self.steps,
        }
    }

    /// Updates per environment step: `replay_ratio` (to a thousandth) over
    /// `train_every`, as an exact fraction.
    pub fn replay_ratio(&self) -> replay::shard::Ratio {
        let thousandths = (self.replay_ratio * 1000.0).round().max(1.0) as u64;
        replay::shard::Ratio::new(thousandths, 1000 * self.train_every.max(1))
    }

    /// How the environments run and the curriculum moves.
    pub fn acting(&self) -> ActingConfig {
        ActingConfig {
            envs: self.envs,
            slip: self.slip,
            max_episode_steps: self.max_episode_steps,
            random_start: self.random_start,
            p_succ: self.p_succ,
            curriculum_min_steps: self.curriculum_min_steps,
            curriculum_max_steps: self.curriculum_max_steps,
        }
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
    /// The gated head learns sensor features' move values
    /// (`learner.model.sensed`).
    pub sensed: bool,
    /// The discount of the normalised reward greedy tests report
    /// ([`TrainConfig::metric_gamma`]).
    pub metric_gamma: f64,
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
    ) -> Result<Setup, SetupError> {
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
            EncodingKind::Gains => Encoding::for_props(
                world.subtasks(),
                world.shaping(),
                &arena,
                props,
                cfg.encoding_depth(),
            ),
            EncodingKind::OneHot => Encoding::one_hot(world.subtasks()),
            EncodingKind::Graph => {
                let gnn = cfg.learner.model.gnn.unwrap_or_default();
                Encoding::graph(world.subtasks(), &arena, props, &gnn)
                    .map_err(SetupError::Encoding)?
            }
        };
        let optimal = (0..formulas.len())
            .map(|i| optimum(&world, i, world.start()).map(|o| o.steps))
            .collect();
        let chained = cfg.chains > 0
            && cfg.encoding == EncodingKind::Gains
            && cfg.learner.model.head == Head::Gated
            && world.route_values().is_some();
        let chains = chained.then(|| {
            let labels = crate::encoding::prop_labels(world.subtasks(), &arena, props);
            let found = crate::chains(world.subtasks(), world.shaping(), &labels);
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
            sensed: cfg.learner.model.sensed,
            metric_gamma: cfg.metric_gamma,
        })
    }

    /// Appends the network's input row for cell `c` under sub-task
    /// `shown`: its observation, the encoding, and the chain values when
    /// the network reads them.
    pub fn push_input(&self, c: u32, shown: SubtaskId, out: &mut Vec<f32>) {
        out.extend_from_slice(self.world.obs(c));
        out.extend_from_slice(self.encoding.row(shown));
        if let Some(chains) = &self.chains {
            out.extend_from_slice(chains.row(shown, c));
        }
    }

    /// The tasks' names, in order: the columns of `metrics.csv`.
    pub fn task_names(&self) -> Vec<String> {
        self.tasks.tasks.iter().map(|t| t.name.clone()).collect()
    }

    /// The tables the update reads.
    pub fn tables(&self) -> Tables<'_> {
        Tables {
            subtasks: self.world.subtasks(),
            shaping: self.world.shaping(),
            encoding: &self.encoding,
            chains: self.chains.as_ref(),
            compact: false,
            dense_context: true,
            features: self.features(),
        }
    }

    /// The world's observation features by cell.
    pub fn features(&self) -> replay::Features<'_> {
        replay::Features::new(self.world.obs_dim(), self.world.feature_table())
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
                .filter(|m| self.kind == EncodingKind::Gains && (m.sensed.is_none() || self.sensed))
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
    /// The sub-task's syntax tree, for the graph network
    /// (`learner.model.gnn`; GNN_prog).
    Graph,
}

/// The hidden width of the network that learns a sensor observation's
/// per-proposition move values.
const SENSED_HIDDEN: usize = 64;

/// Where `world`'s observations hold the per-move values the gated head
/// reads, or for sensor features what the network learns them from
/// (`None` for features without either).
pub fn move_values(world: &World) -> Option<MoveValues> {
    if let Some((window, compass)) = world.sensor_layout() {
        return Some(MoveValues {
            offset: 0,
            props: world.props().len(),
            stride: 0,
            lead: 0,
            gains: world.obs_dim() + 1,
            routes: None,
            chains: 0,
            sensed: Some(crate::Sensed {
                window,
                compass,
                hidden: SENSED_HIDDEN,
            }),
        });
    }
    world.move_values().map(|(offset, stride)| MoveValues {
        offset,
        props: world.props().len(),
        stride,
        lead: 1,
        // The encoding follows the observation: [g(φ)] then the gains.
        gains: world.obs_dim() + 1,
        routes: world.route_values(),
        chains: 0,
        sensed: None,
    })
}

/// The feature layout for a run on `map`: its propositions and the tasks'.
pub fn layout(map: &GridMap, arena: &Arena, tasks: &TaskSet) -> Vec<String> {
    feature_props(map, arena, &tasks.formulas())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn features_default_to_the_sensor_and_the_old_name_reads_as_the_planner() {
        assert_eq!(TrainConfig::default().features, Features::Sensor);
        // Checkpoints and settings written before `sensor` say `local`.
        let old: TrainConfig = toml::from_str("features = \"local\"\n").unwrap();
        assert_eq!(old.features, Features::Planner);
        let new: TrainConfig = toml::from_str("features = \"planner\"\n").unwrap();
        assert_eq!(new.features, Features::Planner);
        assert!(toml::from_str::<TrainConfig>("features = \"map\"\n").is_err());
    }
}
