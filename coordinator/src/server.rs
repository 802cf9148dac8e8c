//! The coordinator as a process: its store, checkpoints, token, TLS,
//! health, series and local workers assembled around the gRPC
//! [`Service`], served on a listener until a shutdown future resolves
//! ([`run`]). Its settings come from `mqmt serve`'s flags
//! ([`Config::from_args`]).

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use job::roles::{Invocation, PARENT_PID, Role, ServeArgs, WorkerArgs};
use mqmt_proto::flags::{ClientTls, HealthArgs, MetricsArgs, TokenArgs};
use mqmt_proto::transport;
use mqmt_proto::v1::JobSpec;
use mqmt_proto::v1::coordinator_server::CoordinatorServer;
use tonic::transport::ServerTlsConfig;

use crate::auth::Check;
use crate::blobs::Blobs;
use crate::service::{Limits, Service};
use crate::store::Store;

/// Why the coordinator could not start or stopped serving.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Its flags or files cannot be used (exit 2).
    #[error("{0}")]
    Input(String),
    /// A flag's address or file (exit 2).
    #[error(transparent)]
    Transport(#[from] transport::Error),
    /// Anything else: the store, the checkpoints, the server (exit 1).
    #[error("{0}")]
    Other(String),
}

/// Everything the coordinator runs with.
pub struct Config {
    /// Where jobs (`jobs.sqlite`) and checkpoints (`checkpoints/`) are
    /// kept, and local workers' directories (`work/`).
    pub data: PathBuf,
    /// The bearer token every call must carry (`None`: none).
    pub token: Option<String>,
    /// The token's file, passed on to local workers.
    pub token_file: Option<String>,
    /// TLS, when it serves it.
    pub tls: Option<ServerTlsConfig>,
    /// The certificate local workers trust for this server.
    pub workers_tls_ca: Option<String>,
    /// Settings every job starts from, under its own.
    pub job_defaults: Option<toml::Table>,
    /// Workers to start on this host.
    pub local_workers: u32,
    /// Actor processes per job, for local workers.
    pub actors: u32,
    /// Restarts of one actor before its job fails, for local workers.
    pub max_restarts: u32,
    /// The iceoryx2 prefix of local workers.
    pub prefix: String,
    /// Where the bound address is written once listening.
    pub ready_file: Option<String>,
    /// The health probe.
    pub health: HealthArgs,
    /// Where its series go.
    pub metrics: MetricsArgs,
}

impl Config {
    /// The settings `args` give, their files read (the token, the
    /// certificate and key, the job defaults, checked).
    pub fn from_args(args: &ServeArgs) -> Result<Config, Error> {
        let job_defaults = match &args.job_defaults {
            Some(path) => {
                let input = |e: job::JobError| Error::Input(e.to_string());
                let text = job::spec::read_text(path).map_err(input)?;
                Some(job::spec::defaults(path, &text).map_err(input)?)
            }
            None => None,
        };
        Ok(Config {
            data: PathBuf::from(&args.data),
            token: args.token.token()?,
            token_file: args.token.token_file.clone(),
            tls: args.tls.config()?,
            workers_tls_ca: args
                .workers_tls_ca
                .clone()
                .or_else(|| args.tls.tls_cert.clone()),
            job_defaults,
            local_workers: args.local_workers,
            actors: args.actors,
            max_restarts: args.max_restarts,
            prefix: args.prefix.clone(),
            ready_file: args.ready_file.clone(),
            health: args.health.clone(),
            metrics: args.metrics.clone(),
        })
    }
}

/// Opens the job store and the checkpoints under `data`, putting back in
/// the queue the jobs that were running when the coordinator stopped.
fn open(data: &std::path::Path) -> Result<(Store, Blobs), Error> {
    std::fs::create_dir_all(data)
        .map_err(|e| Error::Input(format!("--data {}: cannot create: {e}", data.display())))?;
    let store = Store::open(&data.join("jobs.sqlite")).map_err(|e| Error::Other(e.to_string()))?;
    let requeued = store
        .requeue_running()
        .map_err(|e| Error::Other(e.to_string()))?;
    if !requeued.is_empty() {
        tracing::info!(
            "{} job(s) were running when the coordinator stopped; queued again",
            requeued.len()
        );
    }
    let blobs = Blobs::open(&data.join("checkpoints")).map_err(|e| Error::Other(e.to_string()))?;
    Ok((store, blobs))
}

