//! `mqmt serve`: the coordinator. Jobs live in `DATA/jobs.sqlite`,
//! checkpoints in `DATA/checkpoints/`; in local mode it starts its workers
//! itself (child processes of this binary) and restarts one that dies.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use coordinator::blobs::Blobs;
use coordinator::service::{Limits, Service};
use coordinator::store::Store;
use mqmt_proto::v1::coordinator_server::CoordinatorServer;

use super::grpc;
use super::{CliError, CliResult};

#[derive(clap::Args, Clone)]
pub struct Args {
    /// Where to listen for users and workers.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: String,
    /// Where jobs and checkpoints are kept.
    #[arg(long, default_value = "./mqmt-data")]
    pub data: String,
    /// Workers to start on this host (0: wait for remote ones).
    #[arg(long, default_value_t = 1)]
    pub local_workers: u32,
    /// Actor processes per job when a job does not say.
    #[arg(long, default_value_t = 2)]
    pub actors: u32,
    /// Write the bound address here once listening.
    #[arg(long)]
    pub ready_file: Option<String>,
    /// Restarts of one actor before its job fails (local workers).
    #[arg(long, default_value_t = 3)]
    pub max_restarts: u32,
    /// The iceoryx2 prefix for local workers.
    #[arg(long, default_value = "mqmt_")]
    pub prefix: String,
    #[command(flatten)]
    pub token: grpc::TokenArgs,
    /// Serve beyond loopback with no token (refused without this flag).
    #[arg(long)]
    pub insecure: bool,
    #[command(flatten)]
    pub tls: grpc::ServerTls,
    #[command(flatten)]
    pub health: grpc::HealthArgs,
    #[command(flatten)]
    pub metrics: grpc::MetricsArgs,
    /// A TOML file of settings every job starts from (the keys of `mqmt
    /// train --config`, and `[adapt]`); a job's own settings override them
    /// key by key.
    #[arg(long, env = "MQMT_JOB_DEFAULTS")]
    pub job_defaults: Option<String>,
    /// The certificate local workers trust for this server (default: its
    /// own `--tls-cert`, right for a self-signed one).
    #[arg(long)]
    pub workers_tls_ca: Option<String>,
}

