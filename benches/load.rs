//! A bounded load test of one coordinator on loopback: the real `mqmt
//! serve` (SQLite file, gRPC server, no workers, so jobs stay queued until
//! cancelled), 100 `WatchJob` streams open at all times, 20 job
//! submissions a second (each cancelled 2 s later, which its watchers
//! see), and `GetJob` asked in a loop, for 60 seconds.
//!
//!     cargo bench --bench load [-- SECONDS]
//!
//! Prints the calls made, every error, the p50/p99/max latency of `GetJob`
//! and `SubmitJob`, and the server's resident memory at the start, its
//! peak and the end; fails on any error, or when the server's memory in
//! the second half of the run grew more than 64 MiB past the first half's
//! peak (unbounded growth, not a working set).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use mqmt_proto::v1::coordinator_client::CoordinatorClient;
use mqmt_proto::v1::*;
use tokio::sync::Mutex;
use tonic::transport::Channel;

#[path = "../tests/common/mod.rs"]
mod common;

const BIN: &str = env!("CARGO_BIN_EXE_mqmt");
const ROOT: &str = env!("CARGO_MANIFEST_DIR");
const WATCHERS: usize = 100;
const SUBMITS_PER_SEC: u64 = 20;

fn spec() -> JobSpec {
    let read = |p: &str| std::fs::read_to_string(format!("{ROOT}/{p}")).expect("a shipped file");
    JobSpec {
        map_text: read("maps/home-21.map"),
        tasks_text: read("tasks/home-sequential-train.ltl"),
        config_toml: "steps = 2000\n".into(),
        ..JobSpec::default()
    }
}

#[derive(Default)]
struct Counts {
    submitted: AtomicU64,
    cancelled: AtomicU64,
    gets: AtomicU64,
    streams: AtomicU64,
    events: AtomicU64,
    errors: AtomicU64,
}

fn main() {
    let secs: u64 = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(60);
    let serve = common::BareServe::start(BIN, "load");
    let (addr, pid) = (serve.url.clone(), serve.pid());
    let rt = tokio::runtime::Runtime::new().expect("a runtime");
    let report = rt.block_on(load(&addr, pid, Duration::from_secs(secs)));
    drop(serve);
    println!("{report}");
    if report.contains("FAILED") {
        std::process::exit(1);
    }
}