/// Serves the coordinator on `listener` until `shutdown` resolves, with
/// `config.local_workers` workers of its own.
pub async fn run(
    config: Config,
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), Error> {
    let (store, blobs) = open(&config.data)?;
    // The coordinator's series, with those of its local workers (each
    // writes `work/worker-<i>.prom`, its roles' merged in).
    let metrics_stop = tokio_util::sync::CancellationToken::new();
    let _stop_metrics = metrics_stop.clone().drop_guard();
    let work = config.data.join("work");
    config
        .metrics
        .start(
            &[("role", "coordinator")],
            &["state"],
            Arc::new(move || mqmt_proto::metrics::files_under(&work)),
            metrics_stop,
        )
        .await?;
    let defaults = config.job_defaults.clone();
    let service = Service::new(
        Arc::new(store),
        Arc::new(blobs),
        Limits::default(),
        Arc::new(move |spec: &mut JobSpec| {
            if let Some(d) = &defaults {
                job::with_defaults(spec, d).map_err(|e| e.to_string())?;
            }
            job::validate(spec).map_err(|e| e.to_string())
        }),
    );
    let addr: SocketAddr = listener
        .local_addr()
        .map_err(|e| Error::Other(e.to_string()))?;
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter.set_serving::<CoordinatorServer<Service>>().await;
    let probe = config.health.start().await?;
    transport::set_health(probe.as_ref(), true).await;
    let url = if config.tls.is_some() {
        // The certificate names localhost, not an IP, as a rule.
        format!("https://localhost:{}", addr.port())
    } else {
        format!("http://{addr}")
    };
    let config = Arc::new(config);
    for i in 0..config.local_workers {
        let (config, url) = (config.clone(), url.clone());
        tokio::spawn(async move { supervise_worker(&config, &url, i).await });
    }
    transport::announce(config.ready_file.as_deref(), addr)?;
    tracing::info!("listening on {addr}, data in {}", config.data.display());
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = config.tls.clone() {
        builder = builder
            .tls_config(tls)
            .map_err(|e| Error::Input(format!("--tls-cert/--tls-key: {e}")))?;
    }
    builder
        .layer(tonic::service::InterceptorLayer::new(Check::new(
            config.token.clone(),
        )))
        .add_service(health)
        .add_service(transport::reflection()?)
        .add_service(
            CoordinatorServer::new(service)
                .max_decoding_message_size(transport::MAX_MESSAGE)
                .max_encoding_message_size(transport::MAX_MESSAGE),
        )
        .serve_with_incoming_shutdown(transport::incoming(listener), shutdown)
        .await
        .map_err(|e| Error::Other(format!("coordinator: {e}")))
}

/// Local worker `i`'s command line: whole jobs on loopback, exiting with
/// this process.
fn worker_args(config: &Config, url: &str, i: u32) -> Vec<String> {
    let work = config.data.join("work").join(format!("worker-{i}"));
    let worker = WorkerArgs {
        server: url.to_string(),
        role: "all".into(),
        work: work.display().to_string(),
        host: format!("local-{i}"),
        actors: config.actors,
        prefix: config.prefix.clone(),
        exit_with_parent: true,
        max_restarts: config.max_restarts,
        token: TokenArgs {
            token_file: config.token_file.clone(),
        },
        tls: ClientTls {
            tls_ca: config.workers_tls_ca.clone(),
        },
        metrics: MetricsArgs {
            metrics_file: config
                .metrics
                .enabled()
                .then(|| work.with_extension("prom").display().to_string()),
            ..MetricsArgs::default()
        },
        ..WorkerArgs::default()
    };
    Invocation::new(Role::Worker(worker), None).to_args()
}

/// Keeps local worker `i` running.
async fn supervise_worker(config: &Config, url: &str, i: u32) {
    let exe = match std::env::current_exe() {
        Ok(e) => e,
        Err(e) => {
            tracing::error!("cannot find this binary to start workers: {e}");
            return;
        }
    };
    let mut crashes = 0u32;
    loop {
        let mut cmd = tokio::process::Command::new(&exe);
        cmd.env(PARENT_PID, std::process::id().to_string())
            .args(worker_args(config, url, i))
            .kill_on_drop(true);
        // A local worker runs whole jobs on loopback, whatever the
        // environment says for this process.
        for var in [
            "MQMT_ROLE",
            "MQMT_ADVERTISE",
            "MQMT_SHARD_PORT",
            "MQMT_LEARNER_PORT",
            "MQMT_HEALTH_LISTEN",
            "MQMT_METRICS_LISTEN",
        ] {
            cmd.env_remove(var);
        }
        let status = match cmd.spawn() {
            Ok(mut child) => child.wait().await,
            Err(e) => Err(e),
        };
        crashes += 1;
        tracing::warn!("local worker {i} stopped ({status:?}); restarting");
        tokio::time::sleep(Duration::from_millis(500 * crashes.min(20) as u64)).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_local_worker_runs_whole_jobs_on_loopback_and_leaves_with_its_server() {
        let args = ServeArgs {
            data: "/d".into(),
            actors: 3,
            max_restarts: 5,
            prefix: "p_".into(),
            ..ServeArgs::default()
        };
        let config = Config::from_args(&args).unwrap();
        let argv = worker_args(&config, "http://127.0.0.1:9", 1);
        let Role::Worker(w) = Invocation::from_args(&argv).unwrap().role else {
            panic!("{argv:?} is not a worker");
        };
        assert_eq!(w.server, "http://127.0.0.1:9");
        assert_eq!((w.role.as_str(), w.advertise.as_str()), ("all", ""));
        assert_eq!(
            (w.work.as_str(), w.host.as_str()),
            ("/d/work/worker-1", "local-1")
        );
        assert_eq!((w.actors, w.max_restarts, w.prefix.as_str()), (3, 5, "p_"));
        assert!(w.exit_with_parent);
        assert_eq!(w.metrics.metrics_file, None, "no series asked for");
    }
}
