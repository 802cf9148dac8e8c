//! The learner's training loop: a batch from the shards, an update, the
//! weights published every so often, greedy tests where the in-process
//! runner tests, and checkpoints.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use mqmt_proto::transport;
use mqmt_proto::v1::{Progress, SampleBatch, report_request};
use replay::shard::Limiter;
use tokio_util::sync::CancellationToken;

use super::Stop;
use super::feeds::{Source, rebuild};
use super::report::Reporter;
use super::weights::{Published, WeightsTx};
use crate::{Learner, Metrics, ResumePoint, evaluate};
use job::{Setup, TrainConfig};

/// The step of the greedy test after the one at `step`: every `every`
/// steps and at the run's last, `total` (0: none is left). Where the
/// in-process runner tests.
pub(crate) fn next_test(step: u64, every: u64, total: u64) -> u64 {
    if step >= total {
        0
    } else {
        (step + every).min(total)
    }
}

/// Writes and uploads a checkpoint in the middle of training: the learner
/// and the tests so far (the shard says what it has taken in).
pub(crate) type Checkpointer<'a> =
    dyn FnMut(&Learner, &mut Reporter, &[Metrics]) -> Result<(), super::Error> + 'a;

/// The weights as the actors get them: a new version every `every`
/// updates while they act.
pub(crate) struct Broadcast {
    /// `None` once the actors are done.
    pub(crate) tx: Option<WeightsTx>,
    /// Set by [`Broadcast::end`]: the streams end cleanly, not as a
    /// learner that stopped early.
    ended: Arc<AtomicBool>,
    /// Updates between versions.
    pub(crate) every: u64,
    version: u64,
    bytes: usize,
}

impl Broadcast {
    /// Broadcasts through `tx` every `every` updates; `ended` tells the
    /// streams that training is over.
    pub(crate) fn new(tx: WeightsTx, every: u64, ended: Arc<AtomicBool>) -> Broadcast {
        Broadcast {
            tx: Some(tx),
            ended,
            every: every.max(1),
            version: 0,
            bytes: 0,
        }
    }

    /// Publishes `learner`'s weights as the next version.
    fn publish(&mut self, learner: &Learner) -> candle_core::Result<()> {
        let Some(tx) = &self.tx else {
            return Ok(());
        };
        self.version += 1;
        super::counters().published.inc();
        let bytes = learner.weights_bytes()?;
        self.bytes = bytes.len();
        tx.send_replace(Some(Arc::new(Published {
            version: self.version,
            updates: learner.updates(),
            at_us: transport::now_us(),
            bytes,
        })));
        Ok(())
    }

    /// Ends the actors' weight streams: training is over, they stop
    /// acting.
    pub(crate) fn end(&mut self) {
        self.ended.store(true, Ordering::SeqCst);
        self.tx.take();
    }
}

/// What the loop reads and whom it tells.
pub(crate) struct Training<'a, 's, 'c> {
    pub(crate) setup: &'a Setup,
    pub(crate) cfg: &'a TrainConfig,
    pub(crate) source: &'a mut Source<'s>,
    pub(crate) reporter: &'a mut Reporter,
    pub(crate) checkpoint: &'a mut Checkpointer<'c>,
    pub(crate) weights: &'a mut Broadcast,
    pub(crate) shutdown: &'a CancellationToken,
}

/// Where a run stands: its counts, its tests, and its clocks.
struct Run {
    metrics: Vec<Metrics>,
    /// Transitions every shard has taken in.
    inserted: u64,
    /// The step of the next greedy test (0: none left).
    next_eval: u64,
    /// The updates of the run; fewer when the shards end up with no more
    /// to serve (shards restarted in a job of several hosts warm up
    /// again).
    due: u64,
    idle_since: Option<Instant>,
    loss_sum: f64,
    loss_n: u64,
    start: Instant,
    clock: Instant,
    updates_at_clock: u64,
    steps_at_clock: u64,
    last_report: Instant,
    /// When learning started: seconds and transitions.
    warm: Option<(f64, u64)>,
    /// Time in greedy tests after learning started, which make no updates.
    eval_secs: f64,
}

impl Run {
    /// The mean loss since the last test, and a fresh sum.
    fn take_loss(&mut self) -> f64 {
        let loss = if self.loss_n > 0 {
            self.loss_sum / self.loss_n as f64
        } else {
            f64::NAN
        };
        (self.loss_sum, self.loss_n) = (0.0, 0);
        loss
    }
}

