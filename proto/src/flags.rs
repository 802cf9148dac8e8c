//! The flags every process shares for the transport, with what they do:
//! the token ([`TokenArgs`]), TLS ([`ServerTls`], [`ClientTls`]), the
//! health probe ([`HealthArgs`]) and Prometheus series ([`MetricsArgs`]),
//! and the refusal to serve beyond loopback with no token
//! ([`refuse_unprotected`]). The binary's commands flatten them; the job's
//! role arguments carry them to each process a worker starts.

use std::path::Path;

use tonic::transport::{Identity, ServerTlsConfig};

use crate::transport::{Error, bind, incoming};

/// The token shared flags: `--token-file`, else `MQMT_TOKEN`.
#[derive(clap::Args, Clone, Debug, Default, PartialEq, Eq)]
pub struct TokenArgs {
    /// A file whose first line is the bearer token (else the MQMT_TOKEN
    /// environment variable; neither: no token).
    #[arg(long)]
    pub token_file: Option<String>,
}

impl TokenArgs {
    /// The token, if one is configured.
    pub fn token(&self) -> Result<Option<String>, Error> {
        crate::auth::load_token(self.token_file.as_deref().map(Path::new)).map_err(Error::Flag)
    }
}

/// Refuses a server that anyone beyond this machine could reach with no
/// token, unless `insecure` says so on purpose (Redis's protected mode).
/// `what` names the server and `addr` where it listens, for the message.
pub fn refuse_unprotected(
    what: &str,
    addr: &str,
    token: &Option<String>,
    insecure: bool,
) -> Result<(), Error> {
    if token.is_some() || is_loopback(addr) {
        return Ok(());
    }
    if insecure {
        tracing::warn!("{what} {addr}: serving beyond loopback with no token (--insecure)");
        return Ok(());
    }
    Err(Error::Flag(format!(
        "{what} {addr}: this address is reachable beyond this machine and no token is set, \
         so anyone who can reach it could submit, cancel and download jobs. Set a token \
         (--token-file FILE, or MQMT_TOKEN) and give it to every client and worker, listen \
         on 127.0.0.1, or pass --insecure to serve without one"
    )))
}

/// Whether `addr` (`host:port`, or a bare host) is on loopback only.
fn is_loopback(addr: &str) -> bool {
    if let Ok(sa) = addr.parse::<std::net::SocketAddr>() {
        return sa.ip().is_loopback();
    }
    let host = addr.rsplit_once(':').map_or(addr, |(h, _)| h);
    let host = host.trim_start_matches('[').trim_end_matches(']');
    match host.parse::<std::net::IpAddr>() {
        Ok(ip) => ip.is_loopback(),
        Err(_) => host.eq_ignore_ascii_case("localhost"),
    }
}

/// A server's TLS flags: both or neither.
#[derive(clap::Args, Clone, Debug, Default, PartialEq, Eq)]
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
    pub fn config(&self) -> Result<Option<ServerTlsConfig>, Error> {
        let (Some(cert), Some(key)) = (&self.tls_cert, &self.tls_key) else {
            return Ok(None);
        };
        let read =
            |p: &str| std::fs::read(p).map_err(|e| Error::Flag(format!("{p}: cannot read: {e}")));
        Ok(Some(
            ServerTlsConfig::new().identity(Identity::from_pem(read(cert)?, read(key)?)),
        ))
    }
}

/// A client's TLS flag.
#[derive(clap::Args, Clone, Debug, Default, PartialEq, Eq)]
pub struct ClientTls {
    /// Trust this PEM certificate (a CA, or a self-signed server's own) for
    /// `https://` servers; without it, the system's roots.
    #[arg(long)]
    pub tls_ca: Option<String>,
}

/// The probe flag: a plaintext `grpc.health.v1` server on its own port,
/// without the token, for Kubernetes' gRPC probes (which send no
/// metadata). It carries health and nothing else.
#[derive(clap::Args, Clone, Debug, Default, PartialEq, Eq)]
pub struct HealthArgs {
    /// Serve gRPC health (only) here, without the token, for probes.
    #[arg(long, env = "MQMT_HEALTH_LISTEN")]
    pub health_listen: Option<String>,
}

impl HealthArgs {
    /// Starts the probe server when asked for; the reporter marks the
    /// process serving or not.
    pub async fn start(&self) -> Result<Option<tonic_health::server::HealthReporter>, Error> {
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
                tracing::error!("health server: {e}");
            }
        });
        Ok(Some(reporter))
    }
}

