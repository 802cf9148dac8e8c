//! What every server and client of the service shares: binding and
//! announcing an address, the token, health and reflection, channels.

use std::net::SocketAddr;
use std::path::Path;
use std::time::Duration;

use anyhow::{Context, Result, anyhow};
use coordinator::auth::{Attach, Check};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{
    Certificate, Channel, ClientTlsConfig, Endpoint, Identity, ServerTlsConfig,
};

/// The largest message any server or client takes (a sampled batch, a
/// chunk of weights or of a checkpoint is far smaller).
pub const MAX_MESSAGE: usize = 64 << 20;

/// The token shared flags: `--token-file`, else `MQMT_TOKEN`.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct TokenArgs {
    /// A file whose first line is the bearer token (else the MQMT_TOKEN
    /// environment variable; neither: no token).
    #[arg(long)]
    pub token_file: Option<String>,
}

impl TokenArgs {
    /// The token, if one is configured.
    pub fn token(&self) -> Result<Option<String>, super::CliError> {
        coordinator::auth::load_token(self.token_file.as_deref().map(Path::new))
            .map_err(super::CliError::Input)
    }
}

/// A server's TLS flags: both or neither.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct ServerTls {
    /// Serve TLS with this PEM certificate (chain) ...
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<String>,
    /// ... and this PEM private key.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<String>,
}

impl ServerTls {
    /// The rustls configuration, when TLS is asked for.
    pub fn config(&self) -> Result<Option<ServerTlsConfig>, super::CliError> {
        let (Some(cert), Some(key)) = (&self.tls_cert, &self.tls_key) else {
            return Ok(None);
        };
        let read = |p: &str| {
            std::fs::read(p).map_err(|e| super::CliError::Input(format!("{p}: cannot read: {e}")))
        };
        Ok(Some(
            ServerTlsConfig::new().identity(Identity::from_pem(read(cert)?, read(key)?)),
        ))
    }
}

/// A client's TLS flag.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct ClientTls {
    /// Trust this PEM certificate (a CA, or a self-signed server's own) for
    /// `https://` servers; without it, the system's roots.
    #[arg(long)]
    pub tls_ca: Option<String>,
}

/// Binds `addr` (port 0 picks a free one).
pub async fn bind(addr: &str) -> Result<tokio::net::TcpListener, super::CliError> {
    tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| super::CliError::Input(format!("--listen {addr}: cannot listen: {e}")))
}

/// Writes the bound address to `path` (atomically), for the process that
/// started this one.
pub fn announce(path: Option<&str>, addr: SocketAddr) -> Result<()> {
    let Some(path) = path else {
        return Ok(());
    };
    let tmp = format!("{path}.tmp");
    std::fs::write(&tmp, addr.to_string()).with_context(|| format!("writing {tmp}"))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {path}"))?;
    Ok(())
}

/// A server's accepted connections, with Nagle's algorithm off: a
/// response written as a headers frame and then a small data frame would
/// otherwise wait for the client's delayed ACK (40 ms on Linux).
pub fn incoming(listener: tokio::net::TcpListener) -> tonic::transport::server::TcpIncoming {
    tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true))
}

/// Waits for a child to announce its address in `path`.
pub async fn wait_announced(
    path: &Path,
    timeout: Duration,
    alive: impl Fn() -> bool,
) -> Result<String> {
    let start = std::time::Instant::now();
    loop {
        if let Ok(text) = std::fs::read_to_string(path) {
            return Ok(text.trim().to_string());
        }
        if !alive() {
            return Err(anyhow!("it exited before it was listening"));
        }
        if start.elapsed() > timeout {
            return Err(anyhow!("not listening after {timeout:?}"));
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// The server-side token check.
pub fn check(token: Option<String>) -> Check {
    Check::new(token)
}

/// Reflection over `mqmt.v1` and the health service.
pub fn reflection() -> Result<
    tonic_reflection::server::v1::ServerReflectionServer<
        impl tonic_reflection::server::v1::ServerReflection,
    >,
> {
    tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(mqmt_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| anyhow!("reflection: {e}"))
}

/// A lazily connecting channel to `url` (an `http://host:port` or
/// `https://host:port` address, or a bare `host:port`), trusting `tls`'s
/// certificate for `https`.
pub fn channel_tls(url: &str, tls: &ClientTls) -> Result<Channel, super::CliError> {
    Ok(endpoint(url, tls)?.connect_lazy())
}

/// [`channel_tls`]'s endpoint, for a caller that sets more.
pub fn endpoint(url: &str, tls: &ClientTls) -> Result<Endpoint, super::CliError> {
    let url = if url.contains("://") {
        url.to_string()
    } else {
        format!("http://{url}")
    };
    let mut endpoint = Endpoint::from_shared(url.clone())
        .map_err(|e| super::CliError::Input(format!("{url}: not a server address: {e}")))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true);
    if url.starts_with("https://") {
        let config = match &tls.tls_ca {
            Some(p) => {
                let pem = std::fs::read(p)
                    .map_err(|e| super::CliError::Input(format!("{p}: cannot read: {e}")))?;
                ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem))
            }
            None => ClientTlsConfig::new().with_native_roots(),
        };
        endpoint = endpoint
            .tls_config(config)
            .map_err(|e| super::CliError::Input(format!("{url}: TLS: {e}")))?;
    } else if tls.tls_ca.is_some() {
        return Err(super::CliError::Input(format!(
            "--tls-ca given for {url}: use an https:// address"
        )));
    }
    Ok(endpoint)
}

