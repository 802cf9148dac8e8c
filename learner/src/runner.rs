//! The in-process runner: acting, replay and updates composed in one
//! process on one schedule (Alg. 2, lines 1–19), with greedy tests. The
//! same seed on the same machine gives the same result.

use std::time::Instant;

use actor::Acting;
use replay::{Ring, Snapshot};

use crate::error::{Error, Result};
use crate::eval::{Metrics, evaluate};
use crate::policy::{Inputs, Net};
use crate::{Learner, Tables};
use job::{Setup, TrainConfig};

/// The result of a run.
pub struct Trained {
    /// The learner at the end.
    pub learner: Learner,
    /// A row per greedy test.
    pub metrics: Vec<Metrics>,
    /// The newest `checkpoint_replay` transitions of the run's replay.
    pub replay: Snapshot,
}

/// How a run turns its replay into a gradient step.
pub type UpdateFn<'a> = dyn FnMut(&mut Learner, &Ring, &Tables<'_>) -> Result<Option<f32>> + 'a;

/// What a run counts between two greedy tests: the updates due on the
/// training schedule, their mean loss, and their rate.
pub(crate) struct Window {
    /// Updates made so far on the schedule.
    calls: u64,
    loss_sum: f64,
    loss_n: u64,
    clock: Instant,
    /// The learner's update count when the window opened.
    updates_at: u64,
}

impl Window {
    /// A window opening now, the learner at `updates`.
    pub(crate) fn new(updates: u64) -> Window {
        Window {
            calls: 0,
            loss_sum: 0.0,
            loss_n: 0,
            clock: Instant::now(),
            updates_at: updates,
        }
    }

    /// Makes the updates up to the schedule's `due` count (those due after
    /// the steps taken so far), counting their losses.
    pub(crate) fn catch_up(
        &mut self,
        due: u64,
        learner: &mut Learner,
        ring: &Ring,
        tables: &Tables<'_>,
        update: &mut UpdateFn<'_>,
    ) -> Result<()> {
        while self.calls < due {
            self.calls += 1;
            if let Some(l) = update(learner, ring, tables)? {
                self.loss_sum += l as f64;
                self.loss_n += 1;
            }
        }
        Ok(())
    }

    /// The window's mean loss (NaN without updates) and updates per
    /// second up to now, the learner at `updates`; the next window opens.
    pub(crate) fn close(&mut self, updates: u64) -> (f64, f64) {
        let secs = self.clock.elapsed().as_secs_f64().max(1e-9);
        let loss = if self.loss_n > 0 {
            self.loss_sum / self.loss_n as f64
        } else {
            f64::NAN
        };
        let rate = (updates - self.updates_at) as f64 / secs;
        (self.loss_sum, self.loss_n) = (0.0, 0);
        (self.clock, self.updates_at) = (Instant::now(), updates);
        (loss, rate)
    }
}

/// Trains on `setup` with `cfg` from a fresh network; `progress` is told
/// after every test. The first test is the untrained network's, at step
/// 0: the floor every later score is read against.
pub fn train(setup: &Setup, cfg: &TrainConfig, progress: impl FnMut(&Metrics)) -> Result<Trained> {
    let learner = Learner::new(setup.dims(), cfg.learner.clone(), cfg.seed)?;
    train_from(setup, cfg, learner, progress)
}

/// [`train`] from `learner` as it is (a network with pre-trained parts).
pub fn train_from(
    setup: &Setup,
    cfg: &TrainConfig,
    learner: Learner,
    mut progress: impl FnMut(&Metrics),
) -> Result<Trained> {
    let floor = Metrics::before_any_step(setup, &learner, cfg)?;
    progress(&floor);
    let mut trained = run(
        setup,
        cfg,
        learner,
        &mut |l: &mut Learner, ring: &Ring, tables: &Tables<'_>| Ok(l.update(ring, tables)?),
        &mut progress,
    )?;
    trained.metrics.insert(0, floor);
    Ok(trained)
}