/// Where a process's Prometheus series go.
#[derive(clap::Args, Clone, Debug, Default, PartialEq, Eq)]
pub struct MetricsArgs {
    /// Serve Prometheus metrics (OpenMetrics text) at
    /// `http://ADDR/metrics`, over plain HTTP and without the token: a
    /// worker's include those of the roles it runs, `mqmt serve`'s those
    /// of its local workers.
    #[arg(long, env = "MQMT_METRICS_LISTEN", value_name = "ADDR")]
    pub metrics_listen: Option<String>,
    /// Rewrite FILE with this process's series every second (how a
    /// worker's roles hand theirs to it).
    #[arg(long, value_name = "FILE")]
    pub metrics_file: Option<String>,
    /// A label every series of this process carries (repeatable).
    #[arg(long, value_name = "KEY=VALUE")]
    pub metrics_label: Vec<String>,
}

impl MetricsArgs {
    /// Whether the series go anywhere.
    pub fn enabled(&self) -> bool {
        self.metrics_listen.is_some() || self.metrics_file.is_some()
    }

    /// Labels this process's series (`defaults`, then `--metrics-label`
    /// over them), and starts serving or writing them (with `children`'s
    /// merged in) until `shutdown`. Call it from a runtime, before the
    /// process registers any series. `reserved` are the label keys this
    /// process's own series use, which `--metrics-label` may not set.
    pub async fn start(
        &self,
        defaults: &[(&str, &str)],
        reserved: &[&str],
        children: crate::metrics::Children,
        shutdown: tokio_util::sync::CancellationToken,
    ) -> Result<(), Error> {
        // A value is written into the exposition as it is: no quote,
        // backslash or line break.
        let plain = |v: &str| !v.contains(['"', '\\', '\n', '\r']);
        let mut labels: Vec<(String, String)> = defaults
            .iter()
            .map(|(k, v)| {
                let v: String = v
                    .chars()
                    .map(|c| if plain(&c.to_string()) { c } else { '_' })
                    .collect();
                (k.to_string(), v)
            })
            .collect();
        for l in &self.metrics_label {
            let bad = |why: &str| Error::Flag(format!("--metrics-label {l}: {why}"));
            let (k, v) = l.split_once('=').ok_or_else(|| bad("expected KEY=VALUE"))?;
            if k.is_empty()
                || !k.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
                || k.starts_with(|c: char| c.is_ascii_digit())
                || k.starts_with("__")
            {
                return Err(bad(
                    "a key is letters, digits and _, not starting with a digit or __",
                ));
            }
            if reserved.contains(&k) || ["le", "quantile"].contains(&k) {
                return Err(bad(&format!("{k} is a label of this process's own series")));
            }
            if !plain(v) {
                return Err(bad(
                    "a value may not hold a quote, a backslash or a line break",
                ));
            }
            labels.retain(|(key, _)| key != k);
            labels.push((k.to_string(), v.to_string()));
        }
        crate::metrics::init(&labels);
        if let Some(addr) = &self.metrics_listen {
            let listener = bind(addr).await?;
            let (children, shutdown) = (children.clone(), shutdown.clone());
            tokio::spawn(async move {
                if let Err(e) = crate::metrics::serve(listener, children, shutdown).await {
                    tracing::error!("metrics server: {e}");
                }
            });
        }
        if let Some(file) = &self.metrics_file {
            tokio::spawn(crate::metrics::write_every(file.into(), children, shutdown));
        }
        Ok(())
    }

    /// Writes the `--metrics-file` a last time, as a role ends: its final
    /// counts reach the worker.
    pub fn finish(&self) {
        if let Some(file) = &self.metrics_file {
            crate::metrics::write_now(Path::new(file), &[]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_loopback_addresses_are_safe_without_a_token() {
        for a in [
            "127.0.0.1:50051",
            "[::1]:1",
            "localhost:50051",
            "127.1.2.3:0",
        ] {
            assert!(is_loopback(a), "{a}");
        }
        for a in [
            "0.0.0.0:50051",
            "[::]:1",
            "10.0.0.1:5",
            "mqmt.example:50051",
            "10.0.0.1",
        ] {
            assert!(!is_loopback(a), "{a}");
        }
        assert!(refuse_unprotected("serve --listen", "0.0.0.0:1", &None, false).is_err());
        assert!(refuse_unprotected("serve --listen", "0.0.0.0:1", &None, true).is_ok());
        assert!(
            refuse_unprotected("serve --listen", "0.0.0.0:1", &Some("t".into()), false).is_ok()
        );
    }
}