async fn load(addr: &str, pid: u32, length: Duration) -> String {
    let channel = Channel::from_shared(addr.to_string())
        .expect("an address")
        .connect_lazy();
    let client = CoordinatorClient::new(channel);
    let counts = Arc::new(Counts::default());
    let ids: Arc<Mutex<Vec<String>>> = Arc::default();
    let submit_ms: Arc<Mutex<Vec<f64>>> = Arc::default();
    let get_ms: Arc<Mutex<Vec<f64>>> = Arc::default();
    let first_error: Arc<Mutex<Option<String>>> = Arc::default();
    let fail = {
        let (counts, first_error) = (counts.clone(), first_error.clone());
        move |what: String| {
            let (counts, first_error) = (counts.clone(), first_error.clone());
            async move {
                counts.errors.fetch_add(1, Ordering::SeqCst);
                first_error.lock().await.get_or_insert(what);
            }
        }
    };
    let end = Instant::now() + length;
    let mut tasks = tokio::task::JoinSet::new();
    // Submissions: 20 a second on a fixed clock, each cancelled 2 s later.
    {
        let (mut c, counts, ids, submit_ms, fail) = (
            client.clone(),
            counts.clone(),
            ids.clone(),
            submit_ms.clone(),
            fail.clone(),
        );
        tasks.spawn(async move {
            let spec = spec();
            let mut tick = tokio::time::interval(Duration::from_millis(1000 / SUBMITS_PER_SEC));
            while Instant::now() < end {
                tick.tick().await;
                let t = Instant::now();
                match c
                    .submit_job(SubmitJobRequest {
                        spec: Some(spec.clone()),
                    })
                    .await
                {
                    Ok(j) => {
                        submit_ms.lock().await.push(t.elapsed().as_secs_f64() * 1e3);
                        counts.submitted.fetch_add(1, Ordering::SeqCst);
                        let id = j.into_inner().id;
                        ids.lock().await.push(id.clone());
                        let (mut c, counts, fail) = (c.clone(), counts.clone(), fail.clone());
                        tokio::spawn(async move {
                            tokio::time::sleep(Duration::from_secs(2)).await;
                            match c.cancel_job(CancelJobRequest { job_id: id }).await {
                                Ok(_) => {
                                    counts.cancelled.fetch_add(1, Ordering::SeqCst);
                                }
                                Err(s) => fail(format!("CancelJob: {s}")).await,
                            }
                        });
                    }
                    Err(s) => fail(format!("SubmitJob: {s}")).await,
                }
            }
        });
    }
    // Watchers: each follows the newest job until its stream ends (the
    // job was cancelled), then the newest again.
    for _ in 0..WATCHERS {
        let (mut c, counts, ids, fail) =
            (client.clone(), counts.clone(), ids.clone(), fail.clone());
        tasks.spawn(async move {
            while Instant::now() < end {
                let Some(id) = ids.lock().await.last().cloned() else {
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                };
                let mut stream = match c
                    .watch_job(WatchJobRequest {
                        job_id: id,
                        after_seq: 0,
                        history_only: false,
                    })
                    .await
                {
                    Ok(s) => s.into_inner(),
                    Err(s) => {
                        fail(format!("WatchJob: {s}")).await;
                        continue;
                    }
                };
                counts.streams.fetch_add(1, Ordering::SeqCst);
                loop {
                    let next = tokio::time::timeout_at(end.into(), stream.message()).await;
                    match next {
                        Err(_) | Ok(Ok(None)) => break,
                        Ok(Ok(Some(_))) => {
                            counts.events.fetch_add(1, Ordering::SeqCst);
                        }
                        Ok(Err(s)) => {
                            fail(format!("WatchJob stream: {s}")).await;
                            break;
                        }
                    }
                }
            }
        });
    }
    // GetJob in a loop, on a job picked from all submitted so far.
    {
        let (mut c, counts, ids, get_ms, fail) = (
            client.clone(),
            counts.clone(),
            ids.clone(),
            get_ms.clone(),
            fail.clone(),
        );
        tasks.spawn(async move {
            let mut i = 0usize;
            while Instant::now() < end {
                let id = {
                    let ids = ids.lock().await;
                    if ids.is_empty() {
                        None
                    } else {
                        i = i.wrapping_mul(2_654_435_761).wrapping_add(1);
                        Some(ids[i % ids.len()].clone())
                    }
                };
                let Some(id) = id else {
                    tokio::time::sleep(Duration::from_millis(20)).await;
                    continue;
                };
                let t = Instant::now();
                match c.get_job(GetJobRequest { job_id: id }).await {
                    Ok(_) => {
                        get_ms.lock().await.push(t.elapsed().as_secs_f64() * 1e3);
                        counts.gets.fetch_add(1, Ordering::SeqCst);
                    }
                    Err(s) => fail(format!("GetJob: {s}")).await,
                }
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
        });
    }
    // The server's memory, once a second.
    let start = Instant::now();
    let mut rss: Vec<(f64, f64)> = Vec::new();
    while Instant::now() < end {
        rss.push((
            start.elapsed().as_secs_f64(),
            common::proc_mib(&pid.to_string(), "VmRSS"),
        ));
        tokio::time::sleep(Duration::from_secs(1)).await;
    }
    rss.push((
        start.elapsed().as_secs_f64(),
        common::proc_mib(&pid.to_string(), "VmRSS"),
    ));
    while tasks.join_next().await.is_some() {}
    let half = length.as_secs_f64() / 2.0;
    let peak = |from: f64, to: f64| {
        rss.iter()
            .filter(|(t, _)| *t >= from && *t <= to)
            .map(|(_, m)| *m)
            .fold(0.0f64, f64::max)
    };
    let (first, second) = (peak(0.0, half), peak(half, f64::MAX));
    let errors = counts.errors.load(Ordering::SeqCst);
    let (mut g, mut s) = (get_ms.lock().await.clone(), submit_ms.lock().await.clone());
    let secs = length.as_secs_f64();
    let mut out = format!(
        "load: {secs:.0} s against one coordinator: {} jobs submitted ({:.1}/s), {} cancelled, {} WatchJob streams ({WATCHERS} open at a time, {} events), {} GetJob calls; {errors} errors\n\
         GetJob latency: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms\n\
         SubmitJob latency: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms\n\
         server memory (RSS): {:.1} MiB at the start, peak {first:.1} MiB in the first half, {second:.1} MiB in the second, {:.1} MiB at the end",
        counts.submitted.load(Ordering::SeqCst),
        counts.submitted.load(Ordering::SeqCst) as f64 / secs,
        counts.cancelled.load(Ordering::SeqCst),
        counts.streams.load(Ordering::SeqCst),
        counts.events.load(Ordering::SeqCst),
        counts.gets.load(Ordering::SeqCst),
        lab::lpopl::percentile(&mut g, 50.0),
        lab::lpopl::percentile(&mut g, 99.0),
        lab::lpopl::percentile(&mut g, 100.0),
        lab::lpopl::percentile(&mut s, 50.0),
        lab::lpopl::percentile(&mut s, 99.0),
        lab::lpopl::percentile(&mut s, 100.0),
        rss.first().map_or(f64::NAN, |r| r.1),
        rss.last().map_or(f64::NAN, |r| r.1),
    );
    if errors > 0 {
        out.push_str(&format!(
            "\nFAILED: the first error: {}",
            first_error.lock().await.clone().unwrap_or_default()
        ));
    }
    if second > first + 64.0 {
        out.push_str("\nFAILED: the server's memory kept growing");
    }
    let expected = (secs * SUBMITS_PER_SEC as f64 * 0.9) as u64;
    if counts.submitted.load(Ordering::SeqCst) < expected {
        out.push_str(&format!(
            "\nFAILED: fewer than {expected} submissions: the server did not keep up"
        ));
    }
    out
}
