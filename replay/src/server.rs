//! The replay shard process: it drains its host's actors' batches from
//! iceoryx2 shared memory into the ring, and serves sampled batches (cells
//! and episode links; the learner rebuilds the features) over gRPC, at the
//! in-process runner's ratio of updates to environment steps.
//!
//! [`run`] is the whole process; `mqmt replay` only reads its flags and
//! the job's files into a [`ShardConfig`], binds, and calls it.

use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use mqmt_proto::auth::Check;
use mqmt_proto::transport;
use mqmt_proto::v1::replay_server::{Replay, ReplayServer};
use mqmt_proto::v1::{
    InsertBatch, InsertResponse, ReplayStats, ReplayStatsRequest, SampleBatch, SampleRequest,
};
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};

use crate::Snapshot;
use crate::codec::{to_batch, unpack};
use crate::shard::{Limiter, Shard, sampler};
use crate::shm::{Channel, Receiver};

/// Everything a shard runs with.
#[derive(Clone, Debug)]
pub struct ShardConfig {
    /// The ring's capacity (transitions).
    pub capacity: usize,
    /// The update schedule it enforces.
    pub limiter: Limiter,
    /// Transitions per sampled batch when the learner does not say.
    pub batch_size: usize,
    /// Steps of history per sampled row (the context) when the learner
    /// does not say.
    pub history: usize,
    /// The bearer token every call must carry (`None`: none).
    pub token: Option<String>,
    /// Where a run going on from a checkpoint stood.
    pub resume: Option<Resumed>,
}

/// A shard's state at a checkpoint of its run.
#[derive(Clone, Debug)]
pub struct Resumed {
    /// The replay (cells and links, oldest first).
    pub replay: Snapshot,
    /// Transitions the run had taken in.
    pub inserted: u64,
    /// Batches of it the learner had used.
    pub used: u64,
    /// The run of the shard it was (0: unknown, draw a new one).
    pub instance: u64,
}

