//! Prometheus metrics in the OpenMetrics text format, one registry per
//! process (as Prometheus clients keep a default one): a role registers
//! its series where it counts them, and the process exports them.
//!
//! Two ways out, because a worker runs its roles as child processes and a
//! Kubernetes pod offers Prometheus one port: a process with
//! `--metrics-listen` serves `GET /metrics` over plain HTTP ([`serve`]);
//! one with `--metrics-file` rewrites a file of its series every second
//! ([`write_every`]). A worker passes each role a file in the job's folder
//! and serves its own series with every fresh role file merged in, family
//! by family ([`exposition`]); `mqmt serve` merges its local workers' the
//! same way. A file older than [`FRESH`] (its process died) is left out.
//!
//! Every series carries the labels its process was given ([`init`]:
//! `job_id`, `role`, `worker`, `actor`): bounded by the jobs and processes
//! running, never by steps or transitions.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use prometheus_client::encoding::text::encode_registry;
pub use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
pub use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::{Metric, Registry};
use tokio_util::sync::CancellationToken;

/// A float gauge.
pub type FGauge = Gauge<f64, std::sync::atomic::AtomicU64>;
/// Label pairs of a family's series.
pub type Labels = Vec<(String, String)>;
/// A float counter, for seconds.
pub type SecondsCounter = Counter<f64, std::sync::atomic::AtomicU64>;
/// Counters by labels.
pub type CounterFamily = Family<Labels, Counter>;
/// Float gauges by labels.
pub type GaugeFamily = Family<Labels, FGauge>;

/// How long a process's file counts after it was last written: long
/// enough for a scrape every 15 s to see a role's final counts.
pub const FRESH: Duration = Duration::from_secs(30);

/// The environment variable of `--metrics-listen`, which a process's
/// children must not inherit.
pub const LISTEN_ENV: &str = "MQMT_METRICS_LISTEN";

/// The content type of an OpenMetrics exposition.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

static REGISTRY: OnceLock<Mutex<Registry>> = OnceLock::new();

fn registry() -> std::sync::MutexGuard<'static, Registry> {
    REGISTRY
        .get_or_init(|| Mutex::new(Registry::default()))
        .lock()
        .unwrap_or_else(|p| p.into_inner())
}

/// Gives every series of this process `labels`. Call it before anything
/// registers; a later call changes nothing.
pub fn init(labels: &[(String, String)]) {
    let labels = labels
        .iter()
        .map(|(k, v)| (k.clone().into(), v.clone().into()))
        .collect::<Vec<_>>();
    let _ = REGISTRY.set(Mutex::new(Registry::with_labels(labels.into_iter())));
}

fn register<M: Metric + Clone>(name: &str, help: &str, metric: M) -> M {
    registry().register(name, help, metric.clone());
    metric
}

/// A counter (`<name>_total`).
pub fn counter(name: &str, help: &str) -> Counter {
    register(name, help, Counter::default())
}

/// A float counter (`<name>_total`), for seconds.
pub fn seconds_counter(name: &str, help: &str) -> SecondsCounter {
    register(name, help, Counter::default())
}

/// A float gauge.
pub fn gauge(name: &str, help: &str) -> FGauge {
    register(name, help, FGauge::default())
}

/// Counters by labels.
pub fn counter_family(name: &str, help: &str) -> CounterFamily {
    register(name, help, Family::default())
}

/// Gauges by labels.
pub fn gauge_family(name: &str, help: &str) -> GaugeFamily {
    register(name, help, Family::default())
}

/// A histogram of seconds, from 100 µs to about 100 s.
pub fn seconds_histogram(name: &str, help: &str) -> Histogram {
    let buckets = prometheus_client::metrics::histogram::exponential_buckets(1e-4, 4.0, 11);
    register(name, help, Histogram::new(buckets))
}

/// Label pairs from `(key, value)` strings.
pub fn labels(pairs: &[(&str, &str)]) -> Labels {
    pairs
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
}

/// This process's series, without the closing `# EOF`.
fn own() -> String {
    let mut out = String::new();
    // Writing to a String does not fail.
    let _ = encode_registry(&mut out, &registry());
    out
}

/// The series of the files among `files` written within [`FRESH`].
fn fresh(files: &[PathBuf]) -> Vec<String> {
    files
        .iter()
        .filter(|p| {
            std::fs::metadata(p)
                .and_then(|m| m.modified())
                .ok()
                .and_then(|t| t.elapsed().ok())
                .is_some_and(|age| age < FRESH)
        })
        .filter_map(|p| std::fs::read_to_string(p).ok())
        .collect()
}

