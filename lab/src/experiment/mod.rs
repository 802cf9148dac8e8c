//! The experiment harness: every algorithm on the same worlds, budgets and
//! seeds, with the paper's figures as CSV, PNG and a `report.md`.
//!
//! A home suite trains on the 21×21 home map with its training tasks and
//! adapts to the unseen tasks on the 25×25 map (Sec. V); an LPOPL suite
//! trains on each craft map (LPOPL's protocol) and has no adaptation.
//! Each (algorithm, seed[, map]) cell writes `cell.json` when it is done,
//! and a rerun skips finished cells, so a long study survives an
//! interruption.

mod report;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, anyhow};
use learner::RunLog;
use ltl::{Arena, TaskSet};
use serde::{Deserialize, Serialize};
use world::GridMap;

use job::{AdaptConfig, EncodingKind, Relabel, Setup, TrainConfig, layout};
use learner::{Learner, Metrics, adapt, load_checkpoint, save_checkpoint, train, train_from};
use net::{GnnConfig, Head};

pub use report::write_study;

pub use crate::home::{HOME_21, HOME_25};

/// A study's worlds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Suite {
    /// Home sequential tasks: train on home-21, adapt on home-25.
    HomeSequential,
    /// Home interleaving tasks: train on home-21, adapt on home-25.
    HomeInterleaving,
    /// LPOPL's craft sequence tasks on maps 0–9.
    LpoplSequence,
    /// LPOPL's craft interleaving tasks on maps 0–9.
    LpoplInterleaving,
}

/// The suites' names, as `--suite` takes them.
pub const SUITES: [&str; 4] = [
    "home-sequential",
    "home-interleaving",
    "lpopl-sequence",
    "lpopl-interleaving",
];

impl Suite {
    /// Reads a suite's name.
    pub fn parse(name: &str) -> Result<Suite, String> {
        match name {
            "home-sequential" => Ok(Suite::HomeSequential),
            "home-interleaving" => Ok(Suite::HomeInterleaving),
            "lpopl-sequence" => Ok(Suite::LpoplSequence),
            "lpopl-interleaving" => Ok(Suite::LpoplInterleaving),
            other => Err(format!(
                "unknown suite '{other}': use one of {}",
                SUITES.join(", ")
            )),
        }
    }

    /// Its name.
    pub fn name(self) -> &'static str {
        match self {
            Suite::HomeSequential => SUITES[0],
            Suite::HomeInterleaving => SUITES[1],
            Suite::LpoplSequence => SUITES[2],
            Suite::LpoplInterleaving => SUITES[3],
        }
    }

    /// Whether it has an adaptation phase.
    pub fn adapts(self) -> bool {
        matches!(self, Suite::HomeSequential | Suite::HomeInterleaving)
    }

    /// The (map name, map, tasks name, tasks) a cell trains on.
    fn training(self, map: usize) -> (String, &'static str, &'static str, &'static str) {
        match self {
            Suite::HomeSequential => (
                "home-21".into(),
                HOME_21,
                "home-sequential-train",
                crate::home::SEQUENTIAL_TRAIN,
            ),
            Suite::HomeInterleaving => (
                "home-21".into(),
                HOME_21,
                "home-interleaving-train",
                crate::home::INTERLEAVING_TRAIN,
            ),
            Suite::LpoplSequence => (
                format!("map_{map}"),
                crate::lpopl::MAPS[map],
                "sequence",
                include_str!("../../../data/lpopl-craft/sequence.ltl"),
            ),
            Suite::LpoplInterleaving => (
                format!("map_{map}"),
                crate::lpopl::MAPS[map],
                "interleaving",
                include_str!("../../../data/lpopl-craft/interleaving.ltl"),
            ),
        }
    }

    /// The unseen tasks, for the home suites.
    fn adaptation(self) -> Option<(&'static str, &'static str)> {
        match self {
            Suite::HomeSequential => {
                Some(("home-sequential-unseen", crate::home::SEQUENTIAL_UNSEEN))
            }
            Suite::HomeInterleaving => {
                Some(("home-interleaving-unseen", crate::home::INTERLEAVING_UNSEEN))
            }
            _ => None,
        }
    }
}

/// The algorithms, as `--algorithms` takes them.
pub const ALGORITHMS: [&str; 10] = [
    "mqmt",
    "lpopl-rs",
    "lpopl-rs-context",
    "mqmt-no-shaping",
    "dqn",
    "mql",
    "e-ldgba",
    "hrl-l",
    "gnn-prog",
    "untrained",
];

