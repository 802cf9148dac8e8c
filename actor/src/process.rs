//! The actor process: steps a batch of environments with a local copy of
//! the Q-network (the learner's weights, taken from its `WatchWeights`
//! stream and applied between steps) and publishes every transition to
//! its host's replay shard over iceoryx2 shared memory.
//!
//! [`run`] is the whole process; `mqmt actor` only reads its flags and the
//! job's files into an [`ActorConfig`] and a [`Network`], and calls it.
//!
//! [`run`] (about 85 lines) is the actor's loop: new weights, ε for this
//! step, acting and sending, in one place with the counts they share.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mqmt_proto::v1::WatchWeightsRequest;
use mqmt_proto::v1::learner_client::LearnerClient;
use mqmt_proto::{metrics, transport};
use replay::Ring;
use replay::shm::{Backpressure, Channel, Sender, ShmError};
use tokio_stream::StreamExt;
use tokio_util::sync::CancellationToken;
use tracing::Instrument;
use world::World;

use crate::{Acting, ActingConfig, Exploration, Policy, apex_epsilon};

/// A policy whose weights the learner streams.
pub trait Network: Policy {
    /// Takes the weights of one published version (the learner's
    /// safetensors bytes).
    fn load(&mut self, weights: &[u8]) -> Result<(), Self::Error>;
}

/// Everything one actor runs with.
#[derive(Clone, Debug)]
pub struct ActorConfig {
    /// This actor's index, 0-based.
    pub index: u32,
    /// How many actors the job runs.
    pub actors: u32,
    /// How many times this actor was restarted: a restarted actor sends
    /// under a new id, so its shard takes its new sequence.
    pub generation: u32,
    /// The run's environment steps before this actor starts (a job going
    /// on from a checkpoint): where its ε schedule begins.
    pub start_step: u64,
    /// The run's seed.
    pub seed: u64,
    /// The tasks the curriculum goes round.
    pub tasks: usize,
    /// The network's context length (steps of history it reads).
    pub context_len: usize,
    /// How the environments run.
    pub acting: ActingConfig,
    /// The run's ε schedule.
    pub exploration: Exploration,
    /// Ape-X's exponent: actor i of N explores with ε^(1 + α i / (N − 1)).
    pub apex_alpha: f64,
    /// When the shard's queue is full: wait, or drop the batch.
    pub backpressure: Backpressure,
    /// The learner serving `WatchWeights`.
    pub learner: String,
    /// The bearer token for the learner.
    pub token: Option<String>,
    /// Where to append one line per applied weights version: the version,
    /// then µs from the learner publishing it to this actor holding all of
    /// it, then to this actor acting with it.
    pub latency_log: Option<PathBuf>,
}

/// Why an actor stopped other than being done or asked to.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The settings cannot run.
    #[error("{0}")]
    Config(String),
    /// The learner cannot be reached, or sent something it should not.
    #[error("{0}")]
    Learner(String),
    /// The network failed.
    #[error("the network: {0}")]
    Network(String),
    /// The shard's shared memory failed.
    #[error(transparent)]
    Shm(#[from] ShmError),
    /// The latency log could not be written.
    #[error("{}: {source}", path.display())]
    Log {
        /// The log.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The learner's address is wrong.
    #[error(transparent)]
    Transport(#[from] transport::Error),
}

/// What an actor did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Report {
    /// Environment steps it took.
    pub steps: u64,
    /// Seconds from its first step to its last, waits on the shard
    /// included.
    pub acting_secs: f64,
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

fn lock(latest: &Mutex<Latest>) -> std::sync::MutexGuard<'_, Latest> {
    latest.lock().unwrap_or_else(|p| p.into_inner())
}

/// Follows the learner's weights into `latest`. The learner may still be
/// starting, and a broken stream (a network hiccup between hosts) is
/// opened again from the version after the last one taken; a learner
/// unreachable for a minute is gone.
async fn watch(
    mut client: LearnerClient<transport::Authed>,
    latest: Arc<Mutex<Latest>>,
    shutdown: CancellationToken,
) {
    let set_error = |e: String| lock(&latest).error = Some(e);
    let mut after = 0u64;
    let mut unreachable_since = Instant::now();
    'connect: loop {
        let asked = client.watch_weights(WatchWeightsRequest {
            after_version: after,
        });
        let mut stream = match tokio::select! {
            r = asked => r,
            _ = shutdown.cancelled() => return,
        } {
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
                    tracing::warn!("the learner's weights stream broke: {}", s.message());
                    unreachable_since = Instant::now();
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
                let mut l = lock(&latest);
                l.version = chunk.version;
                l.published_us = chunk.published_unix_us;
                l.received_us = transport::now_us();
                l.bytes = Some(std::mem::take(&mut buf));
            }
        }
        break;
    }
    lock(&latest).ended = true;
}

