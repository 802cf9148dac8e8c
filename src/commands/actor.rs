//! `mqmt actor`: steps a batch of environments with a local copy of the
//! Q-network (the learner's weights, applied between steps) and publishes
//! every transition to its host's replay shard over iceoryx2 shared memory.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use learner::Learner;
use mqmt::train::Acting;
use mqmt_proto::v1::WatchWeightsRequest;
use mqmt_proto::v1::learner_client::LearnerClient;
use replay::Ring;
use replay::shard::Sent;
use replay::shm::{Backpressure, Sender, wire};
use tokio_stream::StreamExt;

use super::grpc;
use super::job::JobDir;
use super::{CliError, CliResult};

#[derive(clap::Args)]
pub struct Args {
    /// Run in a container of its own: follow the slot the host's worker
    /// publishes in this directory (`mqmt worker --external-actors`),
    /// running whatever actor it names; the other flags come from there.
    #[arg(long, conflicts_with_all = ["job_dir", "learner"])]
    follow: Option<String>,
    /// The slot to follow.
    #[arg(long, default_value_t = 0, requires = "follow")]
    slot: u32,
    /// The job's directory (written by the worker).
    #[arg(long)]
    job_dir: Option<String>,
    /// The iceoryx2 prefix of this host's deployment.
    #[arg(long, default_value = "mqmt_")]
    prefix: String,
    /// The iceoryx2 service from the job's actors to its replay shard.
    #[arg(long)]
    service: Option<String>,
    /// The learner serving `WatchWeights`.
    #[arg(long)]
    learner: Option<String>,
    /// This actor's index, 0-based.
    #[arg(long, default_value_t = 0)]
    index: u32,
    /// How many times this actor was restarted: a restarted actor sends
    /// under a new id, so its shard takes its new sequence.
    #[arg(long, default_value_t = 0)]
    generation: u32,
    /// How many actors the job runs.
    #[arg(long, default_value_t = 1)]
    actors: u32,
    /// The run's environment steps before this actor starts (a job going
    /// on from a checkpoint): where its ε schedule begins.
    #[arg(long, default_value_t = 0)]
    start_step: u64,
    /// When the shard's queue is full: `block` (wait for it) or `drop`.
    #[arg(long, default_value = "block")]
    backpressure: String,
    /// Ape-X's exponent: actor i of N explores with ε^(1 + α i / (N − 1)).
    #[arg(long, default_value_t = 7.0)]
    apex_alpha: f64,
    /// Write one line per applied weights version here: the version, then
    /// µs from the learner publishing it to this actor holding all of it,
    /// then to this actor acting with it (later when the actor was
    /// waiting on a full queue).
    #[arg(long)]
    latency_log: Option<String>,
    #[command(flatten)]
    token: grpc::TokenArgs,
}

/// The newest complete weights, as the stream delivered them.
#[derive(Default)]
struct Latest {
    version: u64,
    published_us: i64,
    received_us: i64,
    bytes: Option<Vec<u8>>,
    ended: bool,
    error: Option<String>,
}

/// Actor `i` of `n`'s ε when the schedule says `eps` (Ape-X).
pub fn apex_epsilon(eps: f64, i: u32, n: u32, alpha: f64) -> f64 {
    if n <= 1 {
        eps
    } else {
        eps.powf(1.0 + alpha * i as f64 / (n - 1) as f64)
    }
}

