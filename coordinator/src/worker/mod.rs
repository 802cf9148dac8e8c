//! `mqmt worker`: registers with the coordinator, takes assignments, and
//! runs each job as child processes of this binary: one replay shard, one
//! learner and N actors. It supervises them: a crashed actor is restarted
//! (its shard told to expect a new sequence); a learner or replay shard
//! that dies takes the job's processes with it, and they start again from
//! the job's newest checkpoint (a requeued job, too, goes on from the
//! checkpoint its last run uploaded). A job fails with the reason after
//! repeated crashes.
//!
//! `run_job` (about 85 lines) writes a job's directory, finds the
//! checkpoint it goes on from and hands it to its host's part (whole,
//! learner or rollout): one assignment's steps in order.

mod config;
mod procs;
mod roles;
mod rollout;
mod whole;

pub use config::{Config, serve};

use std::path::{Path, PathBuf};
use std::time::Duration;

use mqmt_proto::transport::{self, Authed};
use mqmt_proto::v1::coordinator_client::CoordinatorClient;
use mqmt_proto::v1::{
    AnnounceRequest, Assignment, AssignmentsRequest, EndpointsRequest, HeartbeatRequest, JobState,
    Notice, RegisterWorkerRequest, ReportRequest, StateChange, WorkerRole, report_request,
};
use tokio_stream::StreamExt;
use tokio_util::sync::CancellationToken;
use tracing::Instrument;

use self::procs::{Actor, Proc, stop_all};
use self::roles::{JobCtx, supervise_actors};
use job::roles::Outcome as LearnerExit;
use job::{JobDir, settings};
use mqmt_proto::flags::TokenArgs;

/// What the worker counts for Prometheus (`mqmt_worker_*`).
pub(crate) struct Counters {
    pub(crate) running: mqmt_proto::metrics::FGauge,
    pub(crate) restarts: mqmt_proto::metrics::CounterFamily,
}

/// The worker's series, registered on first use.
pub(crate) fn counters() -> &'static Counters {
    static C: std::sync::OnceLock<Counters> = std::sync::OnceLock::new();
    C.get_or_init(|| Counters {
        running: mqmt_proto::metrics::gauge(
            "mqmt_worker_jobs_running",
            "Jobs (or hosts' parts of jobs) this worker runs now.",
        ),
        restarts: mqmt_proto::metrics::counter_family(
            "mqmt_worker_restarts",
            "Processes of a job started again after one died, by job and role.",
        ),
    })
}

/// Why a worker stopped other than being asked to.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Its settings cannot run, or the coordinator refused it.
    #[error("{0}")]
    Input(String),
    /// The coordinator cannot be reached, or dropped this worker.
    #[error("{0}")]
    Coordinator(String),
    /// The coordinator's address is wrong.
    #[error(transparent)]
    Transport(#[from] transport::Error),
}