/// Starts the coordinator on `listener`; returns when it stops (ctrl-c or
/// `shutdown`).
pub async fn serve(
    args: &Args,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> CliResult {
    let token = args.token.token()?;
    let data = PathBuf::from(&args.data);
    std::fs::create_dir_all(&data)
        .map_err(|e| CliError::Input(format!("--data {}: cannot create: {e}", data.display())))?;
    let store = Store::open(&data.join("jobs.sqlite"))
        .map_err(|e| CliError::Other(anyhow::anyhow!("{e}")))?;
    let requeued = store
        .requeue_running()
        .map_err(|e| CliError::Other(anyhow::anyhow!("{e}")))?;
    if !requeued.is_empty() {
        tracing::info!(
            "{} job(s) were running when the coordinator stopped; queued again",
            requeued.len()
        );
    }
    let defaults = match &args.job_defaults {
        Some(p) => Some(super::job::load_defaults(p)?),
        None => None,
    };
    let blobs = Blobs::open(&data.join("checkpoints"))
        .map_err(|e| CliError::Other(anyhow::anyhow!("{e}")))?;
    // The coordinator's series, with those of its local workers (each
    // writes `work/worker-<i>.prom`, its roles' merged in).
    let metrics_stop = tokio_util::sync::CancellationToken::new();
    let _stop_metrics = metrics_stop.clone().drop_guard();
    let work = data.join("work");
    args.metrics
        .start(
            &[("role", "coordinator")],
            &["state"],
            Arc::new(move || mqmt_proto::metrics::files_under(&work)),
            metrics_stop,
        )
        .await?;
    let service = Service::new(
        Arc::new(store),
        Arc::new(blobs),
        Limits::default(),
        Arc::new(move |spec: &mut mqmt_proto::v1::JobSpec| {
            if let Some(d) = &defaults {
                super::job::with_defaults(spec, d).map_err(|e| e.to_string())?;
            }
            super::job::validate(spec).map_err(|e| e.to_string())
        }),
    );
    let tls = args.tls.config()?;
    let addr: SocketAddr = listener.local_addr().map_err(anyhow::Error::from)?;
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter.set_serving::<CoordinatorServer<Service>>().await;
    let probe = args.health.start().await?;
    grpc::set_health(probe.as_ref(), true).await;
    let url = if tls.is_some() {
        // The certificate names localhost, not an IP, as a rule.
        format!("https://localhost:{}", addr.port())
    } else {
        format!("http://{addr}")
    };
    for i in 0..args.local_workers {
        let args = args.clone();
        let url = url.clone();
        tokio::spawn(async move { supervise_worker(&args, &url, i).await });
    }
    grpc::announce(args.ready_file.as_deref(), addr)?;
    tracing::info!("listening on {addr}, data in {}", data.display());
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = tls {
        builder = builder
            .tls_config(tls)
            .map_err(|e| CliError::Input(format!("--tls-cert/--tls-key: {e}")))?;
    }
    builder
        .layer(tonic::service::InterceptorLayer::new(grpc::check(token)))
        .add_service(health)
        .add_service(grpc::reflection()?)
        .add_service(
            CoordinatorServer::new(service)
                .max_decoding_message_size(grpc::MAX_MESSAGE)
                .max_encoding_message_size(grpc::MAX_MESSAGE),
        )
        .serve_with_incoming_shutdown(grpc::incoming(listener), shutdown)
        .await
        .map_err(|e| CliError::Other(anyhow::anyhow!("coordinator: {e}")))
}

/// Keeps local worker `i` running.
async fn supervise_worker(args: &Args, url: &str, i: u32) {
    let exe = match std::env::current_exe() {
        Ok(e) => e,
        Err(e) => {
            tracing::error!("cannot find this binary to start workers: {e}");
            return;
        }
    };
    let work = PathBuf::from(&args.data)
        .join("work")
        .join(format!("worker-{i}"));
    let mut crashes = 0u32;
    loop {
        let mut cmd = tokio::process::Command::new(&exe);
        cmd.env(super::grpc::PARENT_PID, std::process::id().to_string());
        cmd.args([
            "worker",
            "--server",
            url,
            "--work",
            &work.display().to_string(),
            "--host",
            &format!("local-{i}"),
            "--actors",
            &args.actors.to_string(),
            "--prefix",
            &args.prefix,
            "--exit-with-parent",
            "--max-restarts",
            &args.max_restarts.to_string(),
        ])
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
        if args.metrics.enabled() {
            let file = work.with_extension("prom");
            cmd.args(["--metrics-file", &file.display().to_string()]);
        }
        if let Some(f) = &args.token.token_file {
            cmd.args(["--token-file", f]);
        }
        if let Some(ca) = args.workers_tls_ca.as_ref().or(args.tls.tls_cert.as_ref()) {
            cmd.args(["--tls-ca", ca]);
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

pub fn run(args: &Args) -> CliResult {
    let rt = tokio::runtime::Runtime::new().map_err(anyhow::Error::from)?;
    let _in_role = tracing::info_span!("serve").entered();
    grpc::refuse_unprotected(
        "serve --listen",
        &args.listen,
        &args.token.token()?,
        args.insecure,
    )?;
    rt.block_on(async {
        let listener = grpc::bind(&args.listen).await?;
        // SIGTERM (Kubernetes) or ^C: stop taking calls, finish the open
        // ones; the job store is consistent after every write.
        let shutdown = grpc::shutdown_on_signals();
        tokio::select! {
            r = serve(args, listener, shutdown.clone().cancelled_owned()) => r,
            // Workers' assignment streams never end by themselves.
            _ = async {
                shutdown.cancelled().await;
                tokio::time::sleep(Duration::from_secs(5)).await;
            } => {
                tracing::info!("stopped");
                Ok(())
            }
        }
    })
}
