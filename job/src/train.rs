//! A run's settings ([`TrainConfig`]: every knob of a job, from a TOML
//! file, with its defaults and its validation).

use std::path::Path;

use actor::{ActingConfig, Exploration};
use net::Head;
use serde::{Deserialize, Serialize};
use world::Features;

use crate::{LearnerConfig, ServiceConfig, SetupError};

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
    /// Environment steps to train for. Default 30,000 (CHANGELOG.md:
    /// `steps` 20,000 → 30,000).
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
    /// ε after `epsilon_steps`. Default 0.3, above LPOPL's 0.02: a service
    /// actor acts on weights hundreds of updates old and loops with less
    /// (CHANGELOG.md: `epsilon_end` 0.02 → 0.3).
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
    /// head. Default 8.
    pub chains: usize,
    /// How the network is told the sub-task: `gains` (the structured
    /// encoding, for formulas never seen too) or `onehot` (the class, for
    /// the DQN baseline; no gated head). Default `gains`.
    pub encoding: EncodingKind,
    /// How many goals ahead the `gains` encoding describes (blocks of P,
    /// P², P³… entries over P propositions): two sub-tasks alike in their
    /// next `depth` goals are encoded alike. Default 3 with sensor and
    /// LPOPL features, 2 with planner features, whose chain values tell
    /// the third goal (CHANGELOG.md: `encoding_depth` 2 → 3).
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

    /// Refuses settings that cannot run, naming the first setting that
    /// cannot.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let checks = self.schedule_checks().into_iter();
        let checks = checks
            .chain(self.size_checks())
            .chain(self.service_checks());
        if let Some((_, why)) = checks.into_iter().find(|(bad, _)| *bad) {
            return Err(why.to_string());
        }
        self.learner.model.gnn.map_or(Ok(()), |g| g.validate())
    }

    /// The run's length, its schedules and its discounts.
    fn schedule_checks(&self) -> [(bool, &'static str); 15] {
        [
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
        ]
    }

    /// What bounds a run's memory and time: the optimiser, the sizes of the
    /// replay, the tests, the network and the batch.
    fn size_checks(&self) -> [(bool, &'static str); 11] {
        [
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
        ]
    }

    /// The service's knobs, and the graph encoding's network.
    fn service_checks(&self) -> [(bool, &'static str); 5] {
        [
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
        ]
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

/// How the network is told the sub-task.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EncodingKind {
    /// The structured [`Encoding`](world::Encoding) of progression gains.
    #[default]
    Gains,
    /// One entry per sub-task class.
    OneHot,
    /// The sub-task's syntax tree, for the graph network
    /// (`learner.model.gnn`; GNN_prog).
    Graph,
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
