//! `mqmt replay`: a host's replay shard. It drains its actors' batches from
//! iceoryx2 shared memory into the replay ring, and serves sampled batches
//! (cells and episode links; the learner rebuilds the features) over gRPC,
//! at the in-process runner's ratio of updates to environment steps.

use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use mqmt_proto::v1::replay_server::{Replay, ReplayServer};
use mqmt_proto::v1::{
    InsertBatch, InsertResponse, ReplayStats, ReplayStatsRequest, SampleBatch, SampleRequest,
};
use replay::Snapshot;
use replay::shard::{Limiter, Shard, sampler};
use replay::shm::{Channel, Receiver};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};

use super::grpc;
use super::job::JobDir;
use super::{CliError, CliResult};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    host: super::job::HostJob,
    /// Where to serve `Sample` (port 0: a free one).
    #[arg(long, default_value = "127.0.0.1:0")]
    listen: String,
    /// Write the bound address here once listening.
    #[arg(long)]
    ready_file: Option<String>,
    /// Batches the learner may fall behind before the actors wait.
    #[arg(long, default_value_t = 32)]
    max_lead: u64,
    /// Go on from this checkpoint (one written in the middle of training):
    /// its replay back in the ring, its transitions and updates counted.
    #[arg(long)]
    resume: Option<String>,
    #[command(flatten)]
    token: grpc::TokenArgs,
}

/// The shard and the signal that it changed.
struct Shared {
    shard: Mutex<Shard>,
    changed: Condvar,
    /// When the run's last transition went in (µs since the epoch; 0
    /// before): what `mqmt bench` times a transport by, without polling
    /// the shard hard while it measures.
    full_at_us: std::sync::atomic::AtomicI64,
}

