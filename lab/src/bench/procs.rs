//! The measurements across processes of this binary: transitions from an
//! actor-side process into a real replay shard (`mqmt replay`) over
//! iceoryx2 and over gRPC, and short `mqmt train` runs on the local
//! service.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use job::JobDir;
use job::roles::{HostJob, Invocation, ReplayArgs, Role};
use mqmt_proto::transport;
use mqmt_proto::v1::replay_client::ReplayClient;
use mqmt_proto::v1::{JobSpec, ReplayStatsRequest};
use replay::Transition;
use replay::shm::{Backpressure, Channel, Sender};

/// `mqmt bench`'s hidden flags: be the actor-side process of a transport
/// measurement.
#[derive(clap::Args, Clone, Debug, Default, PartialEq)]
pub struct PublishArgs {
    /// (internal) Be the actor-side process of a transport measurement:
    /// `ipc` or `grpc`.
    #[arg(long, hide = true)]
    pub publish: Option<String>,
    /// (internal) Where: `PREFIX|SERVICE` for iceoryx2, the shard's
    /// address for gRPC.
    #[arg(long, hide = true, default_value = "")]
    pub target: String,
    /// (internal) How many transitions.
    #[arg(long, hide = true, default_value_t = 0)]
    pub count: u64,
}

impl PublishArgs {
    /// `mqmt bench`'s arguments that make a process this publisher.
    fn to_args(&self) -> Vec<String> {
        let mut a = vec!["bench".to_string()];
        if let Some(how) = &self.publish {
            a.extend(["--publish".into(), how.clone()]);
        }
        a.extend(["--target".into(), self.target.clone()]);
        a.extend(["--count".into(), self.count.to_string()]);
        a
    }
}

/// Tells the parent when sending starts (a line on standard output), for
/// the shard's side to time the rest.
fn started() -> Result<()> {
    let mut out = std::io::stdout().lock();
    writeln!(out, "start_us {}", transport::now_us())?;
    out.flush()?;
    Ok(())
}

/// The actor side of a transport measurement (a process of its own).
pub fn publish(args: &PublishArgs) -> Result<()> {
    let (target, count) = (args.target.as_str(), args.count);
    match args.publish.as_deref() {
        Some("ipc") => {
            let (prefix, service) = target
                .split_once('|')
                .ok_or_else(|| anyhow!("--target PREFIX|SERVICE"))?;
            let channel = Channel {
                prefix: prefix.into(),
                service: service.into(),
            };
            let mut tx = Sender::new(&channel, 0, Backpressure::Block, Duration::from_secs(60))?;
            started()?;
            for i in 0..count {
                tx.push(Transition::numbered(i))?;
            }
            tx.flush()?;
            Ok(())
        }
        Some("grpc") => {
            let rt = tokio::runtime::Runtime::new()?;
            rt.block_on(async {
                let mut client =
                    ReplayClient::new(transport::authed(transport::channel(target)?, None)?);
                // Batches of 64, as iceoryx2 carries them, each made as it
                // is sent: the iceoryx2 side's time also includes making
                // its batches.
                let batches = (0..count).step_by(replay::shm::BATCH).map(move |from| {
                    let to = (from + replay::shm::BATCH as u64).min(count);
                    let sent: Vec<(u64, Transition)> =
                        (from..to).map(|i| (i, Transition::numbered(i))).collect();
                    replay::codec::pack(0, &sent)
                });
                started()?;
                client
                    .insert(tokio_stream::iter(batches))
                    .await
                    .map_err(|s| anyhow!("insert: {}", s.message()))?;
                Ok(())
            })
        }
        other => bail!("--publish {}: ipc or grpc", other.unwrap_or_default()),
    }
}

/// A child process of this binary, killed on drop.
struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts this binary with `args` in `dir`, its output to `dir/log`.
fn spawn(args: &[String], dir: &Path, log: &str) -> Result<Child> {
    let exe = std::env::current_exe()?;
    let file = std::fs::File::create(dir.join(log))?;
    let child = Command::new(exe)
        .args(args)
        .current_dir(dir)
        .env_remove("MQMT_TOKEN")
        // What it measures is read back from the learner's text log.
        .env("MQMT_LOG_FORMAT", "text")
        .stdin(Stdio::null())
        .stdout(file.try_clone()?)
        .stderr(file)
        .spawn()?;
    Ok(Child(child))
}

