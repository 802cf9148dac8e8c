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
use learner::{Head, Relabel};
use ltl::{Arena, TaskSet};
use serde::{Deserialize, Serialize};
use world::GridMap;

use learner::adapt::{AdaptConfig, adapt};
use learner::{
    EncodingKind, Metrics, Setup, TrainConfig, layout, load_checkpoint, save_checkpoint, train,
};

pub use report::write_study;

/// The training home map, embedded.
pub const HOME_21: &str = include_str!("../../maps/home-21.map");
/// The larger adaptation home map, embedded.
pub const HOME_25: &str = include_str!("../../maps/home-25.map");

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
                include_str!("../../tasks/home-sequential-train.ltl"),
            ),
            Suite::HomeInterleaving => (
                "home-21".into(),
                HOME_21,
                "home-interleaving-train",
                include_str!("../../tasks/home-interleaving-train.ltl"),
            ),
            Suite::LpoplSequence => (
                format!("map_{map}"),
                crate::lpopl::MAPS[map],
                "sequence",
                include_str!("../../data/lpopl-craft/sequence.ltl"),
            ),
            Suite::LpoplInterleaving => (
                format!("map_{map}"),
                crate::lpopl::MAPS[map],
                "interleaving",
                include_str!("../../data/lpopl-craft/interleaving.ltl"),
            ),
        }
    }

    /// The unseen tasks and their map, for the home suites.
    fn adaptation(self) -> Option<(&'static str, &'static str, &'static str)> {
        match self {
            Suite::HomeSequential => Some((
                HOME_25,
                "home-sequential-unseen",
                include_str!("../../tasks/home-sequential-unseen.ltl"),
            )),
            Suite::HomeInterleaving => Some((
                HOME_25,
                "home-interleaving-unseen",
                include_str!("../../tasks/home-interleaving-unseen.ltl"),
            )),
            _ => None,
        }
    }

    /// The maps a cell runs on.
    fn maps(self) -> Vec<usize> {
        if self.adapts() {
            vec![0]
        } else {
            (0..10).collect()
        }
    }
}

/// The algorithms, as `--algorithms` takes them.
pub const ALGORITHMS: [&str; 7] = [
    "mqmt",
    "lpopl-rs",
    "lpopl-rs-context",
    "mqmt-no-shaping",
    "dqn",
    "mql",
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
    /// One DQN per task on the features ⊕ one-hot automaton state, learning
    /// only from the acted-on state (LPOPL's dqn-l); a new task gets a new
    /// network.
    Dqn,
    /// Meta-Q-Learning: the whole task formula encoded, reward only on
    /// completion, no decomposition; the context and MQL's adaptation.
    Mql,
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
    fn per_task(self) -> bool {
        self == Algorithm::Dqn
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
                t.learner.relabel = Relabel::Whole;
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

/// A study's settings.
#[derive(Clone, Debug)]
pub struct Study {
    /// The worlds.
    pub suite: Suite,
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

/// The subset of `tasks` holding only task `i`.
fn only(tasks: &TaskSet, i: usize) -> TaskSet {
    TaskSet {
        tasks: vec![tasks.tasks[i].clone()],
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
) -> Result<Cell> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let (mut tcfg, mut acfg) = alg.configs(&study.train, &study.adapt);
    tcfg.seed = seed;
    tcfg.steps = if alg == Algorithm::Untrained {
        1
    } else {
        steps
    };
    acfg.seed = seed;
    let (map_name, map_text, tasks_name, tasks_text) = study.suite.training(map);
    let mut arena = Arena::new();
    let (grid, tasks) = parse_world(&mut arena, &map_name, map_text, tasks_name, tasks_text)?;
    let props = layout(&grid, &arena, &tasks);
    let clock = Instant::now();
    let n = tasks.tasks.len();
    let (train_rows, checkpoint) = if alg.per_task() {
        let mut runs = Vec::new();
        for i in 0..n {
            let cfg = TrainConfig {
                steps: (steps / n as u64).max(1),
                eval_every: (tcfg.eval_every / n as u64).max(1),
                ..tcfg.clone()
            };
            let setup = Setup::new(arena.clone(), only(&tasks, i), grid.clone(), &props, &cfg)?;
            runs.push(train(&setup, &cfg, |_| {})?.metrics);
        }
        (join_per_task(runs), None)
    } else {
        let setup = Setup::new(arena, tasks, grid, &props, &tcfg)?;
        let trained = train(&setup, &tcfg, |_| {})?;
        let path = dir.join("checkpoint.safetensors");
        save_checkpoint(&path, &setup, &tcfg, &props, steps, &trained)?;
        (trained.metrics, Some(path))
    };
    let train_seconds = clock.elapsed().as_secs_f64();
    let mut cell = Cell {
        algorithm: alg.name().to_string(),
        seed,
        map,
        train_steps: steps,
        train_seconds,
        train_curve: curve(&train_rows),
        adapt_seconds: 0.0,
        adapt_curve: Vec::new(),
        tasks: Vec::new(),
        task_success: Vec::new(),
        final_steps: Vec::new(),
        optimal_steps: Vec::new(),
    };
    let Some((new_map, new_name, new_text)) = study.suite.adaptation() else {
        return Ok(cell);
    };
    let clock = Instant::now();
    let mut arena = Arena::new();
    let (grid, tasks) = parse_world(&mut arena, "home-25", new_map, new_name, new_text)?;
    let rows = match checkpoint {
        None => {
            // A new network per unseen task, from scratch.
            let n = tasks.tasks.len();
            let cfg = TrainConfig {
                steps: (acfg.steps / n as u64).max(1),
                eval_every: (acfg.eval_every / n as u64).max(1),
                ..acfg.run_config(&tcfg)
            };
            let mut runs = Vec::new();
            for i in 0..n {
                let setup = Setup::new(arena.clone(), only(&tasks, i), grid.clone(), &props, &cfg)?;
                // From the untrained network's test at step 0 on.
                runs.push(train(&setup, &cfg, |_| {})?.metrics);
            }
            join_per_task(runs)
        }
        Some(path) => {
            let ck = load_checkpoint(&path)?;
            let setup = Setup::new(arena, tasks, grid, &ck.props, &ck.config)?;
            adapt(&setup, ck, &acfg, |_| {})?.run.metrics
        }
    };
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
        for map in study.suite.maps() {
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
                        let cell = match std::fs::read_to_string(&done)
                            .ok()
                            .and_then(|t| serde_json::from_str::<Cell>(&t).ok())
                        {
                            Some(cell) => {
                                log(&format!("{}: done before, skipped", dir.display()));
                                cell
                            }
                            None => {
                                let cell = run_cell(study, alg, seed, map, steps, &dir)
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