pub fn run(args: &Args) -> CliResult {
    if let Some(dir) = &args.follow {
        return super::follow::run(dir, args.slot);
    }
    let (Some(job_dir), Some(service), Some(learner)) =
        (&args.job_dir, &args.service, &args.learner)
    else {
        return Err(CliError::Input(
            "an actor needs --job-dir, --service and --learner (or --follow DIR)".into(),
        ));
    };
    let host = super::job::HostJob {
        job_dir: job_dir.clone(),
        prefix: args.prefix.clone(),
        service: service.clone(),
    };
    grpc::exit_with_parent();
    if args.actors == 0 || args.index >= args.actors {
        return Err(CliError::Input(format!(
            "--index {} is not one of --actors {}",
            args.index, args.actors
        )));
    }
    let policy = match args.backpressure.as_str() {
        "block" => Backpressure::Block,
        "drop" => Backpressure::Drop,
        other => {
            return Err(CliError::Input(format!(
                "--backpressure {other}: use block or drop"
            )));
        }
    };
    let dir = JobDir::open(&host.job_dir);
    let (setup, cfg, _, _) = dir.train_setup()?;
    let token = args.token.token()?;
    let rt = tokio::runtime::Runtime::new().map_err(anyhow::Error::from)?;
    let _entered = rt.enter();
    grpc::watch_sigterm();
    let latest = Arc::new(Mutex::new(Latest::default()));
    {
        let latest = latest.clone();
        let mut client =
            LearnerClient::new(grpc::authed(grpc::channel(learner)?, token.as_deref())?);
        rt.spawn(async move {
            let set_error = |e: String| {
                let mut l = latest.lock().unwrap_or_else(|p| p.into_inner());
                l.error = Some(e);
            };
            // The learner may still be starting, and a broken stream (a
            // network hiccup between hosts) is opened again from the
            // version after the last one taken; a learner unreachable for
            // a minute is gone.
            let mut after = 0u64;
            let mut unreachable_since = std::time::Instant::now();
            'connect: loop {
                let mut stream = match client
                    .watch_weights(WatchWeightsRequest {
                        after_version: after,
                    })
                    .await
                {
                    Ok(s) => s.into_inner(),
                    Err(s) => {
                        if unreachable_since.elapsed() > Duration::from_secs(60) {
                            set_error(format!("cannot reach the learner: {}", s.message()));
                            return;
                        }
                        tokio::time::sleep(Duration::from_millis(250)).await;
                        continue;
                    }
                };
                let mut buf: Vec<u8> = Vec::new();
                while let Some(chunk) = stream.next().await {
                    let chunk = match chunk {
                        Ok(c) => c,
                        Err(s) => {
                            eprintln!("actor: the learner's weights stream broke: {}", s.message());
                            unreachable_since = std::time::Instant::now();
                            continue 'connect;
                        }
                    };
                    if chunk.offset == 0 {
                        buf.clear();
                    }
                    if chunk.offset != buf.len() as u64 || chunk.total_size > 1 << 31 {
                        set_error("the learner sent weights out of order".into());
                        return;
                    }
                    buf.extend_from_slice(&chunk.data);
                    if buf.len() as u64 == chunk.total_size {
                        after = chunk.version;
                        let mut l = latest.lock().unwrap_or_else(|p| p.into_inner());
                        l.version = chunk.version;
                        l.published_us = chunk.published_unix_us;
                        l.received_us = grpc::now_us();
                        l.bytes = Some(std::mem::take(&mut buf));
                    }
                }
                break;
            }
            latest.lock().unwrap_or_else(|p| p.into_inner()).ended = true;
        });
    }
    let mut learner =
        Learner::new(setup.dims(), cfg.learner.clone(), cfg.seed).map_err(anyhow::Error::from)?;
    let channel = host.channel();
    if args.generation >= 256 || args.index >= 1 << 16 {
        return Err(CliError::Input(
            "--generation must be under 256 and --index under 65,536".into(),
        ));
    }
    let wire_id = args.index | (args.generation << 16);
    // A shard that dies fails the job at its worker; the timeout is the
    // last resort for an actor left alone.
    let mut sender = Sender::new(&channel, wire_id, policy, Duration::from_secs(600))
        .map_err(anyhow::Error::from)?;
    // A run going on from a checkpoint draws fresh episodes.
    let seed = cfg.seed ^ args.start_step.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let mut acting = Acting::new(&setup, &cfg, seed, args.index as u64 + 1);
    // Enough for the context of every environment's current episode.
    let context = cfg.learner.model.context_len + 1;
    let mut ring = Ring::new((cfg.envs * context * 4).max(64), setup.world.obs_dim());
    let mut latency = match &args.latency_log {
        // Appended to: a restarted actor keeps its predecessor's lines.
        Some(p) => Some(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(p)
                .map_err(|e| CliError::Input(format!("{p}: cannot create: {e}")))?,
        ),
        None => None,
    };
    let (mut applied, mut steps) = (0u64, 0u64);
    let mut wait_start: Option<Instant> = None;
    let mut acting_since: Option<Instant> = None;
    loop {
        let (bytes, version, published, received, ended, error) = {
            let mut l = latest.lock().unwrap_or_else(|p| p.into_inner());
            (
                l.bytes.take(),
                l.version,
                l.published_us,
                l.received_us,
                l.ended,
                l.error.take(),
            )
        };
        if let Some(e) = error {
            return Err(CliError::Other(anyhow::anyhow!(e)));
        }
        if let Some(bytes) = bytes {
            let (tensors, _) = learner::update::load_bytes(&bytes).map_err(anyhow::Error::from)?;
            learner
                .load_weights(&tensors)
                .map_err(anyhow::Error::from)?;
            applied = version;
            if let Some(f) = latency.as_mut() {
                use std::io::Write;
                writeln!(
                    f,
                    "{version},{},{}",
                    received - published,
                    grpc::now_us() - published
                )
                .map_err(anyhow::Error::from)?;
            }
        }
        if ended || grpc::terminating() {
            // Training is over, or this actor is asked to stop: what it
            // has gathered goes to the shard first.
            sender.flush().map_err(anyhow::Error::from)?;
            let secs = acting_since.map_or(0.0, |t| t.elapsed().as_secs_f64());
            eprintln!(
                "actor {}: {steps} env steps in {secs:.1} s of acting ({:.0} steps/s, waits on the shard included)",
                args.index,
                steps as f64 / secs.max(1e-9)
            );
            return Ok(());
        }
        if applied == 0 {
            // Act only with the learner's weights.
            let start = *wait_start.get_or_insert_with(Instant::now);
            if start.elapsed() > Duration::from_secs(120) {
                return Err(CliError::Other(anyhow::anyhow!(
                    "no weights from the learner after 120 s"
                )));
            }
            std::thread::sleep(Duration::from_millis(5));
            continue;
        }
        acting_since.get_or_insert_with(Instant::now);
        // The run's step, as if every actor stepped as often as this one.
        let global = args.start_step + steps * args.actors as u64;
        let eps = apex_epsilon(
            cfg.epsilon(global),
            args.index,
            args.actors,
            args.apex_alpha,
        );
        let mut failed = None;
        acting.act(&setup, &cfg, &learner, &mut ring, eps, &mut |t| {
            if failed.is_some() {
                return;
            }
            let sent = Sent {
                seq: 0,
                episode: t.episode,
                cell: t.cell,
                next_cell: t.next_cell,
                next_label: t.next_label,
                action: t.action,
                reward: t.reward,
                subtask: t.subtask,
                root: t.root,
                terminal: t.terminal,
                last: t.last,
            };
            if let Err(e) = sender.push(wire(&sent)) {
                failed = Some(e);
            }
        })?;
        if let Some(e) = failed {
            return Err(CliError::Other(e.into()));
        }
        steps += cfg.envs as u64;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn apex_epsilons_fall_from_the_schedules_value() {
        assert_eq!(apex_epsilon(0.4, 0, 1, 7.0), 0.4);
        assert_eq!(apex_epsilon(0.4, 0, 8, 7.0), 0.4);
        assert!((apex_epsilon(0.4, 7, 8, 7.0) - 0.4f64.powi(8)).abs() < 1e-15);
        assert_eq!(apex_epsilon(1.0, 3, 8, 7.0), 1.0);
    }
}