/// One algorithm of the comparison.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Algorithm {
    /// MQMT: simultaneous sub-task updates with shaping, the GRU context,
    /// and eq. 6's propensity-weighted, proximal adaptation.
    Mqmt,
    /// LPOPL with reward shaping: simultaneous sub-task learning, no
    /// context, plain fine-tuning on the new data.
    LpoplRs,
    /// LPOPL_RS with the GRU context, plain fine-tuning.
    LpoplRsContext,
    /// MQMT without shaping (the base reward only).
    MqmtNoShaping,
    /// One DQN per task on the product of the observation with the task's
    /// progression state (a one-hot of it), the base reward, learning only
    /// from the acted-on state (LPOPL's dqn-l), every schedule scaled to
    /// its own share of the steps; a new task gets a new network.
    Dqn,
    /// Meta-Q-Learning: one context-conditioned Q for every task, told the
    /// progressed formula (so that the task's state is observed), the base
    /// reward, learning only from the acted-on task, no sharing between
    /// sub-tasks; MQL's propensity-weighted adaptation.
    Mql,
    /// Automaton-based RL on the product with each task's automaton (for
    /// co-safe tasks the progression DFA): one network per task as `dqn`,
    /// but every transition updates all of that task's automaton states
    /// (their rewards read off the automaton), with no sharing across
    /// tasks.
    ELdgba,
    /// LPOPL's hierarchical baseline: an option per proposition ("reach
    /// p", learned together on the base reward) and per task a tabular
    /// meta-controller that picks the next option the automaton allows
    /// ([`learner::hrl`]); myopic. Its options are fine-tuned, and new
    /// meta-controllers learned, on new tasks.
    HrlL,
    /// LTL2Action's GNN_prog: the task is the progressed formula's syntax
    /// tree, embedded by a graph network pre-trained in LTLBootcamp
    /// ([`learner::pretrain`]) in place of the gains encoding, under the same
    /// FiLM network; the base reward, learning only from the acted-on
    /// task, no context; plain fine-tuning on new tasks.
    GnnProg,
    /// MQMT's network as initialised, never updated: what the
    /// architecture's prior scores alone (a reference, not a method).
    Untrained,
}

impl Algorithm {
    /// Reads an algorithm's name.
    pub fn parse(name: &str) -> Result<Algorithm, String> {
        Ok(match name {
            "mqmt" => Algorithm::Mqmt,
            "lpopl-rs" => Algorithm::LpoplRs,
            "lpopl-rs-context" => Algorithm::LpoplRsContext,
            "mqmt-no-shaping" => Algorithm::MqmtNoShaping,
            "dqn" => Algorithm::Dqn,
            "mql" => Algorithm::Mql,
            "e-ldgba" => Algorithm::ELdgba,
            "hrl-l" => Algorithm::HrlL,
            "gnn-prog" => Algorithm::GnnProg,
            "untrained" => Algorithm::Untrained,
            other => {
                return Err(format!(
                    "unknown algorithm '{other}': use some of {}",
                    ALGORITHMS.join(", ")
                ));
            }
        })
    }