impl Shared {
    /// Notes the moment the shard became full, the first time it is.
    fn mark_full(&self) {
        let _ = self.full_at_us.compare_exchange(
            0,
            grpc::now_us(),
            std::sync::atomic::Ordering::SeqCst,
            std::sync::atomic::Ordering::SeqCst,
        );
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Shard> {
        self.shard.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// A snapshot (cells, links) as the wire's columns.
pub fn to_batch(snap: &Snapshot, sampled: Vec<usize>, inserted: u64, instance: u64) -> SampleBatch {
    SampleBatch {
        cell: snap.cell.clone(),
        next_cell: snap.next_cell.clone(),
        action: snap.action.iter().map(|&a| a as u32).collect(),
        next_label: snap.next_label.iter().map(|&l| l as u32).collect(),
        reward: snap.reward.clone(),
        subtask: snap.subtask.clone(),
        root: snap.root.clone(),
        terminal: snap.terminal.clone(),
        prev: snap.prev.clone(),
        sampled: sampled.into_iter().map(|r| r as u32).collect(),
        inserted,
        instance,
    }
}

/// The wire's columns as a snapshot (without features), checked.
pub fn from_batch(b: &SampleBatch) -> Result<(Snapshot, Vec<usize>), String> {
    let n = b.cell.len();
    let lens = [
        b.next_cell.len(),
        b.action.len(),
        b.next_label.len(),
        b.reward.len(),
        b.subtask.len(),
        b.root.len(),
        b.terminal.len(),
        b.prev.len(),
    ];
    if lens.iter().any(|&l| l != n)
        || b.sampled.iter().any(|&r| r as usize >= n)
        || b.action.iter().any(|&a| a > u8::MAX as u32)
        || b.next_label.iter().any(|&l| l > u16::MAX as u32)
    {
        return Err("a sampled batch whose columns disagree".into());
    }
    let snap = Snapshot {
        obs_dim: 0,
        action: b.action.iter().map(|&a| a as u8).collect(),
        next_label: b.next_label.iter().map(|&l| l as u16).collect(),
        reward: b.reward.clone(),
        subtask: b.subtask.clone(),
        root: b.root.clone(),
        terminal: b.terminal.clone(),
        prev: b.prev.clone(),
        cell: b.cell.clone(),
        next_cell: b.next_cell.clone(),
        ..Snapshot::default()
    };
    Ok((snap, b.sampled.iter().map(|&r| r as usize).collect()))
}

/// Transitions in a gRPC batch, checked.
pub fn unpack(b: &InsertBatch) -> Result<Vec<replay::shard::Sent>, String> {
    let n = b.seq.len();
    let lens = [
        b.episode.len(),
        b.cell.len(),
        b.next_cell.len(),
        b.subtask.len(),
        b.root.len(),
        b.reward.len(),
        b.next_label.len(),
        b.action.len(),
        b.flags.len(),
    ];
    if lens.iter().any(|&l| l != n) {
        return Err("an insert batch whose columns disagree".into());
    }
    if n > 65_536 {
        return Err("an insert batch of more than 65,536 transitions".into());
    }
    (0..n)
        .map(|i| {
            Ok(replay::shard::Sent {
                seq: b.seq[i],
                episode: b.episode[i],
                cell: b.cell[i],
                next_cell: b.next_cell[i],
                next_label: u16::try_from(b.next_label[i]).map_err(|_| "next_label over 65,535")?,
                action: u8::try_from(b.action[i]).map_err(|_| "action over 255")?,
                reward: b.reward[i],
                subtask: b.subtask[i],
                root: b.root[i],
                terminal: b.flags[i] & 1 != 0,
                last: b.flags[i] & 2 != 0,
            })
        })
        .collect::<Result<_, &str>>()
        .map_err(str::to_string)
}

/// Transitions as a gRPC batch.
pub fn pack(actor: u32, sent: &[replay::shard::Sent]) -> InsertBatch {
    InsertBatch {
        actor,
        seq: sent.iter().map(|t| t.seq).collect(),
        episode: sent.iter().map(|t| t.episode).collect(),
        cell: sent.iter().map(|t| t.cell).collect(),
        next_cell: sent.iter().map(|t| t.next_cell).collect(),
        subtask: sent.iter().map(|t| t.subtask).collect(),
        root: sent.iter().map(|t| t.root).collect(),
        reward: sent.iter().map(|t| t.reward).collect(),
        next_label: sent.iter().map(|t| u32::from(t.next_label)).collect(),
        action: sent.iter().map(|t| u32::from(t.action)).collect(),
        flags: sent
            .iter()
            .map(|t| u32::from(t.terminal) | (u32::from(t.last) << 1))
            .collect(),
    }
}

struct ReplayService {
    shared: Arc<Shared>,
    instance: u64,
    batch_size: usize,
    history: usize,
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
                eprintln!(
                    "replay: the learner used {} batches; {back} are due again",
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
            let sent = unpack(&b).map_err(Status::invalid_argument)?;
            let mut at = 0;
            while at < sent.len() {
                {
                    let mut shard = self.shared.lock();
                    while at < sent.len() && (shard.full() || shard.may_insert()) {
                        shard.insert(b.actor, &sent[at]);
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
            full_at_unix_us: self
                .shared
                .full_at_us
                .load(std::sync::atomic::Ordering::SeqCst),
        }))
    }
}

/// How long the shard yields, rather than sleeps, after its actors' queues
/// last held something.
const SPIN: Duration = Duration::from_micros(100);

/// Drains the actors' batches into the shard while the limiter allows.
fn ingest(channel: Channel, shared: Arc<Shared>) -> anyhow::Result<()> {
    let rx = Receiver::new(&channel)?;
    // When the queues were last found holding something: a shard that
    // drains faster than its actors send finds them empty between
    // batches, and sleeping then would stall every actor behind a full
    // queue of QUEUE batches for the whole sleep. So it yields for a
    // moment before it sleeps.
    let mut busy = Instant::now();
    loop {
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

pub fn run(args: &Args) -> CliResult {
    grpc::exit_with_parent();
    let dir = JobDir::open(&args.host.job_dir);
    let (_, cfg, _, _) = dir.train_setup()?;
    let token = args.token.token()?;
    // With several rollout hosts, each shard holds its part of the
    // learning-starts steps; the updates per step stay the run's.
    let hosts = u64::from(dir.spec()?.rollout_hosts.max(1));
    let limiter = Limiter {
        learning_starts: cfg.learning_starts.div_ceil(hosts),
        train_every: cfg.train_every,
        max_lead: args.max_lead.max(1),
        total: cfg.steps,
    };
    // This run of the shard; one going on from a checkpoint is the run it
    // was taken from, so that the learner's counts of it still hold.
    let mut instance = rand::random::<u64>() | 1;
    // The job's trained checkpoint has no replay to go on from: training
    // is over, and this shard only stands by.
    let resume = match &args.resume {
        Some(path) if mqmt::train::resume_counts(std::path::Path::new(path))?.is_none() => {
            eprintln!("replay: {path} is a trained checkpoint: training is over");
            None
        }
        other => other.clone(),
    };
    let shard = match &resume {
        Some(path) => {
            let r = mqmt::train::load_resume(std::path::Path::new(path))?;
            let used = match r
                .point
                .shards
                .iter()
                .find(|s| s.instance == r.point.instance)
            {
                Some(s) => s.taken,
                None => r.updates,
            };
            if r.point.instance != 0 {
                instance = r.point.instance;
            }
            let shard = Shard::resume(
                cfg.replay_capacity,
                limiter,
                &r.point.replay,
                r.point.inserted,
                used,
            )
            .map_err(|e| CliError::Input(format!("{path}: cannot resume from it: {e}")))?;
            eprintln!(
                "replay: resumed from {path}: {} transitions held, {} taken in, {} batches served",
                r.point.replay.len(),
                r.point.inserted,
                used
            );
            shard
        }
        None => Shard::new(cfg.replay_capacity, limiter),
    };
    let shared = Arc::new(Shared {
        shard: Mutex::new(shard),
        changed: Condvar::new(),
        full_at_us: std::sync::atomic::AtomicI64::new(0),
    });
    let channel = args.host.channel();
    {
        let shared = shared.clone();
        std::thread::spawn(move || {
            if let Err(e) = ingest(channel, shared) {
                eprintln!("error: replay shard: {e:#}");
                std::process::exit(1);
            }
        });
    }
    let service = ReplayService {
        shared,
        instance,
        batch_size: cfg.learner.batch_size,
        history: cfg.learner.model.context_len,
    };
    let rt = tokio::runtime::Runtime::new().map_err(anyhow::Error::from)?;
    rt.block_on(async move {
        grpc::watch_sigterm();
        let listener = grpc::bind(&args.listen).await?;
        let addr = listener.local_addr().map_err(anyhow::Error::from)?;
        grpc::announce(args.ready_file.as_deref(), addr)?;
        let (reporter, health) = tonic_health::server::health_reporter();
        reporter.set_serving::<ReplayServer<ReplayService>>().await;
        let served = tonic::transport::Server::builder()
            .layer(tonic::service::InterceptorLayer::new(grpc::check(token)))
            .add_service(health)
            .add_service(grpc::reflection()?)
            .add_service(
                ReplayServer::new(service)
                    .max_decoding_message_size(grpc::MAX_MESSAGE)
                    .max_encoding_message_size(grpc::MAX_MESSAGE),
            )
            .serve_with_incoming_shutdown(grpc::incoming(listener), grpc::until_terminating());
        // Asked to stop: refuse new calls, give open streams a moment.
        tokio::select! {
            r = served => r.map_err(|e| CliError::Other(anyhow::anyhow!("replay server: {e}"))),
            _ = async {
                grpc::until_terminating().await;
                tokio::time::sleep(Duration::from_secs(2)).await;
            } => Ok(()),
        }
    })
}