/// Appends one line per applied weights version: the version, then µs
/// from the learner publishing it to this actor holding all of it, then
/// to this actor acting with it.
struct LatencyLog {
    file: std::fs::File,
    path: PathBuf,
}

impl LatencyLog {
    /// Opens `path` for appending: a restarted actor keeps its
    /// predecessor's lines.
    fn open(path: &Path) -> Result<LatencyLog, Error> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|source| Error::Log {
                path: path.to_path_buf(),
                source,
            })?;
        Ok(LatencyLog {
            file,
            path: path.to_path_buf(),
        })
    }

    fn write(&mut self, version: u64, published: i64, received: i64) -> Result<(), Error> {
        writeln!(
            self.file,
            "{version},{},{}",
            received - published,
            transport::now_us() - published
        )
        .map_err(|source| Error::Log {
            path: self.path.clone(),
            source,
        })
    }
}

/// What the weights stream has said since the actor last looked.
enum Weights {
    /// Nothing new.
    Same,
    /// A new version, now in the network.
    Applied,
    /// The stream ended: training is over.
    Ended,
}

/// Applies the newest complete weights to `net`, if any came.
fn take_weights<N: Network>(
    latest: &Mutex<Latest>,
    net: &mut N,
    latency: Option<&mut LatencyLog>,
) -> Result<Weights, Error>
where
    N::Error: std::fmt::Display,
{
    let (bytes, version, published, received, ended, error) = {
        let mut l = lock(latest);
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
        return Err(Error::Learner(e));
    }
    let Some(bytes) = bytes else {
        return Ok(if ended { Weights::Ended } else { Weights::Same });
    };
    net.load(&bytes)
        .map_err(|e| Error::Network(e.to_string()))?;
    if let Some(log) = latency {
        log.write(version, published, received)?;
    }
    Ok(if ended {
        Weights::Ended
    } else {
        Weights::Applied
    })
}

