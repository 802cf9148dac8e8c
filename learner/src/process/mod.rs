//! The learner process: it samples the replay shards, makes the
//! simultaneous sub-task double-DQN updates, broadcasts weights to the
//! actors over `WatchWeights`, tests greedily, reports to the coordinator
//! and uploads checkpoints; then, when the job asks for it, adapts the
//! trained model to the new tasks and map and uploads that too.
//!
//! [`run`] is the whole process; `mqmt learner` only reads its flags and
//! the job's files into a [`Config`], binds, and calls it.
//!
//! `start_feeds` (about 85 lines) connects every shard the job names or
//! the coordinator lists, and the replay resumed from a checkpoint, in
//! one place, so that the order they are joined in is read at once.

mod adapting;
mod args;
mod feeds;
mod report;
mod train;
mod weights;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ltl::{Arena, TaskSet};
use mqmt_proto::transport;
use mqmt_proto::v1::coordinator_client::CoordinatorClient;
use mqmt_proto::v1::{EndpointsRequest, SampleRequest};
use replay::Ring;
use tokio_util::sync::CancellationToken;
use tracing::Instrument;
use world::GridMap;

use self::feeds::{Feeds, Source};
use self::report::Reporter;
use crate::{Learner, Metrics, ResumePoint, Trained, save_checkpoint, save_learner};
use job::dir::TRAINED_MARK;
pub use job::roles::Outcome;
use job::{AdaptConfig, Setup, TrainConfig};
use mqmt_proto::metrics;

/// Everything a learner runs with.
pub struct Config {
    /// The job's id at the coordinator.
    pub job: String,
    /// The run of the job this learner is (0: any): told that its run is
    /// over (the job was requeued and given to another), it stops.
    pub run: u64,
    /// The coordinator.
    pub coordinator: tonic::transport::Endpoint,
    /// The bearer token of every server it calls and serves.
    pub token: Option<String>,
    /// The replay shards to sample.
    pub replay: Vec<String>,
    /// Also sample every shard the coordinator lists for the job (its
    /// rollout hosts announce theirs), joining new ones as they come.
    pub discover: bool,
    /// Fail when no shard has been connected for this long.
    pub shard_timeout: Duration,
    /// Broadcast the weights every this many updates.
    pub publish_every: u64,
    /// Where checkpoints and metrics are written (the job's `out/`).
    pub out: PathBuf,
    /// The run's settings.
    pub train: TrainConfig,
    /// The feature layout's propositions.
    pub props: Vec<String>,
    /// What the learner starts from.
    pub start: Start,
    /// The adaptation phase, when the job has one.
    pub adapt: Option<AdaptJob>,
}

/// What a learner starts from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Start {
    /// A fresh network.
    Fresh,
    /// A checkpoint written in the middle of training, which carries the
    /// optimiser, the counts, the tests and the replay.
    Resume(PathBuf),
    /// The job's trained checkpoint: only the adaptation phase is left.
    Trained(PathBuf),
}

/// The adaptation phase's world: the new map and tasks, as read.
pub struct AdaptJob {
    /// Its settings.
    pub config: AdaptConfig,
    /// The map.
    pub map: GridMap,
    /// Where the map came from (for errors).
    pub map_name: String,
    /// The tasks' formulas.
    pub arena: Arena,
    /// The tasks.
    pub tasks: TaskSet,
    /// Where the tasks came from (for errors).
    pub tasks_name: String,
}