    /// Its name.
    pub fn name(self) -> &'static str {
        ALGORITHMS[self as usize]
    }

    /// Whether each task gets its own network.
    pub fn per_task(self) -> bool {
        matches!(self, Algorithm::Dqn | Algorithm::ELdgba)
    }

    /// The settings it trains and adapts with, from the study's.
    pub fn configs(self, train: &TrainConfig, adapt: &AdaptConfig) -> (TrainConfig, AdaptConfig) {
        let (mut t, mut a) = (train.clone(), adapt.clone());
        let plain_fine_tuning = |a: &mut AdaptConfig| {
            a.meta_batch = 0;
            a.eta_scale = 0.0;
        };
        match self {
            Algorithm::Mqmt => {}
            Algorithm::Untrained => {
                // One step to test after, no update in either phase.
                t.learning_starts = u64::MAX;
                a.learning_starts = u64::MAX;
            }
            Algorithm::LpoplRs => {
                t.learner.model.context_len = 0;
                plain_fine_tuning(&mut a);
            }
            Algorithm::LpoplRsContext => plain_fine_tuning(&mut a),
            Algorithm::MqmtNoShaping => t.shaping = false,
            Algorithm::Dqn => {
                t.shaping = false;
                t.encoding = EncodingKind::OneHot;
                t.learner.relabel = Relabel::Acting;
                t.learner.model.context_len = 0;
                ungated(&mut t);
            }
            Algorithm::Mql => {
                t.shaping = false;
                t.learner.relabel = Relabel::Acting;
                ungated(&mut t);
            }
            Algorithm::HrlL => {
                t.shaping = false;
                t.learner.relabel = Relabel::All;
                t.learner.model.context_len = 0;
                ungated(&mut t);
                plain_fine_tuning(&mut a);
            }
            Algorithm::GnnProg => {
                t.shaping = false;
                t.encoding = EncodingKind::Graph;
                t.learner.relabel = Relabel::Acting;
                t.learner.model.context_len = 0;
                t.learner.model.head = Head::Film;
                t.learner.model.gnn.get_or_insert_with(Default::default);
                plain_fine_tuning(&mut a);
            }
            Algorithm::ELdgba => {
                t.shaping = false;
                t.encoding = EncodingKind::OneHot;
                t.learner.relabel = Relabel::All;
                t.learner.model.context_len = 0;
                ungated(&mut t);
            }
        }
        (t, a)
    }
}

/// The gated head reads the LTL decomposition's gains (which goals move a
/// sub-task), a structure the DQN and MQL baselines do not have: under it
/// they get the plain head. The FiLM head only reads their encoding, so it
/// stays.
fn ungated(t: &mut TrainConfig) {
    if t.learner.model.head == Head::Gated {
        t.learner.model.head = Head::Plain;
    }
}

/// The map a home study adapts on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub enum AdaptMap {
    /// The paper's: the larger home, with its rooms rearranged.
    #[default]
    #[serde(rename = "home-25")]
    Home25,
    /// The map the network trained on: what the adaptation rule does for
    /// new tasks alone, with the moves already learned.
    #[serde(rename = "home-21")]
    Home21,
}

impl AdaptMap {
    /// Reads a map's name.
    pub fn parse(name: &str) -> Result<AdaptMap, String> {
        match name {
            "home-25" => Ok(AdaptMap::Home25),
            "home-21" => Ok(AdaptMap::Home21),
            other => Err(format!(
                "unknown adaptation map '{other}': use home-25 or home-21"
            )),
        }
    }

    /// Its name.
    pub fn name(self) -> &'static str {
        match self {
            AdaptMap::Home25 => "home-25",
            AdaptMap::Home21 => "home-21",
        }
    }

    /// The map's text.
    fn text(self) -> &'static str {
        match self {
            AdaptMap::Home25 => HOME_25,
            AdaptMap::Home21 => HOME_21,
        }
    }
}

/// A study's settings.
#[derive(Clone, Debug)]
pub struct Study {
    /// The worlds.
    pub suite: Suite,
    /// The maps cells run on: LPOPL's craft maps (0–9), `[0]` for the
    /// home suites.
    pub maps: Vec<usize>,
    /// Where the home suites adapt.
    pub adapt_map: AdaptMap,
    /// Seeds 0..seeds.
    pub seeds: u64,
    /// The algorithms.
    pub algorithms: Vec<Algorithm>,
    /// Training settings (the steps among them), before each algorithm's
    /// changes.
    pub train: TrainConfig,
    /// Adaptation settings, before each algorithm's changes.
    pub adapt: AdaptConfig,
    /// Extra training lengths to adapt MQMT from (Fig. 3b/4b).
    pub lengths: Vec<u64>,
    /// Cells run at once.
    pub workers: usize,
    /// Run nothing: take every finished cell as it is, whatever settings
    /// it records, and only write the figures and the report.
    pub report_only: bool,
}

/// What a finished cell keeps.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Cell {
    /// The algorithm's name.
    pub algorithm: String,
    /// The seed.
    pub seed: u64,
    /// The map (LPOPL suites; 0 otherwise).
    pub map: usize,
    /// Training steps.
    pub train_steps: u64,
    /// Training wall time.
    pub train_seconds: f64,
    /// (step, mean normalised reward) of the training tests.
    pub train_curve: Vec<(u64, f64)>,
    /// Adaptation wall time.
    pub adapt_seconds: f64,
    /// (step, mean normalised reward) of the adaptation tests, step 0 the
    /// zero-shot test.
    pub adapt_curve: Vec<(u64, f64)>,
    /// The unseen tasks' names.
    pub tasks: Vec<String>,
    /// Per adaptation test, per task: whether the greedy policy finished it.
    pub task_success: Vec<Vec<bool>>,
    /// Per task, the greedy steps of the last test (None: not finished).
    pub final_steps: Vec<Option<usize>>,
    /// Per task, the fewest steps possible.
    pub optimal_steps: Vec<Option<usize>>,
    /// The settings the cell ran with, for people to read.
    #[serde(default)]
    pub settings: serde_json::Value,
    /// A digest of [`Cell::settings`]' text: a resumed study reruns a cell
    /// whose digest differs from what its settings are now.
    #[serde(default)]
    pub settings_digest: String,
}

