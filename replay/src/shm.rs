//! The host-local transport from actors to their replay shard: iceoryx2
//! publish-subscribe over shared memory. An actor writes fixed-size
//! `#[repr(C)]` batches of transitions straight into a loaned sample (zero
//! copy: the shard reads the same memory), and the shard drains them.
//!
//! Back-pressure is bounded: the service never overwrites (safe overflow
//! off), each subscriber queue holds [`QUEUE`] batches, and when it is full
//! an actor either waits ([`Backpressure::Block`], the default, so the
//! shard's rate limiter paces the actors) or drops the batch
//! ([`Backpressure::Drop`]). Nothing grows: an actor holds at most one
//! batch of its own.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;

use crate::Transition;

/// Transitions per batch.
pub const BATCH: usize = 64;

/// Batches a shard's queue holds per actor before actors wait or drop.
/// Small, because a shard that may take more drains every actor's queue
/// at once (iceoryx2 hands out a subscriber's samples publisher by
/// publisher, so taking one at a time would starve all but the first):
/// the learner can fall behind by at most this many batches per actor on
/// top of the limiter's lead.
pub const QUEUE: usize = 4;

/// The most actors one shard serves.
pub const MAX_ACTORS: usize = 256;

const EMPTY: Transition = Transition {
    episode: 0,
    cell: 0,
    next_cell: 0,
    subtask: 0,
    root: 0,
    reward: 0.0,
    next_label: 0,
    action: 0,
    flags: 0,
};

/// A batch of up to [`BATCH`] transitions from one actor.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("mqmt::TransitionBatch/v2")]
pub struct WireBatch {
    /// The sending actor.
    pub actor: u32,
    /// How many of `items` are filled.
    pub len: u32,
    /// The sequence number of `items[0]`; the others follow it.
    pub first_seq: u64,
    /// The transitions.
    pub items: [Transition; BATCH],
}

impl WireBatch {
    /// An empty batch from `actor`.
    pub const fn empty(actor: u32) -> WireBatch {
        WireBatch {
            actor,
            len: 0,
            first_seq: 0,
            items: [EMPTY; BATCH],
        }
    }

    /// The filled transitions, each with its sequence number.
    pub fn transitions(&self) -> impl Iterator<Item = (u64, Transition)> + '_ {
        self.items[..(self.len as usize).min(BATCH)]
            .iter()
            .copied()
            .enumerate()
            .map(|(i, t)| (self.first_seq + i as u64, t))
    }
}

/// What an actor does when its shard's queue is full.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backpressure {
    /// Wait until the shard takes the batch (bounded by a timeout, after
    /// which the shard is taken to be gone).
    #[default]
    Block,
    /// Drop the batch and count it.
    Drop,
}

/// A transport error.
#[derive(Debug, thiserror::Error)]
pub enum ShmError {
    /// iceoryx2 refused.
    #[error("shared memory transport: {0}")]
    Ipc(String),
    /// The shard took nothing for too long.
    #[error("the replay shard took nothing for {0:?}: is it running?")]
    Stalled(Duration),
}

fn ipc(e: impl std::fmt::Display) -> ShmError {
    ShmError::Ipc(e.to_string())
}

type Svc = ipc::Service;
type Factory = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, WireBatch, ()>;

/// Where the processes of one host meet: the iceoryx2 prefix (isolating
/// one deployment or test from another) and the service name (one per
/// job and shard).
#[derive(Clone, Debug)]
pub struct Channel {
    /// Prefix of every shared-memory object.
    pub prefix: String,
    /// The service's name.
    pub service: String,
}

impl Channel {
    /// A node of this prefix. Creating it also removes what the prefix's
    /// dead nodes left (iceoryx2's `cleanup_dead_nodes_on_creation`, on by
    /// default), so a restarted shard or actor never trips on them.
    fn node(&self) -> Result<Node<Svc>, ShmError> {
        set_log_level_from_env_or(LogLevel::Warn);
        let mut cfg = Config::default();
        cfg.global.prefix = FileName::new(self.prefix.as_bytes()).map_err(ipc)?;
        NodeBuilder::new()
            .config(&cfg)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(ipc)
    }

