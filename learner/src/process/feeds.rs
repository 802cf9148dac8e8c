//! The replay shards the learner samples: one `Sample` stream per shard,
//! opened again whenever it breaks, all feeding one queue; and what the
//! learner has taken from each run of each shard.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mqmt_proto::transport::{self, Authed};
use mqmt_proto::v1::replay_client::ReplayClient;
use mqmt_proto::v1::{ReplayStatsRequest, SampleBatch, SampleRequest, ShardCount, ShardProgress};
use replay::Snapshot;
use tokio_stream::StreamExt;
use tokio_util::sync::CancellationToken;
use tracing::Instrument;

use super::Error;
use crate::ShardRecord;
use job::Setup;

/// The HTTP/2 receive window of the learner's `Sample` streams, bytes.
const SAMPLE_WINDOW: u32 = 64 * 1024;

/// A sampled batch as the transitions and links it carries, and the
/// sampled rows, checked against the map: the update lays it out as it
/// is, looking the cells' features up in the world.
pub(crate) fn rebuild(setup: &Setup, b: &SampleBatch) -> Result<(Snapshot, Vec<usize>), Error> {
    let (snap, rows) = replay::codec::from_batch(b).map_err(|e| Error::Shards(e.to_string()))?;
    let cells = (setup.map.width() * setup.map.height()).min(setup.features().cells());
    let labels = setup.world.subtasks().alphabet().len();
    if snap
        .items
        .iter()
        .any(|t| t.cell as usize >= cells || t.next_cell as usize >= cells)
    {
        return Err(Error::Shards(
            "a sampled batch names a cell off the map".into(),
        ));
    }
    if snap.items.iter().any(|t| t.next_label as usize >= labels) {
        return Err(Error::Shards(
            "a sampled batch names a label the map does not have".into(),
        ));
    }
    Ok((snap, rows))
}

/// What the learner knows of one replay shard.
pub(crate) struct Feed {
    pub(crate) address: String,
    pub(crate) client: ReplayClient<Authed>,
    /// Transitions taken in, by each run of the shard (a restarted shard
    /// counts from 0 again).
    pub(crate) inserted: Mutex<BTreeMap<u64, u64>>,
    pub(crate) batches: AtomicU64,
    /// Bytes of the batches, as encoded on the wire.
    pub(crate) bytes: AtomicU64,
    pub(crate) connected: AtomicBool,
}

impl Feed {
    pub(crate) fn saw(&self, instance: u64, inserted: u64) {
        let mut m = self.inserted.lock().unwrap_or_else(|p| p.into_inner());
        let e = m.entry(instance).or_insert(0);
        *e = (*e).max(inserted);
    }

    pub(crate) fn total(&self) -> u64 {
        let m = self.inserted.lock().unwrap_or_else(|p| p.into_inner());
        m.values().sum()
    }
}

/// The shards the learner samples, streaming into one queue.
pub(crate) struct Feeds {
    pub(crate) list: Mutex<Vec<Arc<Feed>>>,
    pub(crate) tx: tokio::sync::mpsc::Sender<SampleBatch>,
    pub(crate) request: SampleRequest,
    pub(crate) token: Option<String>,
    /// When some shard was last connected.
    pub(crate) last_connected: Mutex<Instant>,
    /// The coordinator says this run of the job is over.
    pub(crate) finished: AtomicBool,
    /// Per run of a shard: what a checkpoint this learner went on from
    /// had of it (inserted, used); runs gone since still count.
    pub(crate) history: BTreeMap<u64, (u64, u64)>,
    /// Per run of a shard: batches received from it (what a reconnecting
    /// stream tells the shard it has, so that batches lost in flight are
    /// served again) and batches used in updates.
    pub(crate) counts: Mutex<BTreeMap<u64, (u64, u64)>>,
    /// Cancelled when the learner returns: every stream stops.
    pub(crate) stop: CancellationToken,
}