impl Cell {
    /// The mean normalised reward at adaptation step `step` (the last test
    /// at or before it).
    pub fn adapt_at(&self, step: u64) -> Option<f64> {
        self.adapt_curve
            .iter()
            .rev()
            .find(|(s, _)| *s <= step)
            .map(|p| p.1)
    }

    /// The area under the adaptation curve over its steps, as a mean
    /// (trapezoids; 1 is a perfect score from the start).
    pub fn adapt_auc(&self) -> Option<f64> {
        let c = &self.adapt_curve;
        let span = c.last()?.0.checked_sub(c.first()?.0)?;
        if span == 0 {
            return c.first().map(|p| p.1);
        }
        let area: f64 = c
            .windows(2)
            .map(|w| (w[1].0 - w[0].0) as f64 * (w[0].1 + w[1].1) / 2.0)
            .sum();
        Some(area / span as f64)
    }

    /// Per task, the first adaptation step whose test finished it.
    pub fn first_success(&self) -> Vec<Option<u64>> {
        (0..self.tasks.len())
            .map(|k| {
                self.task_success
                    .iter()
                    .zip(&self.adapt_curve)
                    .find(|(row, _)| row.get(k).copied().unwrap_or(false))
                    .map(|(_, (s, _))| *s)
            })
            .collect()
    }
}

fn curve(rows: &[Metrics]) -> Vec<(u64, f64)> {
    rows.iter().map(|m| (m.step, m.mean_normalized())).collect()
}

fn parse_world(
    arena: &mut Arena,
    map_name: &str,
    map: &str,
    tasks_name: &str,
    tasks: &str,
) -> Result<(GridMap, TaskSet)> {
    let map = GridMap::parse(map_name, map).map_err(|e| anyhow!("{e}"))?;
    let tasks = TaskSet::parse(arena, tasks_name, tasks).map_err(|e| anyhow!("{e}"))?;
    Ok((map, tasks))
}

/// Joins per-task runs (each with one task, tested on the same schedule)
/// into one, steps counted over all tasks.
fn join_per_task(runs: Vec<Vec<Metrics>>) -> Vec<Metrics> {
    let n = runs.len() as u64;
    let rows = runs.iter().map(Vec::len).min().unwrap_or(0);
    (0..rows)
        .map(|j| Metrics {
            step: runs[0][j].step * n,
            epsilon: runs[0][j].epsilon,
            loss: runs.iter().map(|r| r[j].loss).sum::<f64>() / n as f64,
            updates: runs.iter().map(|r| r[j].updates).sum(),
            updates_per_sec: runs.iter().map(|r| r[j].updates_per_sec).sum::<f64>() / n as f64,
            eval: runs.iter().flat_map(|r| r[j].eval.clone()).collect(),
        })
        .collect()
}

/// `cfg` run for `steps` instead of `cfg.steps`, every schedule counted in
/// steps or updates scaled by the same factor: a per-task network given a
/// twelfth of the steps starts learning, stops exploring and decays its
/// step size a twelfth of the way in, as the shared network does over the
/// whole run. Tests come every `eval_every` steps.
pub fn own_share(cfg: &TrainConfig, steps: u64, eval_every: u64) -> TrainConfig {
    let f = steps as f64 / cfg.steps.max(1) as f64;
    // 0 (off, for lr_decay) stays 0; anything else stays at least 1.
    let scale = |n: u64| match n {
        0 => 0,
        n => ((n as f64 * f).round() as u64).max(1),
    };
    let mut c = cfg.clone();
    c.steps = steps.max(1);
    c.eval_every = eval_every.max(1);
    c.learning_starts = scale(cfg.learning_starts);
    c.epsilon_steps = scale(cfg.epsilon_steps);
    c.curriculum_min_steps = scale(cfg.curriculum_min_steps);
    c.curriculum_max_steps = scale(cfg.curriculum_max_steps);
    c.learner.lr_decay = scale(cfg.learner.lr_decay);
    c.learner.lr_decay_after = scale(cfg.learner.lr_decay_after);
    c
}