/// Merges expositions (without `# EOF`), each family once: its `# HELP`,
/// `# TYPE` and `# UNIT` lines from the first text that has it, then every
/// text's samples of it. Families keep the order they were first seen in.
pub fn merge(texts: &[String]) -> String {
    let mut order: Vec<String> = Vec::new();
    // Per family: the text its header came from, the header, the samples.
    let mut families: std::collections::HashMap<String, (usize, Vec<String>, Vec<String>)> =
        Default::default();
    for (t, text) in texts.iter().enumerate() {
        let mut current: Option<String> = None;
        for line in text.lines() {
            if line.is_empty() || line == "# EOF" {
                continue;
            }
            let meta = ["# HELP ", "# TYPE ", "# UNIT "]
                .iter()
                .find_map(|p| line.strip_prefix(p));
            if let Some(rest) = meta {
                let name = rest.split(' ').next().unwrap_or_default().to_string();
                let entry = families.entry(name.clone()).or_insert_with(|| {
                    order.push(name.clone());
                    (t, Vec::new(), Vec::new())
                });
                // A family's header once, from the first text with it.
                if entry.0 == t && !entry.1.iter().any(|l| l == line) {
                    entry.1.push(line.to_string());
                }
                current = Some(name);
            } else if let Some(name) = &current
                && let Some(entry) = families.get_mut(name)
            {
                entry.2.push(line.to_string());
            }
        }
    }
    let mut out = String::new();
    for name in order {
        let (_, head, samples) = &families[&name];
        for l in head.iter().chain(samples) {
            out += l;
            out.push('\n');
        }
    }
    out
}

/// This process's series with those of the fresh files among `children`
/// merged in; with `eof`, closed as a scrape expects.
pub fn exposition(children: &[PathBuf], eof: bool) -> String {
    let mut texts = vec![own()];
    texts.extend(fresh(children));
    let mut out = merge(&texts);
    if eof {
        out += "# EOF\n";
    }
    out
}

/// Where a process finds its children's files, asked at each export.
pub type Children = Arc<dyn Fn() -> Vec<PathBuf> + Send + Sync>;

/// No children.
pub fn no_children() -> Children {
    Arc::new(Vec::new)
}

/// The `*.prom` files in the folders under `dir` (one level down), and in
/// `dir` itself.
pub fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            if let Ok(inner) = std::fs::read_dir(&p) {
                out.extend(
                    inner
                        .flatten()
                        .map(|e| e.path())
                        .filter(|p| p.extension().is_some_and(|x| x == "prom")),
                );
            }
        } else if p.extension().is_some_and(|x| x == "prom") {
            out.push(p);
        }
    }
    out.sort();
    out
}

/// Serves `GET /metrics` on `listener` until `shutdown`.
pub async fn serve(
    listener: tokio::net::TcpListener,
    children: Children,
    shutdown: CancellationToken,
) -> std::io::Result<()> {
    use axum::http::header::CONTENT_TYPE as CT;
    let app = axum::Router::new().route(
        "/metrics",
        axum::routing::get(move || {
            let children = children.clone();
            async move {
                let text = tokio::task::spawn_blocking(move || exposition(&children(), true))
                    .await
                    .unwrap_or_default();
                ([(CT, CONTENT_TYPE)], text)
            }
        }),
    );
    axum::serve(listener, app)
        .with_graceful_shutdown(async move { shutdown.cancelled().await })
        .await
}

/// Rewrites `path` (atomically) with this process's series and its
/// children's.
pub fn write_now(path: &Path, children: &[PathBuf]) {
    // A name of its own per write: the periodic writer and a last write
    // as the process ends may overlap.
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = path.with_extension(format!("prom.{}.{n}.tmp", std::process::id()));
    if std::fs::write(&tmp, exposition(children, false))
        .and_then(|()| std::fs::rename(&tmp, path))
        .is_err()
    {
        tracing::debug!("{}: cannot write the metrics", path.display());
    }
}

/// [`write_now`] every second until `shutdown`. The file stays: a reader
/// leaves it out once it is older than [`FRESH`].
pub async fn write_every(path: PathBuf, children: Children, shutdown: CancellationToken) {
    loop {
        let (path, children) = (path.clone(), children.clone());
        // File reads and writes, off the runtime's threads.
        let _ = tokio::task::spawn_blocking(move || write_now(&path, &children())).await;
        tokio::select! {
            () = tokio::time::sleep(Duration::from_secs(1)) => {}
            () = shutdown.cancelled() => return,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merging_puts_each_familys_samples_under_one_header() {
        let a = "# HELP x_total X.\n# TYPE x_total counter\nx_total{job=\"a\"} 1\n# HELP y Y.\n# TYPE y gauge\ny 2\n# EOF\n";
        let b = "# HELP x_total X.\n# TYPE x_total counter\nx_total{job=\"b\"} 3\n";
        let m = merge(&[a.to_string(), b.to_string()]);
        assert_eq!(
            m,
            "# HELP x_total X.\n# TYPE x_total counter\nx_total{job=\"a\"} 1\nx_total{job=\"b\"} 3\n# HELP y Y.\n# TYPE y gauge\ny 2\n"
        );
    }

    #[test]
    fn a_family_keeps_the_first_header_even_when_it_had_no_samples() {
        // An empty family first (no series yet), then one whose help
        // text differs (another version of the program).
        let a = "# HELP r Restarts.\n# TYPE r counter\n";
        let b = "# HELP r Restarts, by role.\n# TYPE r counter\nr_total{role=\"actor\"} 2\n";
        assert_eq!(
            merge(&[a.to_string(), b.to_string()]),
            "# HELP r Restarts.\n# TYPE r counter\nr_total{role=\"actor\"} 2\n"
        );
    }
}