impl Feeds {
    pub(crate) fn feeds(&self) -> Vec<Arc<Feed>> {
        self.list.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Starts sampling `address` unless it already is. The stream is
    /// opened again whenever it breaks (a shard restarted on the same
    /// address, a network hiccup), for as long as the learner runs.
    pub(crate) fn join(self: &Arc<Self>, address: &str) -> Result<(), transport::Error> {
        let address = address.trim().to_string();
        if address.is_empty() || self.feeds().iter().any(|f| f.address == address) {
            return Ok(());
        }
        // A small receive window: the shard's limiter counts a batch as
        // taken when it is sent, so what HTTP/2 lets it send ahead is
        // how far the actors may run ahead of the updates. At gRPC's
        // defaults that was hundreds of batches; 64 KB is some 18 of the
        // default config's 3.6 KB.
        let endpoint = transport::endpoint(&address, None)?
            .initial_stream_window_size(SAMPLE_WINDOW)
            .initial_connection_window_size(4 * SAMPLE_WINDOW);
        let client = ReplayClient::new(transport::authed(
            endpoint.connect_lazy(),
            self.token.as_deref(),
        )?)
        .max_decoding_message_size(transport::MAX_MESSAGE);
        let index = {
            let mut list = self.list.lock().unwrap_or_else(|p| p.into_inner());
            list.push(Arc::new(Feed {
                address: address.clone(),
                client,
                inserted: Mutex::new(BTreeMap::new()),
                batches: AtomicU64::new(0),
                bytes: AtomicU64::new(0),
                connected: AtomicBool::new(false),
            }));
            list.len() - 1
        };
        let feed = self.feeds()[index].clone();
        let feeds = self.clone();
        tracing::info!("sampling the replay shard at {address}");
        let stop = self.stop.clone();
        let sample = async move {
            let mut attempt = 0u64;
            loop {
                attempt += 1;
                let req = SampleRequest {
                    seed: feeds.request.seed
                        ^ (index as u64 + 1).wrapping_mul(0x9E37_79B9)
                        ^ (attempt - 1).wrapping_mul(0x85EB_CA6B),
                    taken: feeds.received(),
                    ..feeds.request.clone()
                };
                let mut client = feed.client.clone();
                if let Ok(stream) = client.sample(req).await {
                    let mut stream = stream.into_inner();
                    feed.connected.store(true, Ordering::SeqCst);
                    while let Some(Ok(b)) = stream.next().await {
                        *feeds
                            .last_connected
                            .lock()
                            .unwrap_or_else(|p| p.into_inner()) = Instant::now();
                        feed.saw(b.instance, b.inserted);
                        feeds.count(b.instance, 1, 0);
                        feed.batches.fetch_add(1, Ordering::SeqCst);
                        feed.bytes
                            .fetch_add(prost::Message::encoded_len(&b) as u64, Ordering::SeqCst);
                        if feeds.tx.send(b).await.is_err() {
                            return;
                        }
                    }
                    feed.connected.store(false, Ordering::SeqCst);
                    tracing::warn!("lost the replay shard at {}", feed.address);
                }
                tokio::time::sleep(Duration::from_millis(500)).await;
            }
        };
        tokio::spawn(
            async move {
                tokio::select! {
                    () = sample => {}
                    () = stop.cancelled() => {}
                }
            }
            .in_current_span(),
        );
        Ok(())
    }

    /// The newest `newest` transitions (cells) of the first shard that
    /// answers, what it had taken in, and its run.
    pub(crate) fn newest(
        &self,
        rt: &tokio::runtime::Handle,
        newest: usize,
    ) -> Result<(replay::Snapshot, u64, u64), Error> {
        let newest = newest as u32;
        let mut last = "no replay shard to take the D_meta sample from".to_string();
        let mut got = None;
        let mut order = self.feeds();
        order.sort_by_key(|f| !f.connected.load(Ordering::SeqCst));
        for feed in order {
            let mut shard = feed.client.clone();
            let asked = rt.block_on(async move {
                let mut s = shard
                    .sample(SampleRequest {
                        newest,
                        ..SampleRequest::default()
                    })
                    .await?
                    .into_inner();
                s.message().await
            });
            match asked {
                Ok(Some(b)) => {
                    got = Some(b);
                    break;
                }
                Ok(None) => last = "the replay shard sent no sample".to_string(),
                Err(s) => last = format!("replay shard: {}", s.message()),
            }
        }
        let batch = got.ok_or(Error::Shards(last))?;
        let (snap, _) =
            replay::codec::from_batch(&batch).map_err(|e| Error::Shards(e.to_string()))?;
        Ok((snap, batch.inserted, batch.instance))
    }

    /// Transitions every shard has taken in, asking the connected ones.
    pub(crate) async fn inserted(&self) -> u64 {
        let mut asks = tokio::task::JoinSet::new();
        for feed in self.feeds() {
            if !feed.connected.load(Ordering::SeqCst) {
                continue;
            }
            asks.spawn(async move {
                let mut client = feed.client.clone();
                let asked = tokio::time::timeout(
                    Duration::from_secs(1),
                    client.stats(ReplayStatsRequest {}),
                )
                .await;
                if let Ok(Ok(s)) = asked {
                    let s = s.into_inner();
                    feed.saw(s.instance, s.inserted);
                    true
                } else {
                    false
                }
            });
        }
        while let Some(answered) = asks.join_next().await {
            if answered.unwrap_or(false) {
                *self
                    .last_connected
                    .lock()
                    .unwrap_or_else(|p| p.into_inner()) = Instant::now();
            }
        }
        self.total()
    }

    /// Transitions every run of every shard has taken in (with the runs a
    /// checkpoint this learner went on from knew of).
    pub(crate) fn total(&self) -> u64 {
        self.inserted_by_run().values().sum()
    }

    pub(crate) fn inserted_by_run(&self) -> BTreeMap<u64, u64> {
        let mut all: BTreeMap<u64, u64> = self.history.iter().map(|(&i, &(n, _))| (i, n)).collect();
        for feed in self.feeds() {
            let m = feed.inserted.lock().unwrap_or_else(|p| p.into_inner());
            for (&i, &n) in m.iter() {
                let e = all.entry(i).or_insert(0);
                *e = (*e).max(n);
            }
        }
        all
    }

    /// Counts `received` and `used` more batches of shard run `instance`.
    pub(crate) fn count(&self, instance: u64, received: u64, used: u64) {
        let mut c = self.counts.lock().unwrap_or_else(|p| p.into_inner());
        let e = c.entry(instance).or_insert_with(|| {
            let (_, had) = self.history.get(&instance).copied().unwrap_or_default();
            (had, had)
        });
        e.0 += received;
        e.1 += used;
    }

    /// Batches received per run of a shard, for a `SampleRequest`.
    pub(crate) fn received(&self) -> Vec<ShardCount> {
        let c = self.counts.lock().unwrap_or_else(|p| p.into_inner());
        let mut all: BTreeMap<u64, u64> = self.history.iter().map(|(&i, &(_, u))| (i, u)).collect();
        for (&i, &(received, _)) in c.iter() {
            all.insert(i, received);
        }
        all.into_iter()
            .map(|(instance, count)| ShardCount { instance, count })
            .collect()
    }

    /// What a checkpoint keeps of every run of every shard.
    pub(crate) fn records(&self) -> Vec<ShardRecord> {
        let c = self.counts.lock().unwrap_or_else(|p| p.into_inner());
        self.inserted_by_run()
            .into_iter()
            .map(|(instance, inserted)| ShardRecord {
                instance,
                inserted,
                taken: c.get(&instance).map_or_else(
                    || self.history.get(&instance).map_or(0, |h| h.1),
                    |&(_, used)| used,
                ),
            })
            .collect()
    }

    /// Whether every shard connected has served all the batches it will
    /// (the run's transitions are in): none has more to give.
    pub(crate) async fn exhausted(&self) -> bool {
        let mut any = false;
        for feed in self.feeds() {
            if !feed.connected.load(Ordering::SeqCst) {
                continue;
            }
            let mut client = feed.client.clone();
            let asked =
                tokio::time::timeout(Duration::from_secs(1), client.stats(ReplayStatsRequest {}))
                    .await;
            match asked {
                Ok(Ok(s)) if s.get_ref().sampled_batches >= s.get_ref().due => any = true,
                _ => return false,
            }
        }
        any
    }

    pub(crate) fn progress(&self) -> Vec<ShardProgress> {
        self.feeds()
            .iter()
            .map(|f| ShardProgress {
                address: f.address.clone(),
                inserted: f.total(),
                batches: f.batches.load(Ordering::SeqCst),
                connected: f.connected.load(Ordering::SeqCst),
            })
            .collect()
    }

    pub(crate) fn idle_for(&self) -> Duration {
        self.last_connected
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .elapsed()
    }
}

/// Where the training loop gets its batches and the shards' counts.
pub(crate) struct Source<'a> {
    pub(crate) rt: &'a tokio::runtime::Handle,
    pub(crate) feeds: &'a Arc<Feeds>,
    pub(crate) batches: tokio::sync::mpsc::Receiver<SampleBatch>,
    pub(crate) shard_timeout: Duration,
}

impl Source<'_> {
    /// The next batch, waiting for one; fails when no shard has been
    /// reachable for the timeout, or when asked to stop.
    pub(crate) fn next(&mut self) -> Result<Option<SampleBatch>, Error> {
        let (rt, batches) = (self.rt, &mut self.batches);
        let got = rt.block_on(async {
            tokio::time::timeout(Duration::from_millis(500), batches.recv()).await
        });
        match got {
            Ok(Some(b)) => Ok(Some(b)),
            Ok(None) => Err(Error::Shards(
                "the replay shards closed their streams".into(),
            )),
            Err(_) if self.feeds.idle_for() > self.shard_timeout => Err(Error::Shards(format!(
                "no replay shard reachable for {} s",
                self.shard_timeout.as_secs()
            ))),
            Err(_) => Ok(None),
        }
    }

    pub(crate) fn try_next(&mut self) -> Option<SampleBatch> {
        self.batches.try_recv().ok()
    }

    pub(crate) fn inserted(&self) -> u64 {
        self.rt.block_on(self.feeds.inserted())
    }
}
