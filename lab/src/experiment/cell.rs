//! A study's cells: what a finished one keeps ([`Cell`]), the settings it
//! runs with and their digest, and running one.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Result;
use job::{AdaptConfig, TrainConfig};
use learner::RunLog;
use serde::{Deserialize, Serialize};

use super::run::{World, adapt_algorithm, curve, train_algorithm};
use super::{Algorithm, Study, Suite};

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
pub(super) struct CellPlan {
    tcfg: TrainConfig,
    acfg: AdaptConfig,
    settings: serde_json::Value,
    pub(super) digest: String,
}

impl CellPlan {
    pub(super) fn new(study: &Study, alg: Algorithm, seed: u64, steps: u64) -> CellPlan {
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
pub(super) fn run_cell(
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
pub(super) fn cell_dir(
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