/// Why a job's processes could not go on; its text is what the job's
/// events and failure say.
#[derive(Debug, thiserror::Error)]
pub(super) enum Failure {
    /// The job's settings or files are not a job that can run.
    #[error(transparent)]
    Job(#[from] job::JobError),
    /// The assignment is not one this worker can take.
    #[error("{0}")]
    Assignment(String),
    /// The job's files could not be written.
    #[error("writing the job's files: {0}")]
    Files(std::io::Error),
    /// A role's process could not be started.
    #[error("{what}: {source}")]
    Spawn {
        /// What was started, in words ("starting the learner").
        what: String,
        /// Why.
        source: std::io::Error,
    },
    /// A role never said where it listens.
    #[error("the {role}: {reason} ({tail})")]
    NotReady {
        /// The role.
        role: String,
        /// Why.
        reason: transport::Error,
        /// The end of its log.
        tail: String,
    },
    /// A role's process ended.
    #[error("the {role} {how} ({tail})")]
    Exited {
        /// The role.
        role: String,
        /// How it ended, in words ("exited with …", "died").
        how: String,
        /// The end of its log.
        tail: String,
    },
    /// An actor crashed more often than a job allows.
    #[error("{role} crashed {times} times, last with {status} ({tail})")]
    CrashedTooOften {
        /// The actor.
        role: String,
        /// How often.
        times: u32,
        /// Its last exit status.
        status: String,
        /// The end of its log.
        tail: String,
    },
    /// The learner or the shard died more often than a job allows.
    #[error("{last}; it died {deaths} times")]
    DiedTooOften {
        /// The last death.
        last: Box<Failure>,
        /// How often.
        deaths: u32,
    },
    /// The coordinator did not take a role's address.
    #[error("announcing the {kind}: {reason}")]
    Announce {
        /// The role.
        kind: String,
        /// The coordinator's answer.
        reason: String,
    },
}

/// How a job's processes ended.
enum Outcome {
    Succeeded,
    Failed(Failure),
    /// It died (a signal, a panic, an error that may pass): worth going on
    /// from the newest checkpoint.
    Crashed(Failure),
    Cancelled,
    /// This worker's part is over, but not the job (a rollout host, or a
    /// worker asked to stop): the coordinator decides what happens next.
    Left,
}

/// Whether the coordinator has ended the job: cancelled, or failed (it
/// could not keep the job's checkpoint). A job still starting up might
/// not report for a while, so the worker asks.
async fn ended_at_coordinator(client: &mut CoordinatorClient<Authed>, id: &str) -> bool {
    client
        .get_job(mqmt_proto::v1::GetJobRequest {
            job_id: id.to_string(),
        })
        .await
        .is_ok_and(|j| {
            matches!(
                j.into_inner().state(),
                JobState::Cancelled | JobState::Failed
            )
        })
}

/// Reports what happened to the job's processes, for its event log.
async fn notice(client: &mut CoordinatorClient<Authed>, id: &str, source: &str, message: String) {
    let _ = client
        .report(ReportRequest {
            job_id: id.to_string(),
            kind: Some(report_request::Kind::Notice(Notice {
                source: source.to_string(),
                message,
            })),
        })
        .await;
}

/// Tells the coordinator where a role of the job listens.
async fn announce(
    client: &mut CoordinatorClient<Authed>,
    ctx: &JobCtx<'_>,
    worker: &str,
    kind: &str,
    addr: &str,
) -> Result<(), Failure> {
    client
        .announce(AnnounceRequest {
            job_id: ctx.id.clone(),
            worker_id: worker.to_string(),
            kind: kind.to_string(),
            address: transport::advertised(addr, &ctx.cfg.advertise),
            run: ctx.run,
        })
        .await
        .map(|_| ())
        .map_err(|s| Failure::Announce {
            kind: kind.to_string(),
            reason: s.message().to_string(),
        })
}

/// The learner's outcome from its exit status.
fn learner_outcome(learner: &mut Proc) -> Option<Outcome> {
    let Ok(Some(status)) = learner.child.try_wait() else {
        return None;
    };
    Some(match status.code() {
        Some(0) => Outcome::Succeeded,
        Some(c) if LearnerExit::from_exit_code(c) == Some(LearnerExit::Cancelled) => {
            Outcome::Cancelled
        }
        // Asked to stop (a signal to the whole group): the job goes back
        // to the queue when this worker leaves, not to failed.
        Some(c) if LearnerExit::from_exit_code(c) == Some(LearnerExit::Terminated) => Outcome::Left,
        // Bad input: the same again would fail the same way.
        Some(2) => Outcome::Failed(learner.exited(&status)),
        _ => Outcome::Crashed(learner.exited(&status)),
    })
}

/// The job's outcome once its learner is done, or this worker was asked to
/// stop: then it drains first (the learner checkpoints; the job goes back
/// to the queue when this worker is gone).
async fn learner_turn(learner: &mut Proc, shutdown: &CancellationToken) -> Option<Outcome> {
    if shutdown.is_cancelled() {
        learner.terminate(Duration::from_secs(25)).await;
        return Some(Outcome::Left);
    }
    learner_outcome(learner)
}

/// Runs one job (or this host's part of it) to its end.
async fn run_job(
    cfg: &Config,
    client: &mut CoordinatorClient<Authed>,
    worker: &str,
    a: Assignment,
    shutdown: &CancellationToken,
) -> Outcome {
    let role = a.role();
    // Counted while it runs; its restart series go with it.
    struct Running(String);
    impl Drop for Running {
        fn drop(&mut self) {
            let c = counters();
            c.running.dec();
            for role in ["learner", "replay", "actor"] {
                c.restarts.remove(&mqmt_proto::metrics::labels(&[
                    ("job_id", &self.0),
                    ("role", role),
                ]));
            }
        }
    }
    let c = counters();
    c.running.inc();
    // At 0 from the start, so that the first restart is an increase.
    for role in ["learner", "replay", "actor"] {
        let _ = c.restarts.get_or_create(&mqmt_proto::metrics::labels(&[
            ("job_id", &a.job_id),
            ("role", role),
        ]));
    }
    let _running = Running(a.job_id.clone());
    let Some(spec) = a.spec else {
        return Outcome::Failed(Failure::Assignment("the assignment had no spec".into()));
    };
    if let Err(e) = crate::store::valid_job_id(&a.job_id) {
        return Outcome::Failed(Failure::Assignment(e.to_string()));
    }
    let dir = cfg.work.join(&a.job_id);
    let _ = std::fs::remove_dir_all(&dir);
    let job = match JobDir::write(&dir, &spec) {
        Ok(j) => j,
        Err(e) => return Outcome::Failed(Failure::Files(e)),
    };
    if let Err(e) = settings(&spec) {
        return Outcome::Failed(e.into());
    }
    let ctx = JobCtx {
        cfg,
        id: a.job_id.clone(),
        run: a.run,
        job,
        actors: if spec.actors > 0 {
            spec.actors
        } else {
            cfg.actors.max(1)
        },
        spec,
        service: format!("mqmt/{}/{}", a.job_id, std::process::id()),
        token: TokenArgs {
            token_file: cfg.token_file.clone(),
        },
        resume: None,
        start_step: 0,
        shutdown: shutdown.clone(),
    };
    let mut ctx = ctx;
    if role != WorkerRole::Rollout {
        // A job run before (requeued: its worker or the coordinator went
        // away) goes on from the newest checkpoint it uploaded.
        if let Some((path, steps)) = uploaded_resume_point(client, &ctx, "resume", false).await {
            ctx.resume = Some(path);
            ctx.start_step = steps;
        }
    }
    match role {
        WorkerRole::All => whole::run_whole(&mut ctx, client).await,
        WorkerRole::Learner => match whole::run_learner(&mut ctx, client, worker).await {
            Outcome::Crashed(reason) => Outcome::Failed(reason),
            o => o,
        },
        WorkerRole::Rollout => rollout::run_rollout(&ctx, client, worker, a.host_index).await,
    }
}

/// The newest checkpoint of the job at the coordinator that training can
/// go on from (with `trained_only`, only the trained one: none written in
/// the middle of training is downloaded), downloaded into the job's
/// directory as `NAME.safetensors`, and its step.
async fn uploaded_resume_point(
    client: &mut CoordinatorClient<Authed>,
    ctx: &JobCtx<'_>,
    name: &str,
    trained_only: bool,
) -> Option<(PathBuf, u64)> {
    let job = client
        .get_job(mqmt_proto::v1::GetJobRequest {
            job_id: ctx.id.clone(),
        })
        .await
        .ok()?
        .into_inner();
    let steps = job.spec.as_ref().map_or(u64::MAX, |s| s.steps);
    let mut train: Vec<_> = job
        .checkpoints
        .iter()
        .filter(|c| c.phase == "train" && (!trained_only || c.env_steps >= steps))
        .collect();
    train.sort_by_key(|c| std::cmp::Reverse(c.version));
    let path = ctx.job.dir.join(format!("{name}.safetensors"));
    for c in train {
        if crate::download::download(client, &ctx.id, c.version, &path)
            .await
            .is_err()
        {
            continue;
        }
        match job::checkpoint::resume_counts(&path) {
            Ok(Some((inserted, _))) => return Some((path, inserted)),
            // The trained checkpoint: only the adaptation phase is left.
            Ok(None) if c.env_steps >= steps => {
                return Some((path, c.env_steps));
            }
            _ => {}
        }
    }
    let _ = std::fs::remove_file(&path);
    None
}

/// The newest checkpoint the job's learner wrote here that the job can go
/// on from, copied aside (the next learner writes over it), its step, and
/// what it is for the job's events: the trained checkpoint once training
/// is over (the adaptation phase is left), else the newest written in the
/// middle of training.
fn local_resume_point(ctx: &JobCtx<'_>, lives: u32) -> Option<(PathBuf, u64, String)> {
    let out = ctx.job.dir.join("out");
    let path = ctx.job.dir.join(format!("resume-{lives}.safetensors"));
    if out.join(job::dir::TRAINED_MARK).exists() {
        std::fs::copy(out.join("train.safetensors"), &path).ok()?;
        let steps = job::checkpoint::Header::read(&path).ok()?.training_steps;
        return Some((
            path,
            steps,
            "the trained checkpoint: training was over".into(),
        ));
    }
    let written = out.join("train-partial.safetensors");
    let (inserted, updates) = job::checkpoint::resume_counts(&written).ok()??;
    std::fs::copy(&written, &path).ok()?;
    Some((
        path,
        inserted,
        format!("the checkpoint at {inserted} env steps and {updates} updates"),
    ))
}

/// Points the job's next processes at the newest checkpoint it can go on
/// from, and tells the job's events why and from where ("…; going on from
/// the checkpoint at N env steps and U updates (deaths/max)").
async fn going_on(
    ctx: &mut JobCtx<'_>,
    client: &mut CoordinatorClient<Authed>,
    reason: &Failure,
    (deaths, max): (u32, u32),
    life: u32,
) {
    let mut local = local_resume_point(ctx, life);
    if local
        .as_ref()
        .is_none_or(|(_, steps, _)| *steps < ctx.spec.steps)
    {
        // A learner killed after uploading the trained checkpoint and before
        // marking it here: the coordinator has it, so training is over.
        let name = format!("resume-{life}-uploaded");
        if let Some((path, steps)) = uploaded_resume_point(client, ctx, &name, true).await {
            if steps >= ctx.spec.steps && local.as_ref().is_none_or(|(_, s, _)| *s < steps) {
                let what = "the trained checkpoint: training was over".to_string();
                local = Some((path, steps, what));
            } else {
                let _ = std::fs::remove_file(path);
            }
        }
    }
    let from = match local {
        Some((path, inserted, what)) => {
            ctx.resume = Some(path);
            ctx.start_step = inserted;
            what
        }
        None if ctx.resume.is_some() => format!(
            "the checkpoint at {} env steps it started from",
            ctx.start_step
        ),
        None => "the start: no checkpoint yet".to_string(),
    };
    let line = format!("{reason}; going on from {from} ({deaths}/{max})");
    tracing::info!("job {}: {line}", ctx.id);
    notice(client, &ctx.id, "worker", line).await;
}

/// Runs a worker until `shutdown` (between jobs it leaves at once; in a
/// job it drains first: the learner checkpoints) or until the coordinator
/// drops it. `probe` is marked serving once the worker is registered.
pub async fn run(
    cfg: Config,
    token: Option<String>,
    probe: Option<tonic_health::server::HealthReporter>,
    shutdown: CancellationToken,
) -> Result<(), Error> {
    let channel =
        transport::endpoint(&cfg.server, cfg.tls_ca.as_deref().map(Path::new))?.connect_lazy();
    let mut client = CoordinatorClient::new(transport::authed(channel, token.as_deref())?);
    std::fs::create_dir_all(&cfg.work)
        .map_err(|e| Error::Input(format!("--work {}: cannot create: {e}", cfg.work.display())))?;
    let host = cfg.host.clone();
    // Live from the start, serving once registered.
    transport::set_health(probe.as_ref(), false).await;
    // The coordinator may still be starting.
    let mut registered = None;
    for _ in 0..100 {
        match client
            .register_worker(RegisterWorkerRequest {
                host: host.clone(),
                actor_slots: cfg.actors,
                role: cfg.role as i32,
            })
            .await
        {
            Ok(r) => {
                registered = Some(r.into_inner());
                break;
            }
            Err(s) if s.code() == tonic::Code::Unauthenticated => {
                return Err(Error::Input(format!(
                    "the coordinator refused this worker: {}",
                    s.message()
                )));
            }
            Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
        }
    }
    let reg = registered.ok_or_else(|| {
        Error::Coordinator(format!("cannot reach the coordinator at {}", cfg.server))
    })?;
    transport::set_health(probe.as_ref(), true).await;
    // Cancelled when the coordinator no longer knows this worker.
    let dropped = CancellationToken::new();
    {
        let mut client = client.clone();
        let id = reg.worker_id.clone();
        let period = Duration::from_millis(reg.heartbeat_ms.max(100) as u64);
        let dropped = dropped.clone();
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(period).await;
                let beat = client
                    .heartbeat(HeartbeatRequest {
                        worker_id: id.clone(),
                    })
                    .await;
                if beat.is_err_and(|s| s.code() == tonic::Code::NotFound) {
                    dropped.cancel();
                    return;
                }
            }
        });
    }
    tokio::select! {
        r = serve_assignments(&cfg, &mut client, &reg.worker_id, &shutdown) => r,
        // The coordinator dropped this worker (it restarted, or heard
        // nothing for too long) and has given its job to others: stop, and
        // let the supervisor (`mqmt serve`, Kubernetes) start a fresh one.
        // Its children go with it (they are killed on drop).
        _ = dropped.cancelled() => Err(Error::Coordinator(
            "the coordinator no longer knows this worker; exiting".into(),
        )),
    }
}