/// A network per task of `tasks`, each trained from scratch with `cfg`;
/// their tests joined on a step count over all tasks.
fn train_per_task(
    arena: &Arena,
    tasks: &TaskSet,
    grid: &GridMap,
    props: &[String],
    cfg: &TrainConfig,
) -> Result<Vec<Metrics>> {
    let mut runs = Vec::new();
    for i in 0..tasks.tasks.len() {
        let setup = Setup::new(arena.clone(), only(tasks, i), grid.clone(), props, cfg)?;
        runs.push(train(&setup, cfg, |_| {})?.metrics);
    }
    Ok(join_per_task(runs))
}

/// The subset of `tasks` holding only task `i`.
fn only(tasks: &TaskSet, i: usize) -> TaskSet {
    TaskSet {
        tasks: vec![tasks.tasks[i].clone()],
    }
}

/// A world to train or adapt on: a map and its tasks, parsed.
pub struct World {
    /// The formulas' arena.
    pub arena: Arena,
    /// The map.
    pub grid: GridMap,
    /// The tasks.
    pub tasks: TaskSet,
}

impl World {
    /// Parses a map and a task file (names for the errors).
    pub fn parse(map_name: &str, map: &str, tasks_name: &str, tasks: &str) -> Result<World> {
        let mut arena = Arena::new();
        let (grid, tasks) = parse_world(&mut arena, map_name, map, tasks_name, tasks)?;
        Ok(World { arena, grid, tasks })
    }
}

/// What an algorithm's training leaves: its tests and, for a network
/// shared by the tasks, its checkpoint (what adaptation starts from).
pub struct Trained {
    /// The algorithm.
    pub algorithm: Algorithm,
    /// A row per greedy test, the untrained network's first.
    pub metrics: Vec<Metrics>,
    /// The checkpoint; `None` for the per-task algorithms, which start
    /// each new task from scratch.
    pub checkpoint: Option<PathBuf>,
    /// The propositions' feature layout, which a new map's world keeps.
    pub props: Vec<String>,
}

/// Trains `alg` on `world` with `tcfg` (the algorithm's settings, from
/// [`Algorithm::configs`]), keeping its checkpoint in `dir`. `tests` sees
/// each greedy test, and whether it sees it as it is made (one network
/// trains) or at the end (the per-task and hierarchical algorithms).
pub fn train_algorithm(
    alg: Algorithm,
    world: World,
    tcfg: &TrainConfig,
    dir: &Path,
    tests: &mut dyn FnMut(&Metrics, bool),
) -> Result<Trained> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let World { arena, grid, tasks } = world;
    let props = layout(&grid, &arena, &tasks);
    let n = tasks.tasks.len() as u64;
    if alg.per_task() {
        let cfg = own_share(tcfg, tcfg.steps / n, tcfg.eval_every / n);
        let metrics = train_per_task(&arena, &tasks, &grid, &props, &cfg)?;
        metrics.iter().for_each(|m| tests(m, false));
        return Ok(Trained {
            algorithm: alg,
            metrics,
            checkpoint: None,
            props,
        });
    }
    // GNN_prog's graph network gets a slot per proposition of the layout
    // (the bootcamp samples over every slot), unless the settings say.
    let mut tcfg = tcfg.clone();
    if alg == Algorithm::GnnProg
        && let Some(gnn) = tcfg.learner.model.gnn.as_mut()
        && gnn.props == GnnConfig::default().props
    {
        gnn.props = props.len().max(1);
    }
    let tcfg = &tcfg;
    let setup = Setup::new(arena, tasks, grid, &props, tcfg)?;
    let path = dir.join("checkpoint.safetensors");
    let trained = if alg == Algorithm::HrlL {
        // The checkpoint is of the options' network, on their world.
        let (options, trained) = learner::hrl::train(&setup, tcfg)?;
        save_checkpoint(&path, &options.setup, tcfg, &props, tcfg.steps, &trained)?;
        trained.metrics.iter().for_each(|m| tests(m, false));
        trained
    } else {
        let mut net = Learner::new(setup.dims(), tcfg.learner.clone(), tcfg.seed)?;
        if alg == Algorithm::GnnProg {
            // The graph network starts from its LTLBootcamp weights.
            let gnn = tcfg.learner.model.gnn.unwrap_or_default();
            let pre = learner::pretrain::pretrain(&gnn, &Default::default(), tcfg.seed)
                .map_err(learner::Error::from)?;
            std::fs::write(
                dir.join("pretrain.json"),
                serde_json::json!({"steps": gnn.pretrain_steps, "floor": pre.floor, "accuracy": pre.accuracy})
                    .to_string(),
            )?;
            net.load_matching(&pre.weights)?;
        }
        let trained = train_from(&setup, tcfg, net, |m| tests(m, true))?;
        save_checkpoint(&path, &setup, tcfg, &props, tcfg.steps, &trained)?;
        trained
    };
    Ok(Trained {
        algorithm: alg,
        metrics: trained.metrics,
        checkpoint: Some(path),
        props,
    })
}

