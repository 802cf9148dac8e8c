//! `mqmt worker`: a worker ([`coordinator::worker`]), set up from its
//! flags.

use std::path::PathBuf;

use coordinator::worker::{Config, Error};
use mqmt_proto::v1::WorkerRole;

use super::grpc;
use super::{CliError, CliResult};

#[derive(clap::Args, Clone)]
pub struct Args {
    /// The coordinator.
    #[arg(long, env = "MQMT_SERVER", default_value = "http://127.0.0.1:50051")]
    pub server: String,
    /// What this worker runs: `all` (whole jobs on this host), `learner`
    /// (the learners of jobs with rollout hosts) or `rollout` (one host's
    /// replay shard and actors of such a job).
    #[arg(long, env = "MQMT_ROLE", default_value = "all")]
    pub role: String,
    /// The name or IP other hosts reach this one by (a Kubernetes pod's
    /// DNS name or IP). Set, the learner and the shard listen on every
    /// interface and are announced under it; empty, they stay on loopback.
    #[arg(long, env = "MQMT_ADVERTISE", default_value = "")]
    pub advertise: String,
    /// The port of a rollout host's replay shard (0: a free one). A shard
    /// that dies is started again on the same port.
    #[arg(long, env = "MQMT_SHARD_PORT", default_value_t = 0)]
    pub shard_port: u16,
    /// The port of the learner's `WatchWeights` (0: a free one).
    #[arg(long, env = "MQMT_LEARNER_PORT", default_value_t = 0)]
    pub learner_port: u16,
    /// Where job directories go.
    #[arg(long, default_value = "./mqmt-worker")]
    pub work: String,
    /// This host's name, as the coordinator shows it (default: the
    /// machine's hostname).
    #[arg(long, env = "MQMT_HOST", default_value = "")]
    pub host: String,
    /// Actor processes per job when the job does not say.
    #[arg(long, default_value_t = 2)]
    pub actors: u32,
    /// The iceoryx2 prefix of this host's deployment.
    #[arg(long, default_value = "mqmt_")]
    pub prefix: String,
    /// Exit when the process that started this one exits (how `mqmt
    /// serve` starts its local workers).
    #[arg(long)]
    pub exit_with_parent: bool,
    /// Run no actors here: publish each actor's command in this directory
    /// for the actor containers beside this one (`mqmt actor --follow DIR
    /// --slot I`), which must see `--work` and `/dev/shm` too.
    #[arg(long, env = "MQMT_EXTERNAL_ACTORS")]
    pub external_actors: Option<String>,
    /// Restarts of one actor, or of a job's learner or replay shard, before
    /// the job fails.
    #[arg(long, default_value_t = 3)]
    pub max_restarts: u32,
    #[command(flatten)]
    pub token: grpc::TokenArgs,
    /// With `--advertise`, serve the learner and the shard beyond loopback
    /// with no token (refused without this flag).
    #[arg(long)]
    pub insecure: bool,
    #[command(flatten)]
    pub tls: grpc::ClientTls,
    #[command(flatten)]
    pub health: grpc::HealthArgs,
    #[command(flatten)]
    pub metrics: grpc::MetricsArgs,
}

impl Args {
    fn role(&self) -> WorkerRole {
        match self.role.as_str() {
            "learner" => WorkerRole::Learner,
            "rollout" => WorkerRole::Rollout,
            _ => WorkerRole::All,
        }
    }

    fn role_checked(&self) -> Result<(), CliError> {
        match self.role.as_str() {
            "all" | "learner" | "rollout" => Ok(()),
            other => Err(CliError::Input(format!(
                "--role {other}: use all, learner or rollout"
            ))),
        }
    }

    fn host_name(&self) -> String {
        if self.host.is_empty() {
            std::fs::read_to_string("/proc/sys/kernel/hostname")
                .map(|h| h.trim().to_string())
                .unwrap_or_else(|_| "worker".into())
        } else {
            self.host.clone()
        }
    }
}

impl Args {
    /// The worker's settings from the flags; `json_logs`: its roles log
    /// JSON as it does.
    fn config(&self, json_logs: bool) -> Result<Config, CliError> {
        self.role_checked()?;
        Ok(Config {
            server: self.server.clone(),
            tls_ca: self.tls.tls_ca.clone(),
            token_file: self.token.token_file.clone(),
            role: self.role(),
            advertise: self.advertise.clone(),
            shard_port: self.shard_port,
            learner_port: self.learner_port,
            work: PathBuf::from(&self.work),
            host: self.host_name(),
            actors: self.actors,
            prefix: self.prefix.clone(),
            external_actors: self.external_actors.clone(),
            max_restarts: self.max_restarts,
            log_format: json_logs.then(|| "json".to_string()),
            metrics: self.metrics.enabled(),
            metrics_labels: self.metrics.metrics_label.clone(),
        })
    }
}

/// Runs a worker in the current runtime until SIGTERM (or `shutdown`).
pub async fn serve_jobs(
    args: Args,
    json_logs: bool,
    shutdown: tokio_util::sync::CancellationToken,
) -> CliResult {
    use tracing::Instrument;
    let config = args.config(json_logs)?;
    let token = args.token.token()?;
    if !args.advertise.is_empty() {
        grpc::refuse_unprotected("worker --advertise", &args.advertise, &token, args.insecure)?;
    }
    let probe = args.health.start().await?;
    // Its own series, with those its roles write in their jobs' folders.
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
    coordinator::worker::run(config, token, probe, shutdown)
        .instrument(span)
        .await
        .map_err(|e| match e {
            Error::Input(m) => CliError::Input(m),
            Error::Transport(e) => e.into(),
            e => CliError::Other(e.into()),
        })
}

pub fn run(args: &Args, json_logs: bool) -> CliResult {
    if args.exit_with_parent {
        grpc::exit_with_parent();
    }
    let rt = tokio::runtime::Runtime::new().map_err(anyhow::Error::from)?;
    rt.block_on(async {
        let shutdown = grpc::shutdown_on_signals();
        serve_jobs(args.clone(), json_logs, shutdown).await
    })
}