/// Takes assignments and runs each to its end.
async fn serve_assignments(
    cfg: &Config,
    client: &mut CoordinatorClient<Authed>,
    worker_id: &str,
    shutdown: &CancellationToken,
) -> Result<(), Error> {
    let mut stream = client
        .assignments(AssignmentsRequest {
            worker_id: worker_id.to_string(),
        })
        .await
        .map_err(|s| Error::Coordinator(format!("assignments: {}", s.message())))?
        .into_inner();
    loop {
        // Between jobs there is nothing to drain.
        let a = tokio::select! {
            a = stream.next() => a,
            _ = shutdown.cancelled() => None,
        };
        let Some(a) = a else {
            break;
        };
        let a = a.map_err(|s| Error::Coordinator(format!("assignments: {}", s.message())))?;
        let id = a.job_id.clone();
        tracing::info!("running job {id}");
        let role = a.role();
        let outcome = run_job(cfg, client, worker_id, a, shutdown)
            .instrument(tracing::info_span!("job", job = %id))
            .await;
        let (state, reason) = match outcome {
            Outcome::Succeeded => (JobState::Succeeded, String::new()),
            Outcome::Failed(r) | Outcome::Crashed(r) => (JobState::Failed, r.to_string()),
            Outcome::Cancelled => {
                tracing::info!("job {id} ended by the coordinator");
                continue;
            }
            Outcome::Left => {
                tracing::info!("left job {id}");
                // A learner's job goes back to the queue only when its
                // worker is gone: leave with it.
                if shutdown.is_cancelled() || role != WorkerRole::Rollout {
                    return Ok(());
                }
                continue;
            }
        };
        tracing::info!("job {id} {}", state.as_str_name());
        // The job's end must reach the coordinator, or the job would stay
        // running: try again for a minute (a coordinator restarting, a
        // disk being freed), then leave it to the coordinator, which
        // requeues the jobs of a worker it no longer hears from.
        let report = ReportRequest {
            job_id: id.clone(),
            kind: Some(report_request::Kind::State(StateChange {
                state: state as i32,
                reason,
            })),
        };
        let start = std::time::Instant::now();
        while let Err(s) = client.report(report.clone()).await {
            if s.code() == tonic::Code::NotFound || start.elapsed() > Duration::from_secs(60) {
                tracing::warn!("job {id}: its end was not recorded: {}", s.message());
                break;
            }
            tokio::time::sleep(Duration::from_secs(1)).await;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A real child that exits with `code` (or is killed by a signal, for
    /// a negative one), its log holding `log`.
    async fn ended(code: i32, log: &str) -> (Proc, tempfile::TempDir) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("learner.log");
        std::fs::write(&path, log).unwrap();
        let script = if code < 0 {
            format!("kill -{} $$", -code)
        } else {
            format!("exit {code}")
        };
        let mut child = tokio::process::Command::new("sh")
            .args(["-c", &script])
            .spawn()
            .unwrap();
        child.wait().await.unwrap();
        let p = Proc {
            name: "learner".into(),
            child,
            log: path,
        };
        (p, dir)
    }

    #[tokio::test]
    async fn the_learners_exit_code_decides_what_becomes_of_the_job() {
        let (mut p, _d) = ended(0, "").await;
        assert!(matches!(learner_outcome(&mut p), Some(Outcome::Succeeded)));
        let (mut p, _d) = ended(3, "").await;
        assert!(matches!(learner_outcome(&mut p), Some(Outcome::Cancelled)));
        // Asked to stop: the job goes back to the queue, not to failed.
        let (mut p, _d) = ended(4, "").await;
        assert!(matches!(learner_outcome(&mut p), Some(Outcome::Left)));
        // Bad input fails the job at once, with the log's last lines.
        let (mut p, _d) = ended(2, "a\nb\nerror: tasks.ltl:3:4: bad\n").await;
        match learner_outcome(&mut p) {
            Some(Outcome::Failed(why)) => {
                let why = why.to_string();
                assert!(why.contains("tasks.ltl:3:4: bad"), "{why}");
                assert!(why.contains("exit status: 2"), "{why}");
            }
            _ => panic!("bad input must fail the job"),
        }
        // Anything else may pass: worth going on from a checkpoint.
        for code in [1, 101, -9] {
            let (mut p, _d) = ended(code, "").await;
            assert!(
                matches!(learner_outcome(&mut p), Some(Outcome::Crashed(_))),
                "exit {code}"
            );
        }
    }

    #[tokio::test]
    async fn a_learner_still_running_has_no_outcome_until_asked_to_stop() {
        let dir = tempfile::tempdir().unwrap();
        let child = tokio::process::Command::new("sleep")
            .arg("30")
            .kill_on_drop(true)
            .spawn()
            .unwrap();
        let mut p = Proc {
            name: "learner".into(),
            child,
            log: dir.path().join("learner.log"),
        };
        let shutdown = CancellationToken::new();
        assert!(learner_turn(&mut p, &shutdown).await.is_none());
        // Asked to stop, the worker drains the learner and leaves the job.
        shutdown.cancel();
        assert!(matches!(
            learner_turn(&mut p, &shutdown).await,
            Some(Outcome::Left)
        ));
        assert!(!p.alive());
    }

    #[test]
    fn a_failures_reason_is_the_logs_last_three_lines() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("x.log");
        std::fs::write(&log, "one\ntwo\n\nthree\nfour\n\n").unwrap();
        assert_eq!(procs::log_tail(&log), "two / three / four");
        assert_eq!(procs::log_tail(&dir.path().join("none.log")), "");
    }
}