/// Adapts what [`train_algorithm`] left to `world`'s tasks with `acfg`
/// (the algorithm's adaptation settings); `tcfg` is what it trained with.
/// Returns a row per test, the zero-shot one first; `tests` sees each as
/// [`train_algorithm`]'s does.
pub fn adapt_algorithm(
    trained: &Trained,
    world: World,
    tcfg: &TrainConfig,
    acfg: &AdaptConfig,
    tests: &mut dyn FnMut(&Metrics, bool),
) -> Result<Vec<Metrics>> {
    let World { arena, grid, tasks } = world;
    let mut live = false;
    let rows = match &trained.checkpoint {
        None => {
            // A new network per unseen task, from scratch, on the
            // training's schedules scaled to its share of the steps.
            let n = tasks.tasks.len() as u64;
            let cfg = TrainConfig {
                seed: acfg.seed,
                ..own_share(tcfg, acfg.steps / n, acfg.eval_every / n)
            };
            // From the untrained network's test at step 0 on.
            train_per_task(&arena, &tasks, &grid, &trained.props, &cfg)?
        }
        Some(path) => {
            let ck = load_checkpoint(path)?;
            let setup = Setup::new(arena, tasks, grid, &ck.props, &ck.config)?;
            if trained.algorithm == Algorithm::HrlL {
                learner::hrl::adapt(&setup, ck, acfg)?.metrics
            } else {
                live = true;
                adapt(&setup, ck, acfg, |m| tests(m, true))?.run.metrics
            }
        }
    };
    if !live {
        rows.iter().for_each(|m| tests(m, false));
    }
    Ok(rows)
}

/// A cell's training and adaptation settings: the study's, as its
/// algorithm changes them, with the cell's seed and length.
fn cell_configs(
    study: &Study,
    alg: Algorithm,
    seed: u64,
    steps: u64,
) -> (TrainConfig, AdaptConfig) {
    let (mut tcfg, mut acfg) = alg.configs(&study.train, &study.adapt);
    tcfg.seed = seed;
    tcfg.steps = if alg == Algorithm::Untrained {
        1
    } else {
        steps
    };
    acfg.seed = seed;
    (tcfg, acfg)
}

/// What a cell records of its settings, and that record's digest
/// (FNV-1a over its JSON text).
fn cell_settings(
    study: &Study,
    tcfg: &TrainConfig,
    acfg: &AdaptConfig,
) -> (serde_json::Value, String) {
    let value = serde_json::json!({
        "suite": study.suite.name(),
        "adapt_map": study.suite.adapts().then_some(study.adapt_map),
        "train": tcfg,
        "adapt": study.suite.adapts().then_some(acfg),
    });
    let text = value.to_string();
    let digest = text.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    });
    (value, format!("{digest:016x}"))
}

/// What a cell runs with: its settings ([`cell_configs`]) and their record
/// ([`cell_settings`]).
struct CellPlan {
    tcfg: TrainConfig,
    acfg: AdaptConfig,
    settings: serde_json::Value,
    digest: String,
}

impl CellPlan {
    fn new(study: &Study, alg: Algorithm, seed: u64, steps: u64) -> CellPlan {
        let (tcfg, acfg) = cell_configs(study, alg, seed, steps);
        let (settings, digest) = cell_settings(study, &tcfg, &acfg);
        CellPlan {
            tcfg,
            acfg,
            settings,
            digest,
        }
    }
}