/// A lazily connecting plain channel (the processes of one job on one
/// host).
pub fn channel(url: &str) -> Result<Channel, super::CliError> {
    channel_tls(url, &ClientTls::default())
}

/// A channel with the token attached to every call.
pub type Authed = InterceptedService<Channel, Attach>;

/// Attaches `token` to `channel`.
pub fn authed(channel: Channel, token: Option<&str>) -> Result<Authed, super::CliError> {
    let attach = Attach::new(token).map_err(super::CliError::Input)?;
    Ok(InterceptedService::new(channel, attach))
}

/// Exits this process when the one that started it is gone (the worker
/// kills its children when it stops, but not when it is killed).
pub fn exit_with_parent() {
    let parent = std::os::unix::process::parent_id();
    std::thread::spawn(move || {
        loop {
            std::thread::sleep(Duration::from_millis(500));
            if std::os::unix::process::parent_id() != parent {
                std::process::exit(3);
            }
        }
    });
}

/// Now, in microseconds since the epoch.
pub fn now_us() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as i64)
}

static TERMINATING: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Sets [`terminating`] on SIGTERM or SIGINT (Kubernetes stopping a pod,
/// a user's ^C) instead of dying at once, so the role can drain and
/// checkpoint. Needs a tokio runtime.
pub fn watch_sigterm() {
    use tokio::signal::unix::{SignalKind, signal};
    let (Ok(mut term), Ok(mut int)) = (
        signal(SignalKind::terminate()),
        signal(SignalKind::interrupt()),
    ) else {
        return;
    };
    tokio::spawn(async move {
        tokio::select! {
            _ = term.recv() => {}
            _ = int.recv() => {}
        }
        TERMINATING.store(true, std::sync::atomic::Ordering::SeqCst);
    });
}

/// Whether this process has been asked to stop.
pub fn terminating() -> bool {
    TERMINATING.load(std::sync::atomic::Ordering::SeqCst)
}

/// Resolves once this process has been asked to stop.
pub async fn until_terminating() {
    while !terminating() {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// `addr` as other hosts reach it: its port on `host` (a name or an IP;
/// empty keeps `addr`, for processes on one host).
pub fn advertised(addr: &str, host: &str) -> String {
    if host.is_empty() {
        return addr.to_string();
    }
    let port = addr.rsplit(':').next().unwrap_or("0");
    if host.contains(':') && !host.starts_with('[') {
        format!("[{host}]:{port}")
    } else {
        format!("{host}:{port}")
    }
}

/// The probe flag: a plaintext `grpc.health.v1` server on its own port,
/// without the token, for Kubernetes' gRPC probes (which send no
/// metadata). It carries health and nothing else.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct HealthArgs {
    /// Serve gRPC health (only) here, without the token, for probes.
    #[arg(long, env = "MQMT_HEALTH_LISTEN")]
    pub health_listen: Option<String>,
}

impl HealthArgs {
    /// Starts the probe server when asked for; the reporter marks the
    /// process serving or not.
    pub async fn start(
        &self,
    ) -> Result<Option<tonic_health::server::HealthReporter>, super::CliError> {
        let Some(addr) = &self.health_listen else {
            return Ok(None);
        };
        let listener = bind(addr).await?;
        let (reporter, health) = tonic_health::server::health_reporter();
        tokio::spawn(async move {
            let served = tonic::transport::Server::builder()
                .add_service(health)
                .serve_with_incoming(incoming(listener))
                .await;
            if let Err(e) = served {
                eprintln!("error: health server: {e}");
            }
        });
        Ok(Some(reporter))
    }
}

/// Marks the whole process (service "") serving or not.
pub async fn set_health(reporter: Option<&tonic_health::server::HealthReporter>, serving: bool) {
    if let Some(r) = reporter {
        let status = if serving {
            tonic_health::ServingStatus::Serving
        } else {
            tonic_health::ServingStatus::NotServing
        };
        r.set_service_status("", status).await;
    }
}