/// Why a learner failed.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Its settings or files cannot run.
    #[error("{0}")]
    Input(String),
    /// An address or a token is wrong.
    #[error(transparent)]
    Transport(#[from] transport::Error),
    /// Training, adapting or a checkpoint failed.
    #[error(transparent)]
    Learner(#[from] crate::Error),
    /// The coordinator refused or could not be reached.
    #[error("{0}")]
    Coordinator(String),
    /// The replay shards failed the learner: they closed their streams,
    /// went silent, or sent what cannot be transitions of this map.
    #[error("{0}")]
    Shards(String),
    /// A file of the learner's could not be written or read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: std::path::PathBuf,
        /// What failed.
        source: std::io::Error,
    },
    /// The server of the weights failed.
    #[error("learner server: {0}")]
    Serve(#[from] tonic::transport::Error),
}

impl From<job::checkpoint::HeaderError> for Error {
    fn from(e: job::checkpoint::HeaderError) -> Self {
        Error::Learner(e.into())
    }
}

impl From<candle_core::Error> for Error {
    fn from(e: candle_core::Error) -> Self {
        Error::Learner(e.into())
    }
}

impl From<crate::WriteError> for Error {
    fn from(e: crate::WriteError) -> Self {
        Error::Learner(e.into())
    }
}

impl Error {
    /// A failure of the file at `path`.
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Error {
        Error::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// How the training loop ended early.
pub(crate) enum Stop {
    /// See [`Outcome::Cancelled`].
    Cancelled,
    /// See [`Outcome::Terminated`].
    Terminated,
    /// A failure.
    Failed(Error),
}

impl<E: Into<Error>> From<E> for Stop {
    fn from(e: E) -> Self {
        Stop::Failed(e.into())
    }
}

/// Runs a learner on `setup` until it is done, the job is cancelled, or
/// `shutdown` (then it checkpoints and leaves), serving `WatchWeights` on
/// `listener`. Call it from a thread that has entered a multi-threaded
/// tokio runtime (it blocks on the runtime between updates).
pub fn run(
    cfg: Config,
    setup: Setup,
    listener: tokio::net::TcpListener,
    shutdown: CancellationToken,
) -> Result<Outcome, Error> {
    let rt = tokio::runtime::Handle::current();
    // The weights are served, and the shards sampled, until this learner
    // returns.
    let serving = CancellationToken::new();
    let _stop_serving = serving.clone().drop_guard();
    let mut weights = serve_weights(&cfg, &rt, listener, &serving);
    let coordinator = transport::authed(cfg.coordinator.connect_lazy(), cfg.token.as_deref())?;
    let mut reporter = Reporter {
        rt: rt.clone(),
        client: CoordinatorClient::new(coordinator),
        job: cfg.job.clone(),
        out: cfg.out.clone(),
        logs: Default::default(),
    };
    std::fs::create_dir_all(&cfg.out).map_err(|e| Error::io(&cfg.out, e))?;
    let resume = match &cfg.start {
        Start::Trained(ck) => {
            let trained = crate::load_checkpoint(ck)?;
            if trained.training_steps < cfg.train.steps {
                return Err(Error::Input(format!(
                    "{}: trained for {} of the job's {} steps, and cannot be resumed from",
                    ck.display(),
                    trained.training_steps,
                    cfg.train.steps
                )));
            }
            weights.end();
            reporter.notice("training was over: going on with the adaptation phase")?;
            let Some(job) = cfg.adapt else {
                return Ok(Outcome::Done);
            };
            return outcome(adapting::adapt_phase(ck, &cfg.out, job, &mut reporter));
        }
        Start::Resume(path) => Some(crate::load_resume(path)?),
        Start::Fresh => None,
    };
    let feeds = start_feeds(
        &cfg,
        &rt,
        &reporter,
        resume.as_ref().map(|r| &r.point),
        &serving,
    )?;
    let mut learner = Learner::new(setup.dims(), cfg.train.learner.clone(), cfg.train.seed)?;
    let resumed = match (resume, &cfg.start) {
        (Some(r), Start::Resume(path)) => {
            Some(resume_learner(&mut learner, r, path, &mut reporter)?)
        }
        _ => None,
    };
    let (feeds, batches) = feeds;
    let mut source = Source {
        rt: &rt,
        feeds: &feeds,
        batches,
        shard_timeout: cfg.shard_timeout.max(Duration::from_secs(1)),
    };
    let trained = train_and_upload(
        &cfg,
        &setup,
        (learner, resumed),
        &mut source,
        &mut weights,
        &mut reporter,
        &shutdown,
    );
    outcome(trained.and_then(|ck| match cfg.adapt {
        None => Ok(()),
        Some(job) => adapting::adapt_phase(&ck, &cfg.out, job, &mut reporter),
    }))
}

/// Serves `WatchWeights` on `listener` until `serving` is cancelled: the
/// broadcast the training loop publishes each version through.
fn serve_weights(
    cfg: &Config,
    rt: &tokio::runtime::Handle,
    listener: tokio::net::TcpListener,
    serving: &CancellationToken,
) -> train::Broadcast {
    let (wtx, wrx) = tokio::sync::watch::channel(None);
    let ended = Arc::new(AtomicBool::new(false));
    let weights = train::Broadcast::new(wtx, cfg.publish_every, ended.clone());
    rt.spawn(
        {
            let (token, serving) = (cfg.token.clone(), serving.clone());
            async move {
                if let Err(e) = weights::serve(listener, token, (wrx, ended), serving).await {
                    tracing::error!("{e}");
                }
            }
        }
        .in_current_span(),
    );
    weights
}

/// Puts the checkpoint `r` (read from `path`) back into `learner`, and
/// tells the job's events; returns where the run stood.
fn resume_learner(
    learner: &mut Learner,
    r: crate::Resume,
    path: &Path,
    reporter: &mut Reporter,
) -> Result<ResumePoint, Error> {
    learner
        .resume(&r.tensors, &r.meta)
        .map_err(|e| crate::Error::checkpoint(path, format!("cannot resume from it: {e}")))?;
    let line = format!(
        "resumed from the checkpoint at {} env steps and {} updates",
        r.point.inserted, r.updates
    );
    tracing::info!("{line}");
    reporter.notice(line)?;
    Ok(r.point)
}

/// A phase's end as an outcome (its failure is an error).
fn outcome(r: Result<(), Stop>) -> Result<Outcome, Error> {
    match r {
        Ok(()) => Ok(Outcome::Done),
        Err(Stop::Cancelled) => Ok(Outcome::Cancelled),
        Err(Stop::Terminated) => Ok(Outcome::Terminated),
        Err(Stop::Failed(e)) => Err(e),
    }
}

/// Starts sampling the shards: those given, and with `discover` those the
/// coordinator lists for the job as they come.
fn start_feeds(
    cfg: &Config,
    rt: &tokio::runtime::Handle,
    reporter: &Reporter,
    resumed: Option<&ResumePoint>,
    stop: &CancellationToken,
) -> Result<
    (
        Arc<Feeds>,
        tokio::sync::mpsc::Receiver<mqmt_proto::v1::SampleBatch>,
    ),
    Error,
> {
    // Every shard streams batches into one queue.
    let (btx, brx) = tokio::sync::mpsc::channel(4);
    let feeds = Arc::new(Feeds {
        list: Mutex::new(Vec::new()),
        tx: btx,
        request: SampleRequest {
            batch_size: cfg.train.learner.batch_size as u32,
            history: cfg.train.learner.model.context_len as u32,
            seed: cfg.train.seed,
            newest: 0,
            taken: Vec::new(),
        },
        token: cfg.token.clone(),
        last_connected: Mutex::new(Instant::now()),
        finished: AtomicBool::new(false),
        history: resumed.map_or_else(BTreeMap::new, |p| {
            p.shards
                .iter()
                .map(|s| (s.instance, (s.inserted, s.taken)))
                .collect()
        }),
        counts: Mutex::new(BTreeMap::new()),
        stop: stop.clone(),
    });
    let _entered = rt.enter();
    for address in &cfg.replay {
        feeds.join(address)?;
    }
    if cfg.discover {
        // The shards the job's rollout hosts announce, as they come.
        let (feeds, mut client) = (feeds.clone(), reporter.client.clone());
        let (job, run) = (cfg.job.clone(), cfg.run);
        let stop = stop.clone();
        let discover = async move {
            loop {
                let asked = client
                    .endpoints(EndpointsRequest {
                        job_id: job.clone(),
                        worker_id: String::new(),
                        run,
                    })
                    .await;
                if let Ok(e) = asked {
                    let e = e.into_inner();
                    if e.finished {
                        feeds.finished.store(true, Ordering::SeqCst);
                        return;
                    }
                    for address in e.shards {
                        if let Err(e) = feeds.join(&address) {
                            tracing::warn!("shard {address}: {e}");
                        }
                    }
                }
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        };
        rt.spawn(
            async move {
                tokio::select! {
                    () = discover => {}
                    () = stop.cancelled() => {}
                }
            }
            .in_current_span(),
        );
    } else if feeds.feeds().is_empty() {
        return Err(Error::Input(
            "--replay names no shard (or give --discover)".into(),
        ));
    }
    Ok((feeds, brx))
}

/// The newest `keep` of a replay's transitions (the D_meta sample a
/// checkpoint keeps).
fn newest(replay: &replay::Snapshot, keep: usize) -> Result<replay::Snapshot, Error> {
    Ok(if replay.len() > keep {
        Ring::from_snapshot(replay, |_| true)
            .map_err(|e| Error::Shards(format!("the replay shard's replay: {e}")))?
            .snapshot(keep)
    } else {
        replay.clone()
    })
}

/// Trains, then writes and uploads the trained checkpoint; returns its
/// path.
fn train_and_upload(
    cfg: &Config,
    setup: &Setup,
    (mut learner, resumed): (Learner, Option<ResumePoint>),
    source: &mut Source<'_>,
    weights: &mut train::Broadcast,
    reporter: &mut Reporter,
    shutdown: &CancellationToken,
) -> Result<PathBuf, Stop> {
    let (train, out) = (&cfg.train, &cfg.out);
    let feeds = source.feeds.clone();
    let rt = source.rt.clone();
    let mut checkpoint = |l: &Learner, r: &mut Reporter, metrics: &[Metrics]| {
        partial_checkpoint(cfg, setup, (&feeds, &rt), l, r, metrics)
    };
    let metrics = train::Training {
        setup,
        cfg: train,
        source,
        reporter,
        checkpoint: &mut checkpoint,
        weights,
        shutdown,
    }
    .run(&mut learner, resumed)?;
    // Training is over (the actors' weight streams ended with the last
    // transition, or end now).
    weights.end();
    report_sampling(&feeds, reporter)?;
    let replay = feeds.newest(&rt, train.checkpoint_replay)?.0;
    let trained = Trained {
        learner,
        metrics,
        replay: newest(&replay, train.checkpoint_replay)?,
    };
    let ck = out.join("train.safetensors");
    // `train-metrics.csv` is complete: every test went through the
    // reporter's log.
    save_checkpoint(&ck, setup, train, &cfg.props, train.steps, &trained)?;
    reporter.upload(&ck, "train", train.steps)?;
    // What a learner started again after this goes on from.
    let mark = out.join(TRAINED_MARK);
    std::fs::write(&mark, b"").map_err(|e| Error::io(&mark, e))?;
    Ok(ck)
}

/// A checkpoint in the middle of training, uploaded: it carries the whole
/// replay (cells), so that a job whose learner or shard dies goes on from
/// it.
fn partial_checkpoint(
    cfg: &Config,
    setup: &Setup,
    (feeds, rt): (&Feeds, &tokio::runtime::Handle),
    l: &Learner,
    r: &mut Reporter,
    metrics: &[Metrics],
) -> Result<(), Error> {
    let (train, out) = (&cfg.train, &cfg.out);
    let path = out.join("train-partial.safetensors");
    let keep = train
        .replay_capacity
        .min(crate::checkpoint::MAX_RESUME_REPLAY);
    // No shard to take the replay from (one just died, and its
    // worker is tearing the job down, or a network hiccup between
    // hosts): no checkpoint this time, rather than a learner that
    // fails for its shard's sake.
    let (cells, inserted, instance) = match feeds.newest(rt, keep) {
        Ok(newest) => newest,
        Err(e) => {
            tracing::warn!("no checkpoint at {} updates: {e:#}", l.updates());
            return Ok(());
        }
    };
    // What this learner has of every shard: in a job of several
    // hosts, the count of the runs that one replay is not from.
    let point = ResumePoint {
        inserted: inserted.max(feeds.total()),
        replay: cells,
        instance,
        shards: feeds.records(),
        metrics: metrics.to_vec(),
    };
    let sample = newest(&point.replay, train.checkpoint_replay)?;
    save_learner(
        &path,
        setup,
        train,
        &cfg.props,
        point.inserted,
        l,
        &sample,
        Some(&point),
    )?;
    r.upload(&path, "train", point.inserted)
}

/// Tells the job's events what the learner sampled of each shard.
fn report_sampling(feeds: &Feeds, reporter: &mut Reporter) -> Result<(), Error> {
    for feed in feeds.feeds() {
        let (batches, bytes) = (
            feed.batches.load(Ordering::SeqCst),
            feed.bytes.load(Ordering::SeqCst),
        );
        reporter.notice(format!(
            "sampled {batches} batches from the replay shard at {} ({} transitions in; {:.1} KB a batch on the wire)",
            feed.address,
            feed.total(),
            bytes as f64 / 1e3 / batches.max(1) as f64
        ))?;
    }
    Ok(())
}

/// What the learner process counts for Prometheus (`mqmt_learner_*`).
pub(crate) struct Counters {
    pub(crate) updates: metrics::Counter,
    pub(crate) batches: metrics::Counter,
    pub(crate) waited: metrics::SecondsCounter,
    pub(crate) published: metrics::Counter,
    pub(crate) broadcast: metrics::Histogram,
    pub(crate) env_steps: metrics::FGauge,
    pub(crate) score: metrics::GaugeFamily,
    pub(crate) loss: metrics::FGauge,
}

/// The learner's series, registered on first use.
pub(crate) fn counters() -> &'static Counters {
    static C: std::sync::OnceLock<Counters> = std::sync::OnceLock::new();
    C.get_or_init(|| Counters {
        updates: metrics::counter("mqmt_learner_updates", "Gradient updates made."),
        batches: metrics::counter(
            "mqmt_learner_batches",
            "Sampled batches taken from the replay shards.",
        ),
        waited: metrics::seconds_counter(
            "mqmt_learner_batch_wait_seconds",
            "Seconds the learner waited for a sampled batch.",
        ),
        published: metrics::counter(
            "mqmt_learner_weight_versions",
            "Weight versions published to the actors.",
        ),
        broadcast: metrics::seconds_histogram(
            "mqmt_learner_broadcast_seconds",
            "From a weight version's publication to its last chunk queued on an actor's stream.",
        ),
        env_steps: metrics::gauge(
            "mqmt_learner_env_steps",
            "Environment steps the replay shards have taken in, as the learner knows.",
        ),
        score: metrics::gauge_family(
            "mqmt_learner_mean_normalized",
            "The newest greedy test's mean normalised reward, by phase.",
        ),
        loss: metrics::gauge(
            "mqmt_learner_loss",
            "The mean TD loss since the previous test.",
        ),
    })
}