/// Transitions per second from an actor process into a `mqmt replay`
/// process: (iceoryx2, gRPC), the same transitions, the same shard.
pub fn transport_rates(dir: &Path, ipc_count: u64, grpc_count: u64) -> Result<[f64; 2]> {
    let mut out = [0.0; 2];
    for (i, (how, count)) in [("ipc", ipc_count), ("grpc", grpc_count)]
        .into_iter()
        .enumerate()
    {
        out[i] = transport_rate(dir, how, count)?;
    }
    Ok(out)
}

/// A replay shard of its own, with no learner, for `count` transitions
/// over `how`: its process, its address and its iceoryx2 channel.
fn lone_shard(dir: &Path, how: &str, count: u64) -> Result<(Child, String, Channel)> {
    let job_dir = dir.join(format!("shard-{how}"));
    let spec = JobSpec {
        map_text: crate::home::HOME_21.into(),
        tasks_text: crate::home::SEQUENTIAL_TRAIN.into(),
        // No learner: nothing is due, so the shard never holds inserts.
        // The default ring (25,000), as in training: it wraps, as a
        // running shard's does, rather than fill memory never touched.
        // The run's length is the count: the shard notes when the last
        // one went in.
        config_toml: format!("steps = {count}\nlearning_starts = {}\n", count + 1),
        ..JobSpec::default()
    };
    JobDir::write(&job_dir, &spec)?;
    let host = HostJob {
        job_dir: job_dir.display().to_string(),
        prefix: format!("mqmtbench{}_", std::process::id()),
        service: format!("bench/{how}"),
    };
    let ready = job_dir.join("replay.addr");
    let shard = Invocation::new(
        Role::Replay(ReplayArgs {
            host: host.clone(),
            listen: "127.0.0.1:0".into(),
            ready_file: Some(ready.display().to_string()),
            ..ReplayArgs::default()
        }),
        None,
    );
    let shard = std::sync::Mutex::new(spawn(&shard.to_args(), dir, &format!("replay-{how}.log"))?);
    let rt = tokio::runtime::Runtime::new()?;
    let addr = rt.block_on(transport::wait_announced(
        &ready,
        Duration::from_secs(30),
        || {
            let mut c = shard.lock().unwrap_or_else(|p| p.into_inner());
            matches!(c.0.try_wait(), Ok(None))
        },
    ))?;
    let shard = shard.into_inner().unwrap_or_else(|p| p.into_inner());
    Ok((shard, addr, host.channel()))
}