/// Runs one cell: trains (and adapts) and returns what it keeps.
fn run_cell(
    study: &Study,
    alg: Algorithm,
    seed: u64,
    map: usize,
    steps: u64,
    dir: &Path,
    plan: CellPlan,
) -> Result<Cell> {
    let CellPlan {
        tcfg,
        acfg,
        settings,
        digest: settings_digest,
    } = plan;
    let (map_name, map_text, tasks_name, tasks_text) = study.suite.training(map);
    let world = World::parse(&map_name, map_text, tasks_name, tasks_text)?;
    let clock = Instant::now();
    // Each cell is a TensorBoard run of its own (`tensorboard --logdir
    // <study>/cells` sets the algorithms and seeds side by side).
    // A cell run again starts its event files afresh (RunLog::create).
    let mut log = RunLog::create("train", &dir.join("metrics.csv"), dir)?;
    let trained = train_algorithm(alg, world, &tcfg, dir, &mut |m, live| log.keep(m, live))?;
    log.check()?;
    let train_seconds = clock.elapsed().as_secs_f64();
    let mut cell = Cell {
        algorithm: alg.name().to_string(),
        seed,
        map,
        train_steps: steps,
        train_seconds,
        train_curve: curve(&trained.metrics),
        adapt_seconds: 0.0,
        adapt_curve: Vec::new(),
        tasks: Vec::new(),
        task_success: Vec::new(),
        final_steps: Vec::new(),
        optimal_steps: Vec::new(),
        settings,
        settings_digest,
    };
    let Some((new_name, new_text)) = study.suite.adaptation() else {
        return Ok(cell);
    };
    let clock = Instant::now();
    let map = study.adapt_map;
    let world = World::parse(map.name(), map.text(), new_name, new_text)?;
    let mut log = RunLog::create("adapt", &dir.join("adapt-metrics.csv"), dir)?;
    let rows = adapt_algorithm(&trained, world, &tcfg, &acfg, &mut |m, live| {
        log.keep(m, live)
    })?;
    log.check()?;
    cell.adapt_seconds = clock.elapsed().as_secs_f64();
    cell.adapt_curve = curve(&rows);
    if let Some(last) = rows.last() {
        cell.tasks = last.eval.iter().map(|r| r.name.clone()).collect();
        cell.final_steps = last.eval.iter().map(|r| r.steps).collect();
        cell.optimal_steps = last.eval.iter().map(|r| r.optimal_steps).collect();
    }
    cell.task_success = rows
        .iter()
        .map(|m| m.eval.iter().map(|r| r.success).collect())
        .collect();
    Ok(cell)
}

/// A cell's key: its folder under `cells/`.
fn cell_dir(
    out: &Path,
    alg: Algorithm,
    seed: u64,
    map: usize,
    steps: u64,
    suite: Suite,
) -> PathBuf {
    let mut name = format!("seed-{seed}");
    if !suite.adapts() {
        name = format!("map-{map}-{name}");
    }
    out.join("cells")
        .join(alg.name())
        .join(format!("train-{steps}"))
        .join(name)
}