    fn open(&self, node: &Node<Svc>) -> Result<Factory, ShmError> {
        let name: ServiceName = self.service.as_str().try_into().map_err(ipc)?;
        node.service_builder(&name)
            .publish_subscribe::<WireBatch>()
            .max_publishers(MAX_ACTORS)
            .max_subscribers(1)
            .max_nodes(MAX_ACTORS + 4)
            .subscriber_max_buffer_size(QUEUE)
            .history_size(0)
            .enable_safe_overflow(false)
            .open_or_create()
            .map_err(ipc)
    }
}

/// An actor's sending end.
pub struct Sender {
    _node: Node<Svc>,
    service: Factory,
    publisher: iceoryx2::port::publisher::Publisher<Svc, WireBatch, ()>,
    policy: Backpressure,
    timeout: Duration,
    batch: WireBatch,
    next_seq: u64,
    dropped: u64,
    blocked: Duration,
    waiting: Arc<AtomicU64>,
}

impl Sender {
    /// Opens `channel` for actor `actor`.
    pub fn new(
        channel: &Channel,
        actor: u32,
        policy: Backpressure,
        timeout: Duration,
    ) -> Result<Sender, ShmError> {
        let node = channel.node()?;
        let service = channel.open(&node)?;
        let builder = service.publisher_builder().max_loaned_samples(1);
        // How long the send under way has waited for room in the shard's
        // queue (nanoseconds; written only while it waits).
        let waiting = Arc::new(AtomicU64::new(0));
        let publisher = match policy {
            // A shard that died with a full queue would hold a blocked
            // send forever: give up after the timeout.
            Backpressure::Block => builder
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .set_backpressure_handler({
                    let waiting = waiting.clone();
                    move |info: &iceoryx2::port::BackpressureInfo| {
                        waiting.store(info.elapsed_time.as_nanos() as u64, Ordering::Relaxed);
                        if info.elapsed_time > timeout {
                            iceoryx2::port::BackpressureAction::DiscardDataAndFail
                        } else {
                            iceoryx2::port::BackpressureAction::Retry
                        }
                    }
                }),
            Backpressure::Drop => builder.backpressure_strategy(BackpressureStrategy::DiscardData),
        }
        .create()
        .map_err(ipc)?;
        Ok(Sender {
            _node: node,
            service,
            publisher,
            policy,
            timeout,
            batch: WireBatch::empty(actor),
            next_seq: 0,
            dropped: 0,
            blocked: Duration::ZERO,
            waiting,
        })
    }

    /// How long sends have waited for the shard to take a batch: for room
    /// in its full queue (back-pressure), or for it to subscribe.
    pub fn blocked(&self) -> Duration {
        self.blocked
    }