/// The in-process loop: acts ε-greedily with `learner` under the
/// curriculum, stores every step in the replay, calls `update` on the
/// training schedule and tests greedily every `eval_every` steps.
pub fn run(
    setup: &Setup,
    cfg: &TrainConfig,
    mut learner: Learner,
    update: &mut UpdateFn<'_>,
    mut progress: impl FnMut(&Metrics),
) -> Result<Trained> {
    cfg.validate().map_err(Error::Settings)?;
    let tables = Tables::of(setup);
    let mut ring = Ring::new(cfg.replay_capacity);
    let n = cfg.envs;
    let mut acting = Acting::new(&setup.world, setup.tasks.len(), &cfg.acting(), cfg.seed, 0);
    let mut inputs = Inputs::default();
    let mut metrics = Vec::new();
    // The service's schedule: the shard serves as many batches as are
    // due after so many transitions.
    let schedule = cfg.schedule();
    let mut window = Window::new(0);
    let mut step = 0u64;
    // The stale copy the environments act with under `policy_lag`.
    let mut lagged: Option<(Learner, u64)> = None;
    while step < cfg.steps {
        let eps = cfg.epsilon(step);
        if cfg.policy_lag > 0
            && lagged
                .as_ref()
                .is_none_or(|(_, at)| learner.updates() >= at + cfg.policy_lag)
        {
            let mut copy = match lagged.take() {
                Some((copy, _)) => copy,
                None => Learner::new(setup.dims(), cfg.learner.clone(), cfg.seed)?,
            };
            copy.load_weights(&learner.weights()?)?;
            lagged = Some((copy, learner.updates()));
        }
        let mut net = Net {
            setup,
            learner: lagged.as_ref().map_or(&learner, |(copy, _)| copy),
            inputs: &mut inputs,
        };
        acting.act(&setup.world, &mut net, &mut ring, eps, &mut |_| {})?;
        let before = step;
        step += n as u64;
        window.catch_up(schedule.due(step), &mut learner, &ring, &tables, update)?;
        if step / cfg.eval_every > before / cfg.eval_every || step >= cfg.steps {
            let eval = evaluate(setup, &learner, cfg.eval_max_steps)?;
            let (loss, updates_per_sec) = window.close(learner.updates());
            let m = Metrics {
                step,
                epsilon: eps,
                loss,
                updates: learner.updates(),
                updates_per_sec,
                eval,
            };
            progress(&m);
            metrics.push(m);
        }
    }
    let replay = ring.snapshot(cfg.checkpoint_replay);
    Ok(Trained {
        learner,
        metrics,
        replay,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use job::{LearnerConfig, layout};
    use net::ModelConfig;

    /// A corridor (`row`, walled above and below) with one task, `F Goal`.
    fn corridor(row: &str, cfg: &TrainConfig) -> Setup {
        let wall = "X".repeat(row.len());
        let text = format!("G = Goal\n{wall}\n{row}\n{wall}\n");
        let map = world::GridMap::parse("c.map", &text).unwrap();
        let mut arena = ltl::Arena::new();
        let tasks = ltl::TaskSet::parse(&mut arena, "c.ltl", "goal: F Goal\n").unwrap();
        let props = layout(&map, &arena, &tasks);
        Setup::new(arena, tasks, map, &props, cfg).unwrap()
    }

    /// A small network (one hidden layer) without a context.
    fn small(batch_size: usize, hidden: usize) -> LearnerConfig {
        LearnerConfig {
            batch_size,
            model: ModelConfig {
                hidden: vec![hidden],
                context_len: 0,
                ..ModelConfig::default()
            },
            ..LearnerConfig::default()
        }
    }

    /// A run of `steps` on a corridor with `envs` environments: the updates
    /// it asks for, and the steps it tests at.
    fn schedule_of(envs: usize, steps: u64) -> (u64, Vec<u64>) {
        let cfg = TrainConfig {
            steps,
            envs,
            learning_starts: 7,
            train_every: 3,
            eval_every: 10,
            learner: small(4, 8),
            ..TrainConfig::default()
        };
        let setup = corridor("XA...GX", &cfg);
        let learner = Learner::new(setup.dims(), cfg.learner.clone(), 0).unwrap();
        let mut calls = 0u64;
        let trained = run(
            &setup,
            &cfg,
            learner,
            &mut |_: &mut Learner, _: &Ring, _: &Tables<'_>| {
                calls += 1;
                Ok(None)
            },
            |_| {},
        )
        .unwrap();
        (calls, trained.metrics.iter().map(|m| m.step).collect())
    }

    #[test]
    fn the_runner_updates_on_the_shards_schedule_and_tests_every_so_often() {
        // Updates after n transitions: (n − learning_starts + 1) / train_every.
        assert_eq!(schedule_of(1, 40), (34 / 3, vec![10, 20, 30, 40]));
        // Environments stepped together: the same count of updates for the
        // transitions taken, tests at the first step past each mark.
        assert_eq!(schedule_of(4, 40), (34 / 3, vec![12, 20, 32, 40]));
        assert_eq!(schedule_of(1, 5).0, 0);
    }

    /// The actions of a short run on a corridor, acting with weights
    /// `policy_lag` updates old.
    fn actions_with_lag(policy_lag: u64) -> Vec<u8> {
        let cfg = TrainConfig {
            steps: 600,
            learning_starts: 20,
            epsilon_start: 0.5,
            epsilon_end: 0.5,
            max_episode_steps: 20,
            eval_every: 1_000,
            checkpoint_replay: 600,
            policy_lag,
            learner: LearnerConfig {
                lr: 1e-2,
                ..small(8, 16)
            },
            ..TrainConfig::default()
        };
        let setup = corridor("X.A...GX", &cfg);
        let replay = train(&setup, &cfg, |_| {}).unwrap().replay;
        replay.items.iter().map(|t| t.action).collect()
    }

    #[test]
    fn a_policy_lag_acts_on_weights_that_old() {
        // Refreshed before every step (one update a step), the copy acts as
        // the learner itself: the same run, transition for transition.
        let fresh = actions_with_lag(0);
        assert_eq!(actions_with_lag(1), fresh);
        // Never refreshed after the first copy: the untrained network's
        // greedy actions all along, which the trained one leaves.
        let stale = actions_with_lag(1_000_000);
        let differ = stale.iter().zip(&fresh).filter(|(a, b)| a != b).count();
        assert!(differ > 50, "{differ} of {} actions differ", fresh.len());
    }
}