impl Training<'_, '_, '_> {
    /// Trains `learner` to the run's end (or from a checkpoint's point, to
    /// it); returns the greedy tests.
    pub(crate) fn run(
        &mut self,
        learner: &mut Learner,
        resumed: Option<ResumePoint>,
    ) -> Result<Vec<Metrics>, Stop> {
        let limiter = self.cfg.schedule();
        let tables = crate::Tables::of(self.setup);
        self.weights.publish(learner)?;
        let mut run = self.begin(learner, resumed, &limiter)?;
        loop {
            if run.warm.is_none() && run.inserted >= self.cfg.learning_starts {
                run.warm = Some((run.start.elapsed().as_secs_f64(), run.inserted));
                run.eval_secs = 0.0;
            }
            if learner.updates() >= run.due && run.inserted >= self.cfg.steps && run.next_eval == 0
            {
                break;
            }
            if self.source.feeds.finished.load(Ordering::SeqCst) {
                // Requeued and given to another learner: stop, quietly.
                return Err(Stop::Cancelled);
            }
            if self.shutdown.is_cancelled() {
                // Drain: what has been learned goes to the coordinator.
                (self.checkpoint)(learner, self.reporter, &run.metrics)?;
                return Err(Stop::Terminated);
            }
            if let Some(batch) = self.next_batch(learner, &mut run, &limiter)? {
                self.source.feeds.count(batch.instance, 0, 1);
                super::counters().batches.inc();
                run.inserted = run.inserted.max(self.source.feeds.total());
                if run.inserted >= self.cfg.steps {
                    // Every transition of the run is in: the actors' weight
                    // streams end, so that they stop now rather than step
                    // environments for full shards, on the same cores,
                    // while the last updates are made.
                    self.weights.end();
                }
                let (sample, rows) = rebuild(self.setup, &batch)?;
                let b = learner.batch_for_step(&sample, &rows, &tables);
                run.loss_sum += learner.step(&b)? as f64;
                run.loss_n += 1;
                super::counters().updates.inc();
                if learner.updates() % self.weights.every == 0 {
                    self.weights.publish(learner)?;
                }
                let every = self.cfg.checkpoint_every;
                if every > 0 && learner.updates() % every == 0 && learner.updates() < run.due {
                    (self.checkpoint)(learner, self.reporter, &run.metrics)?;
                }
            }
            if run.next_eval > 0
                && run.inserted >= run.next_eval
                && learner.updates() >= limiter.due(run.next_eval).min(run.due)
            {
                self.test(learner, &mut run)?;
            } else if run.last_report.elapsed() > Duration::from_secs(1) {
                self.progress(learner, &mut run)?;
            }
        }
        self.closing_line(learner, &run);
        Ok(run.metrics)
    }

    /// The run's starting point: a checkpoint's tests and counts, or a
    /// zero-shot test of the fresh network.
    fn begin(
        &mut self,
        learner: &Learner,
        resumed: Option<ResumePoint>,
        limiter: &Limiter,
    ) -> Result<Run, Stop> {
        let cfg = self.cfg;
        let after = |step: u64| next_test(step, cfg.eval_every, cfg.steps);
        let (metrics, inserted, next_eval) = match resumed {
            // Going on from a checkpoint: its tests are this run's so far.
            Some(p) if !p.metrics.is_empty() => {
                self.reporter.resumed("train", &p.metrics);
                let next = after(p.metrics.last().map_or(0, |m| m.step));
                (p.metrics, p.inserted, next)
            }
            _ => {
                let first = Metrics::before_any_step(self.setup, learner, cfg)?;
                if self.reporter.evaluated("train", &first)? {
                    return Err(Stop::Cancelled);
                }
                (vec![first], 0u64, after(0))
            }
        };
        let now = Instant::now();
        Ok(Run {
            metrics,
            inserted,
            next_eval,
            due: limiter.due(cfg.steps),
            idle_since: None,
            loss_sum: 0.0,
            loss_n: 0,
            start: now,
            clock: now,
            updates_at_clock: 0,
            steps_at_clock: 0,
            last_report: now,
            warm: None,
            eval_secs: 0.0,
        })
    }

    /// The next batch when one is due, waiting for it; when none is
    /// (before learning starts, or after the last update), the shards'
    /// counts. Ends the run early when every transition is in and no
    /// shard has another batch.
    fn next_batch(
        &mut self,
        learner: &Learner,
        run: &mut Run,
        limiter: &Limiter,
    ) -> Result<Option<SampleBatch>, Stop> {
        if let Some(b) = self.source.try_next() {
            return Ok(Some(b));
        }
        if learner.updates() >= limiter.due(run.inserted.max(1)) {
            run.inserted = run.inserted.max(self.source.inserted());
            if learner.updates() >= limiter.due(run.inserted) {
                std::thread::sleep(Duration::from_millis(5));
            }
            return Ok(None);
        }
        let waited = Instant::now();
        let got = self.source.next()?;
        super::counters()
            .waited
            .inc_by(waited.elapsed().as_secs_f64());
        if got.is_some() || run.inserted < self.cfg.steps {
            run.idle_since = None;
        } else if run.idle_since.get_or_insert_with(Instant::now).elapsed() > Duration::from_secs(2)
            && self.source.rt.block_on(self.source.feeds.exhausted())
        {
            self.reporter.notice(format!(
                "the replay shards have no more batches to serve: ending training after {} of the {} updates planned",
                learner.updates(),
                run.due
            ))?;
            run.due = learner.updates();
        }
        Ok(got)
    }

    /// The greedy test at the run's next test step, reported with the
    /// progress since the last.
    fn test(&mut self, learner: &Learner, run: &mut Run) -> Result<(), Stop> {
        super::counters().env_steps.set(run.inserted as f64);
        let step = run.next_eval;
        run.next_eval = next_test(step, self.cfg.eval_every, self.cfg.steps);
        let secs = run.clock.elapsed().as_secs_f64().max(1e-9);
        let t = Instant::now();
        let eval = evaluate(self.setup, learner, self.cfg.eval_max_steps)?;
        run.eval_secs += t.elapsed().as_secs_f64();
        let m = Metrics {
            step,
            epsilon: self.cfg.epsilon(step),
            loss: run.take_loss(),
            updates: learner.updates(),
            updates_per_sec: (learner.updates() - run.updates_at_clock) as f64 / secs,
            eval,
        };
        let progress = Progress {
            phase: "train".into(),
            env_steps: run.inserted,
            total_steps: self.cfg.steps,
            updates: learner.updates(),
            mean_normalized: m.mean_normalized(),
            success_rate: m.success_rate(),
            env_steps_per_sec: (run.inserted - run.steps_at_clock) as f64 / secs,
            updates_per_sec: m.updates_per_sec,
            shards: self.source.feeds.progress(),
        };
        run.clock = Instant::now();
        (run.updates_at_clock, run.steps_at_clock) = (learner.updates(), run.inserted);
        let cancelled = self.reporter.evaluated("train", &m)?
            | self
                .reporter
                .send(report_request::Kind::Progress(progress))?;
        run.metrics.push(m);
        run.last_report = Instant::now();
        if cancelled {
            return Err(Stop::Cancelled);
        }
        Ok(())
    }

    /// Progress between tests, about once a second.
    fn progress(&mut self, learner: &Learner, run: &mut Run) -> Result<(), Stop> {
        super::counters().env_steps.set(run.inserted as f64);
        run.last_report = Instant::now();
        let secs = run.start.elapsed().as_secs_f64().max(1e-9);
        let last = run.metrics.last();
        let progress = Progress {
            phase: "train".into(),
            env_steps: run.inserted,
            total_steps: self.cfg.steps,
            updates: learner.updates(),
            mean_normalized: last.map_or(0.0, |m| m.mean_normalized()),
            success_rate: last.map_or(0.0, |m| m.success_rate()),
            env_steps_per_sec: run.inserted as f64 / secs,
            updates_per_sec: learner.updates() as f64 / secs,
            shards: self.source.feeds.progress(),
        };
        if self
            .reporter
            .send(report_request::Kind::Progress(progress))?
        {
            return Err(Stop::Cancelled);
        }
        Ok(())
    }

    /// What the closing figures read: the actors' own speed while the
    /// replay fills, and the paced speed after (at the replay ratio).
    fn closing_line(&self, learner: &Learner, run: &Run) {
        let secs = run.start.elapsed().as_secs_f64();
        let inserted = run.inserted;
        let (warm_secs, warm_steps) = run.warm.unwrap_or((secs, inserted));
        let paced = (secs - warm_secs).max(1e-9);
        tracing::info!(
            env_steps = inserted,
            updates = learner.updates(),
            "{inserted} env steps, {} updates in {secs:.1} s; filling the replay: {:.0} env steps/s; then {:.1} env steps/s and {:.1} updates/s ({:.1} updates/s outside {:.1} s of greedy tests); {} weight versions of {} bytes",
            learner.updates(),
            warm_steps as f64 / warm_secs.max(1e-9),
            (inserted - warm_steps) as f64 / paced,
            learner.updates() as f64 / paced,
            learner.updates() as f64 / (paced - run.eval_secs).max(1e-9),
            run.eval_secs,
            self.weights.version,
            self.weights.bytes,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tests_come_every_so_many_steps_and_at_the_last() {
        let mut at = vec![];
        let mut step = 0;
        loop {
            step = next_test(step, 300, 1_000);
            if step == 0 {
                break;
            }
            at.push(step);
        }
        assert_eq!(at, [300, 600, 900, 1_000]);
        assert_eq!(next_test(0, 5_000, 1_000), 1_000);
    }
}