    /// Batches dropped so far (only under [`Backpressure::Drop`]).
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Queues one transition (its `seq` is assigned here, counting from
    /// 0), sending the batch when it is full.
    ///
    /// Inlined, so that the caller builds `t` in the batch: called across
    /// crates, the caller wrote `t` field by field on its stack and this
    /// read it back 16 bytes at a time, a store-forwarding stall that was
    /// 70 % of the push and a third of an actor's sending.
    #[inline]
    pub fn push(&mut self, t: Transition) -> Result<(), ShmError> {
        if self.batch.len == 0 {
            self.batch.first_seq = self.next_seq;
        }
        self.next_seq += 1;
        let i = self.batch.len as usize;
        self.batch.items[i] = t;
        self.batch.len += 1;
        if self.batch.len as usize == BATCH {
            self.flush()?;
        }
        Ok(())
    }

    /// Sends what is queued.
    pub fn flush(&mut self) -> Result<(), ShmError> {
        if self.batch.len == 0 {
            return Ok(());
        }
        // Timed only once a send is not delivered (a clock read per batch
        // was some 3 % of an actor's sending).
        let mut start: Option<Instant> = None;
        let mut pause = Duration::from_micros(50);
        loop {
            let sample = self.publisher.loan_uninit().map_err(ipc)?;
            let sample = sample.write_payload(self.batch);
            let sent = sample.send();
            // Only a send that waited wrote it: one atomic read per batch.
            if self.waiting.load(Ordering::Relaxed) > 0 {
                self.blocked += Duration::from_nanos(self.waiting.swap(0, Ordering::Relaxed));
            }
            let reached = match sent {
                Ok(n) => n,
                Err(iceoryx2::port::SendError::UnableToDeliver) => {
                    return Err(ShmError::Stalled(self.timeout));
                }
                Err(e) => return Err(ipc(e)),
            };
            if reached > 0 {
                break;
            }
            if self.policy == Backpressure::Drop
                && self.service.dynamic_config().number_of_subscribers() > 0
            {
                self.dropped += 1;
                break;
            }
            // Not delivered: no subscriber yet, or its connection to this
            // publisher not made yet. Send the same batch again.
            if start.get_or_insert_with(Instant::now).elapsed() > self.timeout {
                return Err(ShmError::Stalled(self.timeout));
            }
            std::thread::sleep(pause);
            pause = (pause * 2).min(Duration::from_millis(20));
        }
        if let Some(start) = start {
            self.blocked += start.elapsed();
        }
        self.batch.len = 0;
        Ok(())
    }
}

/// A shard's receiving end.
pub struct Receiver {
    _node: Node<Svc>,
    _service: Factory,
    subscriber: iceoryx2::port::subscriber::Subscriber<Svc, WireBatch, ()>,
}

impl Receiver {
    /// Opens (creating) `channel`'s service as its one subscriber.
    pub fn new(channel: &Channel) -> Result<Receiver, ShmError> {
        let node = channel.node()?;
        let service = channel.open(&node)?;
        let subscriber = service.subscriber_builder().create().map_err(ipc)?;
        Ok(Receiver {
            _node: node,
            _service: service,
            subscriber,
        })
    }