/// One transport's transitions per second.
fn transport_rate(dir: &Path, how: &str, count: u64) -> Result<f64> {
    let (shard, addr, channel) = lone_shard(dir, how, count)?;
    let target = match how {
        "ipc" => format!("{}|{}", channel.prefix, channel.service),
        _ => addr.clone(),
    };
    let publisher = PublishArgs {
        publish: Some(how.into()),
        target,
        count,
    };
    let publisher = spawn(&publisher.to_args(), dir, &format!("publish-{how}.log"))?;
    let rt = tokio::runtime::Runtime::new()?;
    let mut client = {
        let _entered = rt.enter();
        ReplayClient::new(transport::authed(transport::channel(&addr)?, None)?)
    };
    // From the moment the publisher starts sending (it says when) to the
    // moment the shard holds the last transition.
    let done_us = rt.block_on(async {
        let deadline = Instant::now() + Duration::from_secs(300);
        loop {
            let s = client
                .stats(ReplayStatsRequest {})
                .await
                .map_err(|s| anyhow!("stats: {}", s.message()))?
                .into_inner();
            if s.inserted >= count && s.full_at_unix_us > 0 {
                return Ok::<_, anyhow::Error>(s.full_at_unix_us);
            }
            if Instant::now() > deadline {
                bail!(
                    "the {how} transport moved {} of {count} transitions in 300 s",
                    s.inserted
                );
            }
            // Seldom: the shard times itself, and asking it often would
            // take the CPU the measurement runs on.
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })?;
    let log = std::fs::read_to_string(dir.join(format!("publish-{how}.log")))?;
    let start_us: i64 = log
        .lines()
        .find_map(|l| l.strip_prefix("start_us "))
        .and_then(|n| n.trim().parse().ok())
        .ok_or_else(|| anyhow!("the {how} publisher never started"))?;
    // Both processes gone first, then their shared memory.
    drop(publisher);
    drop(shard);
    replay::shm::remove_shm(&channel.prefix);
    Ok(count as f64 / ((done_us - start_us) as f64 / 1e6).max(1e-6))
}

/// What a short train run measured.
pub struct TrainRun {
    /// Environment steps per second over the run.
    pub env_steps_per_sec: f64,
    /// The median weight broadcast latency (learner → actor applied), ms.
    pub broadcast_ms: f64,
    /// The learner's updates per second once learning began.
    pub updates_per_sec: f64,
    /// Environment steps per second once learning began.
    pub paced_env_steps_per_sec: f64,
}

/// A short `mqmt train` (run as a user runs it) with `actors` actors at
/// `replay_ratio` updates per environment step.
pub fn train_rates(dir: &Path, steps: u64, actors: usize, replay_ratio: f64) -> Result<TrainRun> {
    let run = dir.join(format!("train-{actors}-{replay_ratio}"));
    std::fs::create_dir_all(&run)?;
    let config = run.join("bench.toml");
    std::fs::write(
        &config,
        format!(
            "learning_starts = {}\neval_every = {steps}\nreplay_ratio = {replay_ratio}\n",
            steps / 2
        ),
    )?;
    let out = run.join("out");
    let args: Vec<String> = [
        "train",
        "--steps",
        &steps.to_string(),
        "--actors",
        &actors.to_string(),
        "--adapt-steps",
        "20",
        "--config",
        &config.display().to_string(),
        "--out",
        &out.display().to_string(),
    ]
    .map(String::from)
    .into();
    let mut child = spawn(&args, &run, "train.log")?;
    if !child.0.wait()?.success() {
        bail!(
            "the bench's train run failed; see {}",
            run.join("train.log").display()
        );
    }
    let job = job_dir(&out.join("service/work/worker-0"))?;
    let log = std::fs::read_to_string(job.join("learner.log"))?;
    let mut run = closing_line(&log)?;
    let mut latencies: Vec<f64> = Vec::new();
    for i in 0..actors {
        let text =
            std::fs::read_to_string(job.join(format!("actor-{i}.latency"))).unwrap_or_default();
        latencies.extend(
            text.lines()
                .filter_map(|l| l.split(',').nth(1))
                .filter_map(|us| us.parse::<f64>().ok())
                .map(|us| us / 1e3),
        );
    }
    run.broadcast_ms = crate::lpopl::percentile(&mut latencies, 50.0);
    Ok(run)
}

/// The job's directory under a local worker's `work` (`<job>/`).
fn job_dir(work: &Path) -> Result<PathBuf> {
    std::fs::read_dir(work)
        .with_context(|| work.display().to_string())?
        .flatten()
        .map(|e| e.path())
        .find(|p| p.is_dir())
        .ok_or_else(|| anyhow!("no job directory in {}", work.display()))
}

/// The rates of the learner's closing line: "... N env steps, U updates
/// in T s; ... then E env steps/s and U updates/s ...".
fn closing_line(log: &str) -> Result<TrainRun> {
    let line = log
        .lines()
        .find(|l| l.contains(" env steps, ") && l.contains(" updates in "))
        .ok_or_else(|| anyhow!("no closing line in the learner's log"))?;
    let last_word = |head: Option<&str>| -> f64 {
        head.and_then(|h| h.rsplit(' ').next())
            .and_then(|w| w.parse().ok())
            .unwrap_or(f64::NAN)
    };
    let after = |marker: &str| -> f64 {
        line.split(marker)
            .nth(1)
            .and_then(|r| r.split(' ').next())
            .and_then(|w| w.parse().ok())
            .unwrap_or(f64::NAN)
    };
    let n = line
        .split(" env steps, ")
        .next()
        .and_then(|head| head.rsplit(' ').next())
        .and_then(|w| w.parse().ok())
        .unwrap_or(0.0);
    Ok(TrainRun {
        env_steps_per_sec: n / after(" updates in "),
        broadcast_ms: f64::NAN,
        updates_per_sec: after(" env steps/s and "),
        paced_env_steps_per_sec: last_word(line.split(" env steps/s and ").next()),
    })
}
