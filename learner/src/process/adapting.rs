//! The adaptation phase of a job, in the learner's process (adaptation
//! gathers little data): from the trained checkpoint to the new tasks and
//! map, reported as it goes.

use std::path::Path;
use std::time::Instant;

use mqmt_proto::v1::{Progress, report_request};

use super::report::Reporter;
use super::{AdaptJob, Error, Stop};
use crate::adapt;
use crate::checkpoint::setup_for;

/// Adapts the trained checkpoint to the job's new tasks and map (in this
/// process: adaptation gathers little data), reporting as it goes.
pub(crate) fn adapt_phase(
    trained: &Path,
    out: &Path,
    job: AdaptJob,
    reporter: &mut Reporter,
) -> Result<(), Stop> {
    let ck = crate::load_checkpoint(trained)?;
    let (setup, ck) = setup_for(
        ck,
        &trained.display().to_string(),
        job.map,
        &job.map_name,
        job.arena,
        job.tasks,
        &job.tasks_name,
    )
    // The coordinator checked the job's map and tasks against the
    // settings, not against the trained network: a failure, not bad input.
    .map_err(|e| Error::Learner(crate::Error::Tasks(e)))?;
    let cfg = &job.config;
    let mut failure: Option<Error> = None;
    let mut cancelled = false;
    let start = Instant::now();
    let adapted = adapt(&setup, ck, cfg, |m| {
        if failure.is_some() || cancelled {
            return;
        }
        let secs = start.elapsed().as_secs_f64().max(1e-9);
        let progress = Progress {
            phase: "adapt".into(),
            env_steps: m.step,
            total_steps: cfg.steps,
            updates: m.updates,
            mean_normalized: m.mean_normalized(),
            success_rate: m.success_rate(),
            env_steps_per_sec: m.step as f64 / secs,
            updates_per_sec: m.updates as f64 / secs,
            shards: Vec::new(),
        };
        let sent = reporter
            .evaluated("adapt", m)
            .and_then(|c| Ok(c | reporter.send(report_request::Kind::Progress(progress))?));
        match sent {
            Ok(c) => cancelled = c,
            Err(e) => failure = Some(e),
        }
    })?;
    if let Some(e) = failure {
        return Err(Stop::Failed(e));
    }
    if cancelled {
        return Err(Stop::Cancelled);
    }
    let ck_path = out.join("adapt.safetensors");
    adapted.save(&setup, &ck_path, &out.join("adapt-metrics.csv"))?;
    reporter.upload(&ck_path, "adapt", cfg.steps)?;
    Ok(())
}
