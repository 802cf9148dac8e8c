//! A worker's settings ([`Config`]) from its flags ([`WorkerArgs`]), and
//! [`serve`]: the `mqmt worker` process, its probe and its series set up
//! around [`run`](super::run).

use std::path::PathBuf;

use job::roles::{LogFormat, WorkerArgs};
use mqmt_proto::flags::refuse_unprotected;
use mqmt_proto::v1::WorkerRole;
use tokio_util::sync::CancellationToken;
use tracing::Instrument;

use super::Error;

/// Everything a worker runs with.
#[derive(Clone, Debug)]
pub struct Config {
    /// The coordinator.
    pub server: String,
    /// Trust this PEM certificate for an `https://` coordinator.
    pub tls_ca: Option<String>,
    /// The token file every child is given (else they read `MQMT_TOKEN`).
    pub token_file: Option<String>,
    /// What this worker runs: whole jobs, the learners of jobs with
    /// rollout hosts, or one host's replay shard and actors of such a job.
    pub role: WorkerRole,
    /// The name or IP other hosts reach this one by. Set, the learner and
    /// the shard listen on every interface and are announced under it;
    /// empty, they stay on loopback.
    pub advertise: String,
    /// The port of a rollout host's replay shard (0: a free one).
    pub shard_port: u16,
    /// The port of the learner's `WatchWeights` (0: a free one).
    pub learner_port: u16,
    /// Where job directories go.
    pub work: PathBuf,
    /// This host's name, as the coordinator shows it.
    pub host: String,
    /// Actor processes per job when the job does not say.
    pub actors: u32,
    /// The iceoryx2 prefix of this host's deployment.
    pub prefix: String,
    /// Publish each actor's command in this directory for actor
    /// containers to follow, instead of running actors here.
    pub external_actors: Option<String>,
    /// Restarts of one actor, or of a job's learner or replay shard,
    /// before the job fails.
    pub max_restarts: u32,
    /// The log format its roles are given (`--log-format`), when not the
    /// default.
    pub log_format: Option<job::roles::LogFormat>,
    /// Whether its roles write their Prometheus series into the job's
    /// folder (`--metrics-file`), for this worker to serve with its own.
    pub metrics: bool,
    /// The labels (`KEY=VALUE`) the worker's series carry, which its
    /// roles' carry too.
    pub metrics_labels: Vec<String>,
}

impl Config {
    /// The settings `args` give; its roles log as `log_format` says.
    pub fn from_args(args: &WorkerArgs, log_format: Option<LogFormat>) -> Result<Config, Error> {
        let role = match args.role.as_str() {
            "all" => WorkerRole::All,
            "learner" => WorkerRole::Learner,
            "rollout" => WorkerRole::Rollout,
            other => {
                return Err(Error::Input(format!(
                    "--role {other}: use all, learner or rollout"
                )));
            }
        };
        let host = if args.host.is_empty() {
            std::fs::read_to_string("/proc/sys/kernel/hostname")
                .map(|h| h.trim().to_string())
                .unwrap_or_else(|_| "worker".into())
        } else {
            args.host.clone()
        };
        Ok(Config {
            server: args.server.clone(),
            tls_ca: args.tls.tls_ca.clone(),
            token_file: args.token.token_file.clone(),
            role,
            advertise: args.advertise.clone(),
            shard_port: args.shard_port,
            learner_port: args.learner_port,
            work: PathBuf::from(&args.work),
            host,
            actors: args.actors,
            prefix: args.prefix.clone(),
            external_actors: args.external_actors.clone(),
            max_restarts: args.max_restarts,
            log_format,
            metrics: args.metrics.enabled(),
            metrics_labels: args.metrics.metrics_label.clone(),
        })
    }
}

/// A worker as `args` set it up: its token, its probe and its series
/// (with those its roles write in their jobs' folders), then [`run`](super::run)
/// until `shutdown`. Call it from a runtime.
pub async fn serve(
    args: &WorkerArgs,
    log_format: Option<LogFormat>,
    shutdown: CancellationToken,
) -> Result<(), Error> {
    let config = Config::from_args(args, log_format)?;
    let token = args.token.token()?;
    if !args.advertise.is_empty() {
        refuse_unprotected("worker --advertise", &args.advertise, &token, args.insecure)?;
    }
    let probe = args.health.start().await?;
    let work = config.work.clone();
    args.metrics
        .start(
            &[("worker", &config.host)],
            // Its restart series are by job and role; its roles' series
            // carry job_id, role and actor.
            &["job_id", "role", "actor"],
            std::sync::Arc::new(move || mqmt_proto::metrics::files_under(&work)),
            shutdown.clone(),
        )
        .await?;
    let span = tracing::info_span!("worker", host = %config.host);
    super::run(config, token, probe, shutdown)
        .instrument(span)
        .await
}
