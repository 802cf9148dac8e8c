//! The command-line side of the transport: the process's signals and its
//! parent, and channels from flags; the flags themselves are
//! [`mqmt_proto::flags`], the rest [`mqmt_proto::transport`].

use std::path::Path;
use std::time::Duration;

pub use mqmt_proto::flags::{ClientTls, MetricsArgs, TokenArgs, refuse_unprotected};
pub use mqmt_proto::transport::{self, Authed, MAX_MESSAGE, announce, authed, bind, channel};
use tonic::transport::{Channel, Endpoint};

/// A lazily connecting channel to `url` (an `http://host:port` or
/// `https://host:port` address, or a bare `host:port`), trusting `tls`'s
/// certificate for `https`.
pub fn channel_tls(url: &str, tls: &ClientTls) -> Result<Channel, super::CliError> {
    Ok(endpoint(url, tls)?.connect_lazy())
}

/// [`channel_tls`]'s endpoint, for a caller that sets more.
pub fn endpoint(url: &str, tls: &ClientTls) -> Result<Endpoint, super::CliError> {
    Ok(transport::endpoint(
        url,
        tls.tls_ca.as_deref().map(Path::new),
    )?)
}

pub use job::roles::PARENT_PID;

/// How long an orphaned role has to drain after its SIGTERM before it is
/// killed: the learner's grace when its worker stops it.
const ORPHAN_GRACE: Duration = Duration::from_secs(25);

/// Stops this process as the one that started it would have, once that
/// one is gone (a worker stops its children when it stops, but cannot
/// when it is killed): SIGTERM, on which a role drains as on any SIGTERM
/// ([`shutdown_on_signals`]), then SIGKILL if it is still running after
/// [`ORPHAN_GRACE`]. The parent is the `MQMT_PARENT_PID` the spawner set
/// where there is one: a parent killed while this process was starting
/// has already left it to init, which its own parent id would not show;
/// then this fails at once ([`CliError::Orphaned`]).
pub fn stop_with_parent() -> Result<(), super::CliError> {
    use nix::sys::signal::{Signal, raise};
    let parent = std::env::var(PARENT_PID)
        .ok()
        .and_then(|p| p.parse::<u32>().ok())
        .unwrap_or_else(std::os::unix::process::parent_id);
    if std::os::unix::process::parent_id() != parent {
        return Err(super::CliError::Orphaned);
    }
    std::thread::spawn(move || {
        while std::os::unix::process::parent_id() == parent {
            std::thread::sleep(Duration::from_millis(500));
        }
        tracing::warn!("the process that started this one is gone; stopping");
        let _ = raise(Signal::SIGTERM);
        std::thread::sleep(ORPHAN_GRACE);
        tracing::error!(
            "still running {} s after its parent died; killed",
            ORPHAN_GRACE.as_secs()
        );
        let _ = raise(Signal::SIGKILL);
    });
    Ok(())
}

/// A token cancelled on SIGTERM or SIGINT (Kubernetes stopping a pod, a
/// user's ^C), so that a role drains and checkpoints instead of dying at
/// once. Needs a tokio runtime.
pub fn shutdown_on_signals() -> tokio_util::sync::CancellationToken {
    use tokio::signal::unix::{SignalKind, signal};
    let token = tokio_util::sync::CancellationToken::new();
    let (Ok(mut term), Ok(mut int)) = (
        signal(SignalKind::terminate()),
        signal(SignalKind::interrupt()),
    ) else {
        return token;
    };
    let cancel = token.clone();
    tokio::spawn(async move {
        tokio::select! {
            _ = term.recv() => {}
            _ = int.recv() => {}
        }
        cancel.cancel();
    });
    token
}

/// A role process's runtime, with its shutdown (SIGTERM and SIGINT,
/// [`shutdown_on_signals`]) and its Prometheus series written or served as
/// its flags say until it finishes.
pub struct RoleRuntime<'a> {
    rt: tokio::runtime::Runtime,
    /// Cancelled when the role is asked to stop.
    pub shutdown: tokio_util::sync::CancellationToken,
    metrics: &'a MetricsArgs,
}

impl<'a> RoleRuntime<'a> {
    /// Starts the runtime and the series (labelled `labels`; `reserved`
    /// are the label keys the role's own series use).
    pub fn start(
        metrics: &'a MetricsArgs,
        labels: &[(&str, &str)],
        reserved: &[&str],
    ) -> Result<RoleRuntime<'a>, super::CliError> {
        let rt = tokio::runtime::Runtime::new().map_err(anyhow::Error::from)?;
        let shutdown = rt.block_on(async { shutdown_on_signals() });
        rt.block_on(metrics.start(
            labels,
            reserved,
            mqmt_proto::metrics::no_children(),
            shutdown.clone(),
        ))?;
        Ok(RoleRuntime {
            rt,
            shutdown,
            metrics,
        })
    }

    /// Runs `f` inside the runtime (it may spawn tasks and block on them).
    pub fn run<T>(&self, f: impl FnOnce() -> T) -> T {
        let _entered = self.rt.enter();
        f()
    }

    /// Runs `future` to its end on the runtime.
    pub fn block_on<F: std::future::Future>(&self, future: F) -> F::Output {
        self.rt.block_on(future)
    }

    /// Writes the series a last time (the worker reads the role's final
    /// counts), and leaves: a blocking task left in the runtime (a name
    /// lookup) must not hold the exit past the worker's grace.
    pub fn finish(self) {
        self.metrics.finish();
        self.rt.shutdown_timeout(Duration::from_secs(1));
    }
}
