//! A job on the service, from its user's side: its greedy tests written
//! on this machine as they come from the coordinator's events (each
//! phase's `metrics.csv` and TensorBoard scalars, with the wall time the
//! coordinator recorded each test at: [`JobLog`]), its results as a table
//! or JSON, and the report of a finished job. `mqmt train` on the local
//! service, `mqmt watch`, `mqmt jobs` and `mqmt download` show them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use job::{Setup, layout, settings};
use learner::{Metrics, RunLog, TaskResult};
use ltl::{Arena, TaskSet};
use mqmt_proto::v1::{Evaluation, Job, JobEvent, JobSpec, JobState, job_event};
use world::GridMap;

/// A job's log could not be written where it was asked for; names the
/// folder or file.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct LogError(String);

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
    pub fn create(dir: &Path) -> Result<JobLog, LogError> {
        std::fs::create_dir_all(dir)
            .map_err(|e| LogError(format!("{}: cannot create: {e}", dir.display())))?;
        Ok(JobLog {
            dir: dir.to_path_buf(),
            phases: BTreeMap::new(),
        })
    }

    /// Records `event` when it is a greedy test.
    pub fn event(&mut self, event: &JobEvent) -> Result<(), LogError> {
        let Some(job_event::Kind::Evaluation(e)) = &event.kind else {
            return Ok(());
        };
        let log = match self.phases.get_mut(&e.phase) {
            Some(log) => log,
            None => {
                let log = RunLog::create(&e.phase, &self.dir.join(csv_name(&e.phase)), &self.dir)
                    .map_err(|e| LogError(e.to_string()))?;
                self.phases.entry(e.phase.clone()).or_insert(log)
            }
        };
        log.record_at(&metrics_of(e), event.unix_ms as f64 / 1e3)
            .map_err(|e| LogError(e.to_string()))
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

/// A job state's name, as `mqmt jobs` shows it.
pub fn state_name(s: JobState) -> &'static str {
    match s {
        JobState::Unspecified => "unknown",
        JobState::Queued => "queued",
        JobState::Running => "running",
        JobState::Succeeded => "succeeded",
        JobState::Failed => "failed",
        JobState::Cancelled => "cancelled",
    }
}

/// A job as `mqmt jobs --json` lists it.
pub fn job_json(j: &Job) -> serde_json::Value {
    let p = j.progress.clone().unwrap_or_default();
    serde_json::json!({
        "id": j.id,
        "state": state_name(j.state()),
        "reason": j.reason,
        "name": j.spec.as_ref().map_or("", |s| s.name.as_str()),
        "phase": p.phase,
        "env_steps": p.env_steps,
        "updates": p.updates,
        "mean_normalized": p.mean_normalized,
        "shards": p.shards.iter().map(|s| serde_json::json!({
            "address": s.address, "inserted": s.inserted, "batches": s.batches,
            "connected": s.connected,
        })).collect::<Vec<_>>(),
        "checkpoints": j.checkpoints.iter().map(|c| serde_json::json!({
            "version": c.version, "sha256": c.sha256, "size": c.size, "phase": c.phase,
            "env_steps": c.env_steps,
        })).collect::<Vec<_>>(),
    })
}

/// The result table of a job's newest tests.
pub fn result_table(job: &Job) -> String {
    let mut out = String::new();
    for e in &job.evaluations {
        out += &format!(
            "\n{} ({} steps): mean normalised reward {:.3}, success {:.0}%\n",
            e.phase,
            e.env_steps,
            e.mean_normalized,
            100.0 * e.success_rate
        );
        out += &format!(
            "  {:<14} {:>7} {:>6} {:>8} {:>10}\n",
            "task", "success", "steps", "optimal", "normalised"
        );
        for t in &e.tasks {
            out += &format!(
                "  {:<14} {:>7} {:>6} {:>8} {:>10.3}\n",
                t.name,
                if t.success { "yes" } else { "no" },
                if t.success {
                    t.steps.to_string()
                } else {
                    "-".into()
                },
                t.optimal_steps,
                t.normalized
            );
        }
    }
    out
}

/// Each phase's test before any update (the untrained network for
/// training, θ_meta zero-shot for adaptation): the floor its result is
/// read against.
pub fn floors(log: &JobLog) -> String {
    let mut out = String::new();
    for (phase, what) in [
        ("train", "untrained network"),
        ("adapt", "zero-shot, before adapting"),
    ] {
        if let Some(m) = log.rows(phase).iter().find(|m| m.step == 0) {
            out += &format!(
                "{phase} at step 0 ({what}): mean normalised reward {:.3}, success {:.0}%\n",
                m.mean_normalized(),
                100.0 * m.success_rate()
            );
        }
    }
    out
}

fn setup_of(
    map_name: &str,
    map: &str,
    tasks_name: &str,
    tasks: &str,
    props: Option<&[String]>,
    cfg: &job::TrainConfig,
) -> anyhow::Result<Setup> {
    let map = GridMap::parse(map_name, map).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut arena = Arena::new();
    let tasks =
        TaskSet::parse(&mut arena, tasks_name, tasks).map_err(|e| anyhow::anyhow!("{e}"))?;
    let props = match props {
        Some(p) => p.to_vec(),
        None => layout(&map, &arena, &tasks),
    };
    Ok(Setup::new(arena, tasks, map, &props, cfg)?)
}

/// Writes the plots and reports of a finished job into `out` (its
/// metrics CSVs are there already, written as the tests came).
pub fn write_outputs(out: &Path, spec: &JobSpec, log: &JobLog) -> anyhow::Result<Vec<PathBuf>> {
    let (cfg, adapt_cfg) = settings(spec).map_err(|e| anyhow::anyhow!(e))?;
    let mut written = Vec::new();
    let train = setup_of(
        &spec.map_name,
        &spec.map_text,
        &spec.tasks_name,
        &spec.tasks_text,
        None,
        &cfg,
    )?;
    let phases = [("train", "curve.png", "report.md")];
    for (phase, png, md) in phases {
        let r = log.rows(phase);
        let source = format!("{} with {}", spec.map_name, spec.tasks_name);
        crate::report::write_run(
            &out.join(png),
            &out.join(md),
            "training",
            &source,
            &cfg,
            &train,
            r,
        )?;
        written.extend([out.join(png), out.join(md)]);
    }
    if !spec.adapt_map_text.is_empty() {
        let props = layout(&train.map, &train.arena, &train.tasks);
        let run_cfg = adapt_cfg.run_config(&cfg);
        let setup = setup_of(
            &spec.adapt_map_name,
            &spec.adapt_map_text,
            &spec.adapt_tasks_name,
            &spec.adapt_tasks_text,
            Some(&props),
            &run_cfg,
        )?;
        let r = log.rows("adapt");
        let source = format!("{} with {}", spec.adapt_map_name, spec.adapt_tasks_name);
        crate::report::write_run(
            &out.join("adapt-curve.png"),
            &out.join("adapt-report.md"),
            "adaptation",
            &source,
            &run_cfg,
            &setup,
            r,
        )?;
        written.extend([out.join("adapt-curve.png"), out.join("adapt-report.md")]);
    }
    Ok(written)
}