/// Runs every cell not yet finished under `out` and returns them all, in
/// order. `log` is told of each cell as it finishes or is found done.
pub fn run_study(study: &Study, out: &Path, log: impl Fn(&str) + Sync) -> Result<Vec<Cell>> {
    let mut jobs: Vec<(Algorithm, u64, usize, u64)> = Vec::new();
    for &alg in &study.algorithms {
        for &map in &study.maps {
            for seed in 0..study.seeds {
                jobs.push((alg, seed, map, study.train.steps));
            }
        }
    }
    if study.suite.adapts() && study.algorithms.contains(&Algorithm::Mqmt) {
        for &steps in &study.lengths {
            if steps != study.train.steps {
                for seed in 0..study.seeds {
                    jobs.push((Algorithm::Mqmt, seed, 0, steps));
                }
            }
        }
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(BTreeMap::new());
    std::thread::scope(|scope| -> Result<()> {
        let handles: Vec<_> = (0..study.workers.max(1))
            .map(|_| {
                scope.spawn(|| -> Result<()> {
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                        let Some(&(alg, seed, map, steps)) = jobs.get(i) else {
                            return Ok(());
                        };
                        let dir = cell_dir(out, alg, seed, map, steps, study.suite);
                        let done = dir.join("cell.json");
                        let plan = CellPlan::new(study, alg, seed, steps);
                        let before = std::fs::read_to_string(&done)
                            .ok()
                            .and_then(|t| serde_json::from_str::<Cell>(&t).ok());
                        let cell = match before {
                            Some(cell) if cell.settings_digest == plan.digest => {
                                log(&format!("{}: done before, skipped", dir.display()));
                                cell
                            }
                            Some(cell) if study.report_only => cell,
                            None if study.report_only => {
                                return Err(anyhow!(
                                    "{}: not run yet; run the study without --report-only",
                                    dir.display()
                                ));
                            }
                            stale => {
                                if stale.is_some() {
                                    log(&format!(
                                        "{}: done before with other settings, run again",
                                        dir.display()
                                    ));
                                }
                                let cell = run_cell(study, alg, seed, map, steps, &dir, plan)
                                    .with_context(|| format!("cell {}", dir.display()))?;
                                // Written last, and atomically: its presence
                                // means the cell is finished.
                                let tmp = dir.join("cell.json.tmp");
                                std::fs::write(&tmp, serde_json::to_string_pretty(&cell)?)?;
                                std::fs::rename(&tmp, &done)?;
                                log(&format!(
                                    "{}: trained in {:.0} s, adapted in {:.0} s",
                                    dir.display(),
                                    cell.train_seconds,
                                    cell.adapt_seconds
                                ));
                                cell
                            }
                        };
                        results.lock().expect("results lock").insert(i, cell);
                    }
                })
            })
            .collect();
        for h in handles {
            h.join().map_err(|_| anyhow!("a worker panicked"))??;
        }
        Ok(())
    })?;
    Ok(results
        .into_inner()
        .expect("results lock")
        .into_values()
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cell(curve: &[(u64, f64)], success: &[&[bool]]) -> Cell {
        Cell {
            algorithm: "mqmt".into(),
            seed: 0,
            map: 0,
            train_steps: 10,
            train_seconds: 0.0,
            train_curve: vec![],
            adapt_seconds: 0.0,
            adapt_curve: curve.to_vec(),
            tasks: vec!["a".into(), "b".into()],
            task_success: success.iter().map(|r| r.to_vec()).collect(),
            final_steps: vec![Some(3), None],
            optimal_steps: vec![Some(3), Some(4)],
            settings: serde_json::Value::Null,
            settings_digest: String::new(),
        }
    }

    #[test]
    fn the_area_under_a_curve_is_its_trapezoid_mean() {
        let c = cell(&[(0, 0.0), (100, 1.0), (300, 1.0)], &[]);
        // (100 · 0.5 + 200 · 1) / 300.
        assert!((c.adapt_auc().unwrap() - 250.0 / 300.0).abs() < 1e-12);
        assert_eq!(c.adapt_at(150), Some(1.0));
        assert_eq!(c.adapt_at(99), Some(0.0));
    }

    #[test]
    fn first_success_is_the_first_test_that_finished_each_task() {
        let c = cell(
            &[(0, 0.0), (100, 0.5), (200, 0.5)],
            &[&[false, false], &[true, false], &[true, false]],
        );
        assert_eq!(c.first_success(), [Some(100), None]);
    }

    #[test]
    fn per_task_runs_join_on_a_global_step_count() {
        let row = |step, name: &str| Metrics {
            step,
            epsilon: 0.1,
            loss: 1.0,
            updates: 2,
            updates_per_sec: 4.0,
            eval: vec![learner::TaskResult {
                name: name.into(),
                formula: "F a".into(),
                success: true,
                steps: Some(1),
                discounted_return: 1.0,
                optimal_steps: Some(1),
                normalized: 1.0,
            }],
        };
        let joined = join_per_task(vec![
            vec![row(0, "a"), row(5, "a")],
            vec![row(0, "b"), row(5, "b")],
        ]);
        assert_eq!(joined.len(), 2);
        assert_eq!(joined[1].step, 10);
        assert_eq!(joined[1].updates, 4);
        assert_eq!(joined[1].eval.len(), 2);
    }

    #[test]
    fn names_round_trip_and_unknown_ones_are_refused() {
        for name in ALGORITHMS {
            assert_eq!(Algorithm::parse(name).unwrap().name(), name);
        }
        for name in SUITES {
            assert_eq!(Suite::parse(name).unwrap().name(), name);
        }
        assert!(Algorithm::parse("ppo").unwrap_err().contains("mqmt"));
        assert!(Suite::parse("atari").is_err());
    }
}
