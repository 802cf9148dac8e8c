//! The experiment harness: every algorithm on the same worlds, budgets and
//! seeds, with the paper's figures as CSV, PNG and a `report.md`.
//!
//! A home suite trains on the 21×21 home map with its training tasks and
//! adapts to the unseen tasks on the 25×25 map (Sec. V); an LPOPL suite
//! trains on each craft map (LPOPL's protocol) and has no adaptation.
//! Each (algorithm, seed[, map]) cell writes `cell.json` when it is done,
//! and a rerun skips finished cells, so a long study survives an
//! interruption.
//!
//! `run_study` (about 85 lines) plans every cell (which run, which are
//! done under today's settings) and hands them to the workers; its steps
//! share the plan's one list of cells.

mod algorithm;
mod cell;
mod report;
pub(crate) use report::mean_sd;
mod run;

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result, anyhow};
use job::{AdaptConfig, TrainConfig};
use serde::Serialize;

pub use algorithm::{ALGORITHMS, Algorithm};
pub use cell::Cell;
pub use report::write_study;
pub use run::{Trained, World, adapt_algorithm, own_share, train_algorithm};

use cell::{CellPlan, cell_dir, run_cell};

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
    use super::run::join_per_task;
    use super::*;
    use learner::Metrics;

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
