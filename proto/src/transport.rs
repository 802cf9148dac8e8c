//! Binding, announcing and dialling the service's addresses: what every
//! server and client of `mqmt.v1` does the same way.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

use crate::auth::Attach;

/// The largest message any server or client takes (a sampled batch, a
/// chunk of weights or of a checkpoint is far smaller).
pub const MAX_MESSAGE: usize = 64 << 20;

/// Why an address could not be bound, announced or dialled. Each names
/// what the user gave.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The address cannot be listened on.
    #[error("--listen {addr}: cannot listen: {source}")]
    Listen {
        /// The address asked for.
        addr: String,
        /// Why.
        source: std::io::Error,
    },
    /// A file could not be read or written.
    #[error("{}: cannot {what}: {source}", path.display())]
    File {
        /// The file.
        path: PathBuf,
        /// `read` or `write`.
        what: &'static str,
        /// Why.
        source: std::io::Error,
    },
    /// Not a server address, or TLS that does not fit it.
    #[error("{url}: {why}")]
    Address {
        /// The address given.
        url: String,
        /// What is wrong with it.
        why: String,
    },
    /// The token cannot be sent.
    #[error("{0}")]
    Token(String),
    /// A child process never announced its address.
    #[error("{0}")]
    NotAnnounced(String),
    /// Reflection could not be built.
    #[error("reflection: {0}")]
    Reflection(String),
    /// A flag's value cannot be used (the message names the flag or its
    /// file).
    #[error("{0}")]
    Flag(String),
}

/// Binds `addr` (port 0 picks a free one).
pub async fn bind(addr: &str) -> Result<tokio::net::TcpListener, Error> {
    tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|source| Error::Listen {
            addr: addr.to_string(),
            source,
        })
}

/// Writes the bound address to `path` (atomically), for the process that
/// started this one.
pub fn announce(path: Option<&str>, addr: SocketAddr) -> Result<(), Error> {
    let Some(path) = path else {
        return Ok(());
    };
    let tmp = format!("{path}.tmp");
    let written = |p: &str, source| Error::File {
        path: PathBuf::from(p),
        what: "write",
        source,
    };
    std::fs::write(&tmp, addr.to_string()).map_err(|e| written(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| written(path, e))?;
    Ok(())
}

/// Waits for a child to announce its address in `path`.
pub async fn wait_announced(
    path: &Path,
    timeout: Duration,
    alive: impl Fn() -> bool,
) -> Result<String, Error> {
    let start = std::time::Instant::now();
    loop {
        if let Ok(text) = std::fs::read_to_string(path) {
            return Ok(text.trim().to_string());
        }
        if !alive() {
            return Err(Error::NotAnnounced(
                "it exited before it was listening".into(),
            ));
        }
        if start.elapsed() > timeout {
            return Err(Error::NotAnnounced(format!(
                "not listening after {timeout:?}"
            )));
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// A server's accepted connections, with Nagle's algorithm off: a
/// response written as a headers frame and then a small data frame would
/// otherwise wait for the client's delayed ACK (40 ms on Linux).
pub fn incoming(listener: tokio::net::TcpListener) -> tonic::transport::server::TcpIncoming {
    tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true))
}

/// Reflection over `mqmt.v1` and the health service.
pub fn reflection() -> Result<
    tonic_reflection::server::v1::ServerReflectionServer<
        impl tonic_reflection::server::v1::ServerReflection,
    >,
    Error,
> {
    tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(crate::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| Error::Reflection(e.to_string()))
}

/// The endpoint of `url` (an `http://host:port` or `https://host:port`
/// address, or a bare `host:port`), trusting the PEM certificate `ca` for
/// `https` (the system's roots without one).
pub fn endpoint(url: &str, ca: Option<&Path>) -> Result<Endpoint, Error> {
    let url = if url.contains("://") {
        url.to_string()
    } else {
        format!("http://{url}")
    };
    let bad = |why: String| Error::Address {
        url: url.clone(),
        why,
    };
    let mut endpoint = Endpoint::from_shared(url.clone())
        .map_err(|e| bad(format!("not a server address: {e}")))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true);
    if url.starts_with("https://") {
        let config = match ca {
            Some(p) => {
                let pem = std::fs::read(p).map_err(|source| Error::File {
                    path: p.to_path_buf(),
                    what: "read",
                    source,
                })?;
                ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem))
            }
            None => ClientTlsConfig::new().with_native_roots(),
        };
        endpoint = endpoint
            .tls_config(config)
            .map_err(|e| bad(format!("TLS: {e}")))?;
    } else if ca.is_some() {
        return Err(Error::Address {
            url: url.clone(),
            why: "--tls-ca given: use an https:// address".into(),
        });
    }
    Ok(endpoint)
}

/// A lazily connecting plain channel (the processes of one job on one
/// host).
pub fn channel(url: &str) -> Result<Channel, Error> {
    Ok(endpoint(url, None)?.connect_lazy())
}

/// A channel with the token attached to every call.
pub type Authed = InterceptedService<Channel, Attach>;

/// Attaches `token` to `channel`.
pub fn authed(channel: Channel, token: Option<&str>) -> Result<Authed, Error> {
    let attach = Attach::new(token).map_err(Error::Token)?;
    Ok(InterceptedService::new(channel, attach))
}

/// Now, in microseconds since the epoch.
pub fn now_us() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as i64)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn advertised_addresses_keep_the_port_on_the_given_host() {
        assert_eq!(advertised("127.0.0.1:7000", ""), "127.0.0.1:7000");
        assert_eq!(advertised("0.0.0.0:7000", "host-a"), "host-a:7000");
        assert_eq!(advertised("[::]:7000", "::1"), "[::1]:7000");
        assert_eq!(advertised("0.0.0.0:7000", "[::1]"), "[::1]:7000");
    }

    #[test]
    fn a_ca_for_a_plain_address_is_refused() {
        let e = endpoint("127.0.0.1:1", Some(Path::new("ca.pem"))).unwrap_err();
        assert!(e.to_string().contains("use an https:// address"), "{e}");
        assert!(endpoint("not a url at all", None).is_err());
    }
}
