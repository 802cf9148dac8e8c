//! What the learner tells the coordinator: greedy tests, progress,
//! notices in the job's events, and checkpoints.

use std::path::Path;

use mqmt_proto::transport::Authed;
use mqmt_proto::v1::coordinator_client::CoordinatorClient;
use mqmt_proto::v1::{
    Evaluation, FileChunk, Notice, ReportRequest, TaskScore, UploadCheckpointRequest,
    report_request,
};
use sha2::Digest;

use super::Error;
use super::weights::CHUNK;
use crate::{Metrics, RunLog, WriteError};

/// The sha256 of `bytes` in hex: what the coordinator files a checkpoint
/// under and checks it by.
fn sha256_hex(bytes: &[u8]) -> String {
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Talks to the coordinator from the compute thread.
pub(crate) struct Reporter {
    pub(crate) rt: tokio::runtime::Handle,
    pub(crate) client: CoordinatorClient<Authed>,
    pub(crate) job: String,
    /// The job's folder on this host: each phase's tests go to
    /// `<phase>-metrics.csv` and an event file there as they are made.
    pub(crate) out: std::path::PathBuf,
    pub(crate) logs: std::collections::BTreeMap<String, Option<RunLog>>,
}

impl Reporter {
    /// Sends a report; returns whether the job was cancelled.
    pub(crate) fn send(&mut self, kind: report_request::Kind) -> Result<bool, Error> {
        let req = ReportRequest {
            job_id: self.job.clone(),
            kind: Some(kind),
        };
        let mut client = self.client.clone();
        let resp = self
            .rt
            .block_on(async move { client.report(req).await })
            .map_err(|s| {
                Error::Coordinator(format!("the coordinator refused a report: {}", s.message()))
            })?;
        Ok(resp.into_inner().cancelled)
    }

    /// Reports a greedy test of `phase` and records it in the job's
    /// folder; returns whether the job was cancelled. The coordinator's
    /// events are the record of the job: a folder that cannot be written
    /// is a warning, and its log stops.
    pub(crate) fn evaluated(&mut self, phase: &str, m: &Metrics) -> Result<bool, Error> {
        self.log(phase, |log| log.record(m));
        let c = super::counters();
        c.score
            .get_or_create(&mqmt_proto::metrics::labels(&[("phase", phase)]))
            .set(m.mean_normalized());
        if !m.loss.is_nan() {
            c.loss.set(m.loss);
        }
        self.send(report_request::Kind::Evaluation(evaluation(phase, m)))
    }

    /// Starts the phase's log of a run going on from a checkpoint whose
    /// tests were `rows` ([`RunLog::resume`]).
    pub(crate) fn resumed(&mut self, phase: &str, rows: &[Metrics]) {
        let csv = self.out.join(format!("{phase}-metrics.csv"));
        let log = RunLog::resume(phase, &csv, &self.out, rows)
            .map_err(|e| tracing::warn!("{e}; no live metrics for the {phase} phase"))
            .ok();
        self.logs.insert(phase.to_string(), log);
    }

    fn log(&mut self, phase: &str, write: impl FnOnce(&mut RunLog) -> Result<(), WriteError>) {
        let out = &self.out;
        let slot = self.logs.entry(phase.to_string()).or_insert_with(|| {
            RunLog::create(phase, &out.join(format!("{phase}-metrics.csv")), out)
                .map_err(|e| tracing::warn!("{e}; no live metrics for the {phase} phase"))
                .ok()
        });
        if let Some(log) = slot
            && let Err(e) = write(log)
        {
            tracing::warn!("{e}; no more live metrics for the {phase} phase");
            *slot = None;
        }
    }

    /// Tells the job's events something, as the learner.
    pub(crate) fn notice(&mut self, message: impl Into<String>) -> Result<bool, Error> {
        self.send(report_request::Kind::Notice(Notice {
            source: "learner".into(),
            message: message.into(),
        }))
    }

    pub(crate) fn upload(&mut self, path: &Path, phase: &str, env_steps: u64) -> Result<(), Error> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let sha = sha256_hex(&bytes);
        let total = bytes.len() as u64;
        let msgs: Vec<UploadCheckpointRequest> = bytes
            .chunks(CHUNK)
            .enumerate()
            .map(|(i, data)| UploadCheckpointRequest {
                job_id: self.job.clone(),
                phase: phase.to_string(),
                env_steps,
                chunk: Some(FileChunk {
                    total_size: total,
                    sha256: sha.clone(),
                    offset: (i * CHUNK) as u64,
                    data: data.to_vec(),
                    version: 0,
                }),
            })
            .collect();
        let mut client = self.client.clone();
        self.rt
            .block_on(async move { client.upload_checkpoint(tokio_stream::iter(msgs)).await })
            .map_err(|s| {
                Error::Coordinator(format!("checkpoint upload refused: {}", s.message()))
            })?;
        Ok(())
    }
}

/// A greedy test for the wire.
pub(crate) fn evaluation(phase: &str, m: &Metrics) -> Evaluation {
    Evaluation {
        phase: phase.to_string(),
        env_steps: m.step,
        tasks: m
            .eval
            .iter()
            .map(|r| TaskScore {
                name: r.name.clone(),
                formula: r.formula.clone(),
                success: r.success,
                steps: r.steps.unwrap_or(0) as u32,
                optimal_steps: r.optimal_steps.unwrap_or(0) as u32,
                discounted_return: r.discounted_return,
                normalized: r.normalized,
            })
            .collect(),
        mean_normalized: m.mean_normalized(),
        success_rate: m.success_rate(),
        epsilon: Some(m.epsilon),
        loss: Some(m.loss),
        updates: Some(m.updates),
        updates_per_sec: Some(m.updates_per_sec),
    }
}
