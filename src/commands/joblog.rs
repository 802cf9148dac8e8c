//! A service job's greedy tests written on this machine as they come from
//! the coordinator's events: each phase's `metrics.csv` and TensorBoard
//! scalars, with the wall time the coordinator recorded each test at. The
//! local service's `mqmt train`, `mqmt watch --events` and `mqmt download
//! --events` write them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use learner::{Metrics, RunLog, TaskResult};
use mqmt_proto::v1::{Evaluation, JobEvent, job_event};

use super::CliError;

/// A test from the wire as a metrics row.
pub fn metrics_of(e: &Evaluation) -> Metrics {
    Metrics {
        step: e.env_steps,
        epsilon: e.epsilon.unwrap_or(f64::NAN),
        loss: e.loss.unwrap_or(f64::NAN),
        updates: e.updates.unwrap_or(0),
        updates_per_sec: e.updates_per_sec.unwrap_or(f64::NAN),
        eval: e
            .tasks
            .iter()
            .map(|t| TaskResult {
                name: t.name.clone(),
                formula: t.formula.clone(),
                success: t.success,
                steps: t.success.then_some(t.steps as usize),
                discounted_return: t.discounted_return,
                optimal_steps: Some(t.optimal_steps as usize),
                normalized: t.normalized,
            })
            .collect(),
    }
}

/// The file a phase's rows go to: `metrics.csv` for training,
/// `<phase>-metrics.csv` for another phase.
pub fn csv_name(phase: &str) -> String {
    if phase == "train" {
        "metrics.csv".into()
    } else {
        format!("{phase}-metrics.csv")
    }
}

/// Writes a job's tests into a folder as its events arrive.
pub struct JobLog {
    dir: PathBuf,
    phases: BTreeMap<String, RunLog>,
}

impl JobLog {
    /// A log writing into `dir` (created).
    pub fn create(dir: &Path) -> Result<JobLog, CliError> {
        std::fs::create_dir_all(dir)
            .map_err(|e| CliError::Input(format!("{}: cannot create: {e}", dir.display())))?;
        Ok(JobLog {
            dir: dir.to_path_buf(),
            phases: BTreeMap::new(),
        })
    }

    /// Records `event` when it is a greedy test.
    pub fn event(&mut self, event: &JobEvent) -> Result<(), CliError> {
        let Some(job_event::Kind::Evaluation(e)) = &event.kind else {
            return Ok(());
        };
        let log = match self.phases.get_mut(&e.phase) {
            Some(log) => log,
            None => {
                let log = RunLog::create(&e.phase, &self.dir.join(csv_name(&e.phase)), &self.dir)
                    .map_err(|e| CliError::Input(e.to_string()))?;
                self.phases.entry(e.phase.clone()).or_insert(log)
            }
        };
        log.record_at(&metrics_of(e), event.unix_ms as f64 / 1e3)
            .map_err(|e| CliError::Input(e.to_string()))
    }

    /// The tests of `phase` so far, each step once.
    pub fn rows(&self, phase: &str) -> &[Metrics] {
        self.phases.get(phase).map_or(&[], |log| log.rows())
    }

    /// The files it has written.
    pub fn written(&self) -> Vec<PathBuf> {
        self.phases
            .iter()
            .flat_map(|(phase, log)| {
                [
                    self.dir.join(csv_name(phase)),
                    log.events_path().to_path_buf(),
                ]
            })
            .collect()
    }
}