/// Why a shard stopped other than being asked to.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The checkpoint's replay cannot be taken back.
    #[error("cannot resume from it: {0}")]
    Resume(#[from] crate::shard::ResumeError),
    /// The actors' shared memory failed.
    #[error("replay shard: {0}")]
    Ingest(#[from] crate::shm::ShmError),
    /// The thread taking the actors' batches stopped.
    #[error("replay shard: the thread taking the actors' batches stopped")]
    IngestStopped,
    /// The server failed.
    #[error("replay server: {0}")]
    Serve(#[from] tonic::transport::Error),
    /// The transport could not be set up.
    #[error(transparent)]
    Transport(#[from] transport::Error),
}

/// The shard and the signal that it changed.
struct Shared {
    shard: Mutex<Shard>,
    changed: Condvar,
    /// When the run's last transition went in (µs since the epoch; 0
    /// before): what `mqmt bench` times a transport by, without polling
    /// the shard hard while it measures.
    full_at_us: AtomicI64,
    /// Set when the shard stops: the ingest thread returns.
    stop: AtomicBool,
}

impl Shared {
    /// Notes the moment the shard became full, the first time it is.
    fn mark_full(&self) {
        let _ = self.full_at_us.compare_exchange(
            0,
            transport::now_us(),
            Ordering::SeqCst,
            Ordering::SeqCst,
        );
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Shard> {
        self.shard.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Builds the shard `cfg` asks for, and the run of it this is.
fn shard(cfg: &ShardConfig) -> Result<(Shard, u64), Error> {
    // This run of the shard; one going on from a checkpoint is the run it
    // was taken from, so that the learner's counts of it still hold.
    let fresh = rand::random::<u64>() | 1;
    let Some(r) = &cfg.resume else {
        return Ok((Shard::new(cfg.capacity, cfg.limiter), fresh));
    };
    let shard = Shard::resume(cfg.capacity, cfg.limiter, &r.replay, r.inserted, r.used)
        .map_err(Error::Resume)?;
    tracing::info!(
        held = r.replay.len(),
        inserted = r.inserted,
        served = r.used,
        "resumed: {} transitions held, {} taken in, {} batches served",
        r.replay.len(),
        r.inserted,
        r.used
    );
    let instance = if r.instance != 0 { r.instance } else { fresh };
    Ok((shard, instance))
}

/// Runs a shard on `listener`, fed by `channel`'s actors, until
/// `shutdown` (then it refuses new calls and gives open streams a moment)
/// or until its shared memory fails. `ready` is called once the shard
/// holds its replay and takes its actors' batches, before it serves: where
/// a process announces its address.
pub async fn run(
    cfg: ShardConfig,
    channel: Channel,
    listener: tokio::net::TcpListener,
    ready: impl FnOnce() -> Result<(), transport::Error>,
    shutdown: CancellationToken,
) -> Result<(), Error> {
    let (shard, instance) = shard(&cfg)?;
    let shared = Arc::new(Shared {
        shard: Mutex::new(shard),
        changed: Condvar::new(),
        full_at_us: AtomicI64::new(0),
        stop: AtomicBool::new(false),
    });
    // The ingest thread stops when this returns.
    struct Stop(Arc<Shared>);
    impl Drop for Stop {
        fn drop(&mut self) {
            self.0.stop.store(true, Ordering::SeqCst);
        }
    }
    let _stop = Stop(shared.clone());
    let (failed_tx, failed) = tokio::sync::oneshot::channel();
    {
        let shared = shared.clone();
        std::thread::spawn(move || {
            let _ = failed_tx.send(ingest(channel, shared));
        });
    }
    ready()?;
    let exported = shared.clone();
    tokio::spawn(export(shared.clone(), shutdown.clone()));
    let span = tracing::Span::current();
    let service = ReplayService {
        shared,
        instance,
        batch_size: cfg.batch_size,
        history: cfg.history,
        span,
    };
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter.set_serving::<ReplayServer<ReplayService>>().await;
    let served = tonic::transport::Server::builder()
        .layer(tonic::service::InterceptorLayer::new(Check::new(cfg.token)))
        .add_service(health)
        .add_service(transport::reflection()?)
        .add_service(
            ReplayServer::new(service)
                .max_decoding_message_size(transport::MAX_MESSAGE)
                .max_encoding_message_size(transport::MAX_MESSAGE),
        )
        .serve_with_incoming_shutdown(
            transport::incoming(listener),
            shutdown.clone().cancelled_owned(),
        );
    let ended = tokio::select! {
        r = served => Ok(r?),
        // Asked to stop: refuse new calls, give open streams a moment.
        _ = async {
            shutdown.cancelled().await;
            tokio::time::sleep(Duration::from_secs(2)).await;
        } => Ok(()),
        r = failed => match r {
            Ok(Err(e)) => Err(e.into()),
            // The ingest loop only ends by failing, or by panicking.
            Ok(Ok(())) | Err(_) => Err(Error::IngestStopped),
        },
    };
    // The last counts, for the process's last metrics.
    Series::get().update(&exported);
    ended
}

struct ReplayService {
    shared: Arc<Shared>,
    instance: u64,
    batch_size: usize,
    history: usize,
    /// The process's span, for the handlers' lines.
    span: tracing::Span,
}

type BatchStream = ReceiverStream<Result<SampleBatch, Status>>;

#[tonic::async_trait]
impl Replay for ReplayService {
    type SampleStream = BatchStream;

    async fn sample(
        &self,
        request: Request<SampleRequest>,
    ) -> Result<Response<Self::SampleStream>, Status> {
        let req = request.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel(2);
        let shared = self.shared.clone();
        if req.newest > 0 {
            let batch = {
                let shard = shared.lock();
                let snap = shard.newest(req.newest as usize);
                let rows = (0..snap.len()).collect();
                to_batch(&snap, rows, shard.stats().inserted, self.instance)
            };
            let _ = tx.send(Ok(batch)).await;
            return Ok(Response::new(ReceiverStream::new(rx)));
        }
        if let Some(t) = req.taken.iter().find(|t| t.instance == self.instance) {
            let back = shared.lock().rewind(t.count);
            if back > 0 {
                let _in = self.span.enter();
                tracing::info!(
                    used = t.count,
                    due_again = back,
                    "the learner used {} batches; {back} are due again",
                    t.count
                );
                shared.changed.notify_all();
            }
        }
        let n = match req.batch_size {
            0 => self.batch_size,
            b if b as usize > 65_536 => {
                return Err(Status::invalid_argument("batch_size is over 65,536"));
            }
            b => b as usize,
        };
        let history = if req.history == 0 {
            self.history
        } else {
            (req.history as usize).min(1024)
        };
        let mut rng = sampler(req.seed);
        let instance = self.instance;
        std::thread::spawn(move || {
            loop {
                let batch = {
                    let mut shard = shared.lock();
                    loop {
                        if tx.is_closed() {
                            return;
                        }
                        let inserted = shard.stats().inserted;
                        if let Some((snap, rows)) = shard.sample(&mut rng, n, history) {
                            break to_batch(&snap, rows, inserted, instance);
                        }
                        shard = shared
                            .changed
                            .wait_timeout(shard, Duration::from_millis(100))
                            .unwrap_or_else(|p| p.into_inner())
                            .0;
                    }
                };
                // A batch was taken: inserts may go on.
                shared.changed.notify_all();
                if tx.blocking_send(Ok(batch)).is_err() {
                    return;
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn insert(
        &self,
        request: Request<tonic::Streaming<InsertBatch>>,
    ) -> Result<Response<InsertResponse>, Status> {
        let mut stream = request.into_inner();
        while let Some(b) = stream.message().await? {
            let sent = unpack(&b).map_err(|e| Status::invalid_argument(e.to_string()))?;
            let mut at = 0;
            while at < sent.len() {
                {
                    let mut shard = self.shared.lock();
                    while at < sent.len() && (shard.full() || shard.may_insert()) {
                        shard.insert(b.actor, sent[at].0, &sent[at].1);
                        at += 1;
                    }
                    if shard.full() {
                        self.shared.mark_full();
                    }
                }
                self.shared.changed.notify_all();
                if at < sent.len() {
                    // The learner is behind: wait as an actor would.
                    tokio::time::sleep(Duration::from_millis(1)).await;
                }
            }
        }
        let inserted = self.shared.lock().stats().inserted;
        Ok(Response::new(InsertResponse { inserted }))
    }

    async fn stats(
        &self,
        _request: Request<ReplayStatsRequest>,
    ) -> Result<Response<ReplayStats>, Status> {
        let shard = self.shared.lock();
        let s = shard.stats();
        Ok(Response::new(ReplayStats {
            inserted: s.inserted,
            stored: shard.ring().len() as u64,
            sampled_batches: s.sampled,
            dropped: s.dropped,
            duplicates: s.duplicates,
            lost: s.lost,
            finished: shard.finished(),
            instance: self.instance,
            due: shard.due(),
            full_at_unix_us: self.shared.full_at_us.load(Ordering::SeqCst),
        }))
    }
}

/// The shard's Prometheus series (`mqmt_shard_*`), registered once in a
/// process, and the counts they were last set from.
struct Series {
    counters: [mqmt_proto::metrics::Counter; 5],
    last: Mutex<[u64; 5]>,
    stored: mqmt_proto::metrics::FGauge,
    capacity: mqmt_proto::metrics::FGauge,
    occupancy: mqmt_proto::metrics::FGauge,
}

impl Series {
    fn get() -> &'static Series {
        use mqmt_proto::metrics::{counter, gauge};
        static S: std::sync::OnceLock<Series> = std::sync::OnceLock::new();
        S.get_or_init(|| Series {
            counters: [
                counter(
                    "mqmt_shard_transitions_in",
                    "Transitions the shard has taken in.",
                ),
                counter(
                    "mqmt_shard_batches_served",
                    "Sampled batches the shard has served.",
                ),
                counter(
                    "mqmt_shard_duplicates",
                    "Transitions that came twice (an actor's batch sent again), kept once.",
                ),
                counter(
                    "mqmt_shard_gaps",
                    "Transitions missing from an actor's sequence (lost on the way).",
                ),
                counter(
                    "mqmt_shard_dropped",
                    "Transitions refused because the run's length was already in.",
                ),
            ],
            last: Mutex::new([0; 5]),
            stored: gauge("mqmt_shard_stored", "Transitions in the shard's ring."),
            capacity: gauge("mqmt_shard_capacity", "The ring's capacity in transitions."),
            occupancy: gauge("mqmt_shard_occupancy", "The ring's fill, from 0 to 1."),
        })
    }

    /// Sets the series from the shard's counts now.
    fn update(&self, shared: &Shared) {
        let (s, len, cap) = {
            let shard = shared.lock();
            (shard.stats(), shard.ring().len(), shard.ring().capacity())
        };
        let now = [s.inserted, s.sampled, s.duplicates, s.lost, s.dropped];
        let mut last = self.last.lock().unwrap_or_else(|p| p.into_inner());
        for ((c, was), n) in self.counters.iter().zip(last.iter_mut()).zip(now) {
            c.inc_by(n.saturating_sub(*was));
            *was = n.max(*was);
        }
        self.stored.set(len as f64);
        self.capacity.set(cap as f64);
        self.occupancy.set(len as f64 / cap.max(1) as f64);
    }
}

/// Updates the shard's series every second until `stop`.
async fn export(shared: Arc<Shared>, stop: CancellationToken) {
    loop {
        Series::get().update(&shared);
        tokio::select! {
            () = tokio::time::sleep(Duration::from_secs(1)) => {}
            () = stop.cancelled() => return,
        }
    }
}

/// How long the shard yields, rather than sleeps, after its actors' queues
/// last held something.
const SPIN: Duration = Duration::from_micros(100);

/// Drains the actors' batches into the shard while the limiter allows;
/// returns when the shard stops (`Ok`) or its shared memory fails.
fn ingest(channel: Channel, shared: Arc<Shared>) -> Result<(), crate::shm::ShmError> {
    let rx = Receiver::new(&channel)?;
    // When the queues were last found holding something: a shard that
    // drains faster than its actors send finds them empty between
    // batches, and sleeping then would stall every actor behind a full
    // queue of QUEUE batches for the whole sleep. So it yields for a
    // moment before it sleeps.
    let mut busy = Instant::now();
    loop {
        if shared.stop.load(Ordering::SeqCst) {
            return Ok(());
        }
        let mut shard = shared.lock();
        if shard.full() {
            // The run has its steps: take and drop the rest, so that no
            // actor waits on a queue that will never drain.
            rx.drain(|b| {
                shard.insert_wire(b);
            })?;
            drop(shard);
            std::thread::sleep(Duration::from_millis(1));
            continue;
        }
        if !shard.may_insert() {
            // The learner is behind: let the actors' queue fill.
            let _ = shared
                .changed
                .wait_timeout(shard, Duration::from_millis(50))
                .unwrap_or_else(|p| p.into_inner());
            continue;
        }
        // Everything waiting, from every actor: fair to all of them.
        let took = rx.drain(|b| {
            shard.insert_wire(b);
        })?;
        if shard.full() {
            shared.mark_full();
        }
        drop(shard);
        if took > 0 {
            busy = Instant::now();
            shared.changed.notify_all();
        } else if busy.elapsed() < SPIN {
            std::thread::yield_now();
        } else {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
}