    /// Hands every waiting batch to `f`; returns how many there were.
    /// Also connects publishers that appeared since the last call.
    pub fn drain(&self, mut f: impl FnMut(&WireBatch)) -> Result<usize, ShmError> {
        self.subscriber.update_connections().map_err(ipc)?;
        let mut n = 0;
        while let Some(sample) = self.subscriber.receive().map_err(ipc)? {
            let batch = sample.payload();
            touch(batch);
            f(batch);
            n += 1;
        }
        Ok(n)
    }
}

/// Reads one byte of every cache line of `batch`'s filled part, each read
/// independent of the others, so that the processor fetches the lines the
/// actor just wrote (from its core) all at once rather than one miss after
/// another as the shard walks the batch.
#[inline]
fn touch(batch: &WireBatch) {
    // 28-byte transitions: every second one starts in a new 64-byte line
    // or close to it.
    let filled = &batch.items[..(batch.len as usize).min(BATCH)];
    let mut any = 0u8;
    for t in filled.iter().step_by(2) {
        any ^= t.flags;
    }
    std::hint::black_box(any);
}

/// Removes what the iceoryx2 processes of `prefix` that died (`kill -9`,
/// a crash) left behind: their nodes' files, and their ports in the
/// services they used; a service that no live process holds goes with
/// them. Returns how many dead nodes were cleaned up. Every actor and
/// shard does this as it starts (creating its node); a worker does it
/// once the processes of a job are gone, so nothing of a killed process
/// outlives its job.
pub fn cleanup_dead(prefix: &str) -> Result<u64, ShmError> {
    set_log_level_from_env_or(LogLevel::Warn);
    let mut cfg = Config::default();
    cfg.global.prefix = FileName::new(prefix.as_bytes()).map_err(ipc)?;
    let mut dead = 0;
    Node::<Svc>::list(&cfg, |state| {
        if let NodeState::Dead(node) = state {
            if node.try_remove_stale_resources().is_ok() {
                dead += 1;
            }
        }
        CallbackProgression::Continue
    })
    .map_err(ipc)?;
    Ok(dead)
}

/// Removes what iceoryx2 left in `/dev/shm` under `prefix` (its
/// per-prefix counter, and the segments of processes that were killed):
/// for when every process of a deployment or test has stopped.
pub fn remove_shm(prefix: &str) {
    if prefix.is_empty() {
        return;
    }
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for e in dir.flatten() {
            if e.file_name().to_string_lossy().starts_with(prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two actors in threads of this process (the transport test across
    /// processes is in the workspace's tests): every transition arrives
    /// exactly once, in order per actor, through a queue far smaller than
    /// what is sent (so the senders block and resume).
    #[test]
    fn two_actors_arrive_exactly_once_in_order() {
        let channel = Channel {
            prefix: format!("mqmtut{}_", std::process::id()),
            service: "test/transport".into(),
        };
        let rx = Receiver::new(&channel).unwrap();
        const N: u64 = 5000;
        let senders: Vec<_> = (0..2u32)
            .map(|actor| {
                let channel = channel.clone();
                std::thread::spawn(move || {
                    let mut tx = Sender::new(
                        &channel,
                        actor,
                        Backpressure::Block,
                        Duration::from_secs(20),
                    )
                    .unwrap();
                    for i in 0..N {
                        tx.push(Transition {
                            episode: (i / 7) as u32,
                            cell: i as u32,
                            next_cell: actor,
                            action: (i % 4) as u8,
                            flags: Transition::flags(false, i % 7 == 6),
                            ..Transition::default()
                        })
                        .unwrap();
                    }
                    tx.flush().unwrap();
                })
            })
            .collect();
        let mut next = [0u64; 2];
        let start = Instant::now();
        while next.iter().any(|&n| n < N) {
            assert!(
                start.elapsed() < Duration::from_secs(60),
                "stalled at {next:?}"
            );
            let got = rx
                .drain(|b| {
                    for (seq, t) in b.transitions() {
                        let a = b.actor as usize;
                        assert_eq!(seq, next[a], "actor {a}");
                        assert_eq!(t.cell as u64, next[a]);
                        assert_eq!(t.next_cell, b.actor);
                        next[a] += 1;
                    }
                })
                .unwrap();
            if got == 0 {
                // A slow shard: the senders must wait, not drop.
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        for s in senders {
            s.join().unwrap();
        }
        assert_eq!(next, [N, N]);
        drop(rx);
        remove_shm(&channel.prefix);
    }

    #[test]
    fn a_sender_counts_the_time_it_waits_on_a_full_queue() {
        let channel = Channel {
            prefix: format!("mqmtbp{}_", std::process::id()),
            service: "test/backpressure".into(),
        };
        let rx = Receiver::new(&channel).unwrap();
        let sender = {
            let channel = channel.clone();
            std::thread::spawn(move || {
                let mut tx =
                    Sender::new(&channel, 0, Backpressure::Block, Duration::from_secs(20)).unwrap();
                let push = |tx: &mut Sender, n: usize| {
                    for i in 0..n as u32 {
                        tx.push(Transition {
                            cell: i,
                            ..Transition::default()
                        })
                        .unwrap();
                    }
                };
                // As many batches as the queue holds: no wait.
                push(&mut tx, QUEUE * BATCH);
                let (before, at) = (tx.blocked(), Instant::now());
                // One more waits until the shard takes some.
                push(&mut tx, BATCH);
                (before, tx.blocked() - before, at.elapsed())
            })
        };
        // The shard takes nothing for 300 ms.
        std::thread::sleep(Duration::from_millis(300));
        let start = Instant::now();
        let mut got = 0;
        while got < QUEUE + 1 && start.elapsed() < Duration::from_secs(20) {
            got += rx.drain(|_| {}).unwrap();
        }
        let (before, waited, took) = sender.join().unwrap();
        assert!(before < Duration::from_millis(50), "{before:?}");
        // What it counts is about how long the send took.
        assert!(
            waited > Duration::from_millis(150) && waited <= took,
            "waited {waited:?} of {took:?}"
        );
        drop(rx);
        remove_shm(&channel.prefix);
    }
}