/// Acts on `world` with `net` until the learner's weight stream ends
/// (training is over) or `shutdown`, flushing what it gathered to the
/// shard first. Acts only with the learner's weights: it waits up to
/// 120 s for the first version. Call it within a tokio runtime, which
/// follows the weights while this thread acts.
pub fn run<N: Network>(
    cfg: &ActorConfig,
    world: &World,
    net: &mut N,
    channel: &Channel,
    shutdown: &CancellationToken,
) -> Result<Report, Error>
where
    N::Error: std::fmt::Display,
{
    check(cfg)?;
    let (latest, _stop) = follow_weights(cfg, shutdown)?;
    let wire_id = cfg.index | (cfg.generation << 16);
    // A shard that dies fails the job at its worker; the timeout is the
    // last resort for an actor left alone.
    let mut sender = Sender::new(channel, wire_id, cfg.backpressure, Duration::from_secs(600))?;
    // A run going on from a checkpoint draws fresh episodes.
    let seed = cfg.seed ^ cfg.start_step.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let mut acting = Acting::new(world, cfg.tasks, &cfg.acting, seed, cfg.index as u64 + 1);
    // Enough for the context of every environment's current episode.
    let context = cfg.context_len + 1;
    let mut ring = Ring::new((cfg.acting.envs * context * 4).max(64));
    let mut latency = cfg
        .latency_log
        .as_deref()
        .map(LatencyLog::open)
        .transpose()?;
    let (mut applied, mut steps) = (false, 0u64);
    let mut counts = Counts::new();
    let wait_start = Instant::now();
    let mut acting_since: Option<Instant> = None;
    loop {
        let ended = match take_weights(&latest, net, latency.as_mut())? {
            Weights::Same => false,
            Weights::Applied => {
                applied = true;
                false
            }
            Weights::Ended => true,
        };
        if ended || shutdown.is_cancelled() {
            // Training is over, or this actor is asked to stop: what it
            // has gathered goes to the shard first.
            sender.flush()?;
            return Ok(Report {
                steps,
                acting_secs: acting_since.map_or(0.0, |t| t.elapsed().as_secs_f64()),
            });
        }
        if !applied {
            if wait_start.elapsed() > Duration::from_secs(120) {
                return Err(Error::Learner(
                    "no weights from the learner after 120 s".into(),
                ));
            }
            std::thread::sleep(Duration::from_millis(5));
            continue;
        }
        acting_since.get_or_insert_with(Instant::now);
        // The run's step, as if every actor stepped as often as this one.
        let global = cfg.start_step + steps * cfg.actors as u64;
        let eps = apex_epsilon(
            cfg.exploration.epsilon(global),
            cfg.index,
            cfg.actors,
            cfg.apex_alpha,
        );
        let mut failed = None;
        acting
            .act(world, net, &mut ring, eps, &mut |t| {
                if failed.is_none()
                    && let Err(e) = sender.push(*t)
                {
                    failed = Some(e);
                }
            })
            .map_err(|e| Error::Network(e.to_string()))?;
        if let Some(e) = failed {
            return Err(e.into());
        }
        steps += cfg.acting.envs as u64;
        counts.add(cfg.acting.envs as u64, &sender);
    }
}

/// Refuses an actor's place in its job that cannot be: an index past the
/// job's actors, or one the wire id cannot carry.
fn check(cfg: &ActorConfig) -> Result<(), Error> {
    if cfg.actors == 0 || cfg.index >= cfg.actors {
        return Err(Error::Config(format!(
            "--index {} is not one of --actors {}",
            cfg.index, cfg.actors
        )));
    }
    if cfg.generation >= 256 || cfg.index >= 1 << 16 {
        return Err(Error::Config(
            "--generation must be under 256 and --index under 65,536".into(),
        ));
    }
    Ok(())
}

/// Follows the learner's weights in the background until the guard drops
/// or `shutdown`: the newest version is in the returned slot.
fn follow_weights(
    cfg: &ActorConfig,
    shutdown: &CancellationToken,
) -> Result<(Arc<Mutex<Latest>>, tokio_util::sync::DropGuard), Error> {
    let latest = Arc::new(Mutex::new(Latest::default()));
    let client = LearnerClient::new(transport::authed(
        transport::channel(&cfg.learner)?,
        cfg.token.as_deref(),
    )?);
    let stop = shutdown.child_token();
    let guard = stop.clone().drop_guard();
    tokio::spawn(
        {
            let latest = latest.clone();
            async move {
                tokio::select! {
                    () = watch(client, latest, stop.clone()) => {}
                    () = stop.cancelled() => {}
                }
            }
        }
        .in_current_span(),
    );
    Ok((latest, guard))
}

/// What an actor counts for Prometheus: its environment steps, and the
/// seconds its sends waited on the shard.
struct Counts {
    steps: metrics::Counter,
    blocked: metrics::SecondsCounter,
    /// The sender's wait already counted.
    blocked_counted: Duration,
}

impl Counts {
    fn new() -> Counts {
        Counts {
            steps: metrics::counter("mqmt_actor_env_steps", "Environment steps this actor took."),
            blocked: metrics::seconds_counter(
                "mqmt_actor_blocked_seconds",
                "Seconds this actor's sends waited on the replay shard (back-pressure).",
            ),
            blocked_counted: Duration::ZERO,
        }
    }

    /// `steps` more steps, and what `sender` has waited since.
    fn add(&mut self, steps: u64, sender: &Sender) {
        self.steps.inc_by(steps);
        let waited = sender.blocked();
        if waited > self.blocked_counted {
            self.blocked
                .inc_by((waited - self.blocked_counted).as_secs_f64());
            self.blocked_counted = waited;
        }
    }
}
