//! HRL-L, the hierarchical baseline of LPOPL's paper (its code's
//! `src/baseline_hrl.py`, with the automaton pruning it calls `use_dfa`).
//!
//! One option per proposition p of the tasks, "reach p" (`F p`), each a
//! sub-task of one network learned from every transition together, as
//! LPOPL's policy bank learns them: the same network, observation and
//! update as the other algorithms, on the base reward. Above them, per
//! task, a tabular meta-controller picks the next option from the state
//! LPOPL's does (the agent's cell, the propositions true there and the
//! progressed formula), among the options whose proposition is not
//! already true and whose progression neither leaves the formula as it is
//! nor falsifies it. It learns by SMDP Q-learning (LPOPL's α = 0.7,
//! ε = 0.1, optimistic start at 1) from the discounted base reward an
//! option collected.
//!
//! It is myopic, as the paper says: each option reaches its proposition
//! by the shortest way it knows, whatever the task needs next, and the
//! meta-controller only orders the options.

use std::collections::HashMap;

use actor::{Curriculum, argmax};
use ltl::{LabelId, PropId, SubtaskId, TaskSet};
use rand::rngs::SmallRng;
use rand::{RngExt, SeedableRng};
use replay::{Ring, Transition};
use world::{EnvConfig, Envs, NUM_ACTIONS, Steps};

use crate::adapt::Adapter;
use crate::checkpoint::Checkpoint;
use crate::error::{Error, Result};
use crate::eval::{Metrics, TaskResult};
use crate::runner::{Trained, UpdateFn, Window};
use crate::{Learner, Tables};
use job::{AdaptConfig, Setup, TrainConfig};

/// LPOPL's meta-controller step size.
const ALPHA: f64 = 0.7;
/// LPOPL's meta-controller exploration.
const META_EPSILON: f64 = 0.1;

/// The options of a task set: "reach p" for each proposition its tasks
/// name that the map carries, as sub-tasks of their own world.
pub struct Options {
    /// The options' world: the same map, features and labels as the
    /// tasks', with `F p` for tasks.
    pub setup: Setup,
    /// Each option's proposition, in the tasks' arena.
    props: Vec<PropId>,
    /// The label of a cell carrying only that proposition.
    labels: Vec<LabelId>,
}

impl Options {
    /// The options of `real`'s tasks, learned with `cfg`.
    pub fn new(real: &Setup, cfg: &TrainConfig) -> Result<Options> {
        let world = &real.world;
        let alphabet = world.subtasks().alphabet();
        let mut props = Vec::new();
        let mut labels = Vec::new();
        for task in &real.tasks.tasks {
            for p in real.arena.props_of(task.formula).props() {
                if props.contains(&p) {
                    continue;
                }
                // Only a proposition some cell carries can be reached.
                if let Some(l) = alphabet.id_of(ltl::Label::single(p)) {
                    props.push(p);
                    labels.push(l);
                }
            }
        }
        if props.is_empty() {
            return Err(Error::Tasks(
                "HRL-L: no proposition of the tasks is on the map".into(),
            ));
        }
        // Parsed into a copy of the tasks' arena, so that the options'
        // world numbers the propositions, and so the labels, alike.
        let mut arena = real.arena.clone();
        let text: String = props
            .iter()
            .map(|&p| {
                let name = real.arena.prop_name(p);
                format!("reach_{name}: F {name}\n")
            })
            .collect();
        let tasks = TaskSet::parse(&mut arena, "options", &text)
            .map_err(|e| Error::Tasks(format!("HRL-L's options: {e}")))?;
        let setup = Setup::new(arena, tasks, real.map.clone(), world.props(), cfg)?;
        let same = (0..world.num_cells() as u32)
            .all(|c| setup.world.label(c) == world.label(c) && setup.world.obs(c) == world.obs(c));
        if !same {
            return Err(Error::Tasks(
                "HRL-L: the options' world labels or observes the map differently".into(),
            ));
        }
        Ok(Options {
            setup,
            props,
            labels,
        })
    }

    /// How many options there are.
    pub fn len(&self) -> usize {
        self.props.len()
    }

    /// Whether there are none (never: [`Options::new`] refuses that).
    pub fn is_empty(&self) -> bool {
        self.props.is_empty()
    }

    /// Option `k`'s sub-task class in the options' world.
    fn class(&self, k: usize) -> SubtaskId {
        self.setup.world.roots()[k]
    }

    /// Whether option `k` has finished at a cell labelled `label`.
    fn reached(&self, real: &Setup, k: usize, label: LabelId) -> bool {
        real.world
            .subtasks()
            .alphabet()
            .label(label)
            .contains(self.props[k])
    }

    /// The options worth taking in sub-task `s` at a cell labelled
    /// `label`: not already true there, and moving `s` on without
    /// falsifying it; every option not true there when none does, and
    /// every option when all are (one proposition, standing on it).
    fn valid(&self, real: &Setup, s: SubtaskId, label: LabelId) -> Vec<usize> {
        let table = real.world.subtasks();
        let open: Vec<usize> = (0..self.len())
            .filter(|&k| !self.reached(real, k, label))
            .collect();
        let useful: Vec<usize> = open
            .iter()
            .copied()
            .filter(|&k| {
                let next = table.step(s, self.labels[k]);
                next != s && next != SubtaskId::FALSE
            })
            .collect();
        match (useful.is_empty(), open.is_empty()) {
            (false, _) => useful,
            (true, false) => open,
            (true, true) => (0..self.len()).collect(),
        }
    }
}

/// The meta-controllers' state: (task, cell, label, sub-task).
type Key = (u32, u32, u16, u32);

/// Every task's tabular meta-controller.
#[derive(Clone, Debug, Default)]
pub struct Meta {
    q: HashMap<Key, Vec<f64>>,
}

impl Meta {
    fn value(&self, key: Key, k: usize) -> f64 {
        self.q.get(&key).map_or(1.0, |row| row[k])
    }

    /// The best of `valid` at `key`, ties broken at random (LPOPL
    /// shuffles before it sorts).
    fn best(&self, key: Key, valid: &[usize], rng: &mut SmallRng) -> usize {
        let top = valid
            .iter()
            .map(|&k| self.value(key, k))
            .fold(f64::NEG_INFINITY, f64::max);
        let ties: Vec<usize> = valid
            .iter()
            .copied()
            .filter(|&k| self.value(key, k) >= top)
            .collect();
        ties[rng.random_range(0..ties.len())]
    }

    fn learn(&mut self, options: usize, key: Key, k: usize, target: f64) {
        let row = self.q.entry(key).or_insert_with(|| vec![1.0; options]);
        row[k] += ALPHA * (target - row[k]);
    }
}

/// An option under way: where it started and what it has collected.
struct Running {
    option: usize,
    key: Key,
    discounted: f64,
    steps: i32,
}

impl Running {
    /// The option the meta-controller chooses for `task` at `cell` under
    /// sub-task `s`: ε-greedy over the options valid there.
    fn start(
        real: &Setup,
        options: &Options,
        meta: &Meta,
        rng: &mut SmallRng,
        task: usize,
        cell: u32,
        s: SubtaskId,
    ) -> Running {
        let key = key(real, task, cell, s);
        let valid = options.valid(real, s, real.world.label(cell));
        let option = if rng.random::<f64>() < META_EPSILON {
            valid[rng.random_range(0..valid.len())]
        } else {
            meta.best(key, &valid, rng)
        };
        Running {
            option,
            key,
            discounted: 0.0,
            steps: 0,
        }
    }

    /// Teaches the meta-controller what the option that just ended made:
    /// its discounted reward, and (unless the task is `done`) the best
    /// value of where it left the agent.
    #[allow(clippy::too_many_arguments)]
    fn finish(
        &self,
        real: &Setup,
        options: &Options,
        meta: &mut Meta,
        gamma: f64,
        task: usize,
        out: &Steps,
        done: bool,
    ) {
        let target = if done {
            self.discounted
        } else {
            let (c2, s2) = (out.next_cell[0], out.next_subtask[0]);
            let next = key(real, task, c2, s2);
            let valid = options.valid(real, s2, out.label[0]);
            let best = valid
                .iter()
                .map(|&k| meta.value(next, k))
                .fold(f64::NEG_INFINITY, f64::max);
            self.discounted + gamma.powi(self.steps) * best
        };
        meta.learn(options.len(), self.key, self.option, target);
    }
}

fn key(real: &Setup, task: usize, cell: u32, s: SubtaskId) -> Key {
    (task as u32, cell, real.world.label(cell).0, s.0)
}

/// The option network's Q-values for option `k` at `cell`, its input
/// row built in `x` (reused from step to step).
fn option_q(
    options: &Options,
    learner: &Learner,
    cell: u32,
    k: usize,
    x: &mut Vec<f32>,
) -> Result<Vec<f32>> {
    x.clear();
    options.setup.push_input(cell, options.class(k), x);
    Ok(learner.q_values(x, 1, &[])?)
}

/// Trains HRL-L on `setup`'s tasks from a fresh network and fresh
/// meta-controllers; returns the options (what a checkpoint is of) and
/// the run, its first test before any step.
pub fn train(setup: &Setup, cfg: &TrainConfig) -> Result<(Options, Trained)> {
    let options = Options::new(setup, cfg)?;
    let learner = Learner::new(options.setup.dims(), cfg.learner.clone(), cfg.seed)?;
    let trained = run(
        setup,
        &options,
        cfg,
        learner,
        &mut Meta::default(),
        &mut |l: &mut Learner, ring: &Ring, tables: &Tables<'_>| Ok(l.update(ring, tables)?),
        |_| {},
    )?;
    Ok((options, trained))
}

/// Adapts trained options `ck` to `setup`'s (new) tasks: new
/// meta-controllers, and the options fine-tuned by `cfg`'s update (HRL-L
/// has no adaptation of its own: plain fine-tuning, as `lpopl-rs`). The
/// first test is the zero-shot one.
pub fn adapt(setup: &Setup, mut ck: Checkpoint, cfg: &AdaptConfig) -> Result<Trained> {
    cfg.validate().map_err(Error::Settings)?;
    let run_cfg = cfg.run_config(&ck.config);
    let options = Options::new(setup, &run_cfg)?;
    if let Some(lr) = cfg.lr {
        ck.learner.set_learning_rate(lr);
    }
    let mut adapter = Adapter::new(&ck.learner, None, None, cfg)?;
    run(
        setup,
        &options,
        &run_cfg,
        ck.learner,
        &mut Meta::default(),
        &mut |l: &mut Learner, ring: &Ring, tables: &Tables<'_>| adapter.update(l, ring, tables),
        |_| {},
    )
}

/// Trains the options and the meta-controllers on `real`'s tasks under
/// LPOPL's curriculum, from `learner` (fresh, or trained before) and
/// `meta`, stepping the network with `update` on the run's schedule and
/// testing every `cfg.eval_every` steps; the first row of the result is
/// the test before any step.
pub fn run(
    real: &Setup,
    options: &Options,
    cfg: &TrainConfig,
    mut learner: Learner,
    meta: &mut Meta,
    update: &mut UpdateFn<'_>,
    mut progress: impl FnMut(&Metrics),
) -> Result<Trained> {
    cfg.validate().map_err(Error::Settings)?;
    if learner.config().model.context_len > 0 {
        return Err(Error::Settings(
            "HRL-L's options read no context: set learner.model.context_len = 0".into(),
        ));
    }
    let tables = Tables::of(&options.setup);
    let acting = cfg.acting();
    let env_cfg = EnvConfig {
        slip: cfg.slip,
        max_steps: cfg.max_episode_steps,
        random_start: cfg.random_start,
    };
    let mut envs = Envs::new(&real.world, 1, 0, cfg.seed ^ 0xE4E5, env_cfg);
    let mut rng = SmallRng::seed_from_u64(cfg.seed ^ 0x4814);
    let mut curriculum = Curriculum::new(real.tasks.tasks.len());
    let mut ring = Ring::new(cfg.replay_capacity);
    let gamma = learner.config().gamma;
    let schedule = cfg.schedule();
    let (mut step, mut episode) = (0u64, 0u64);
    let mut window = Window::new(learner.updates());
    let mut out = Steps::default();
    let mut x = Vec::new();
    let mut running: Option<Running> = None;
    let floor = test(real, options, &learner, meta, cfg, 0, cfg.epsilon_start)?;
    progress(&floor);
    let mut metrics = vec![floor];
    while step < cfg.steps {
        let eps = cfg.epsilon(step);
        let task = envs.tasks()[0] as usize;
        let (cell, s) = (envs.cells()[0], envs.subtasks()[0]);
        let run = running
            .get_or_insert_with(|| Running::start(real, options, meta, &mut rng, task, cell, s));
        let q = option_q(options, &learner, cell, run.option, &mut x)?;
        let action = if rng.random::<f64>() < eps {
            rng.random_range(0..NUM_ACTIONS) as u8
        } else {
            argmax(&q) as u8
        };
        envs.step(&real.world, &[action], &mut out);
        let class = options.class(run.option);
        let (done, last) = (out.done[0], out.done[0] || out.truncated[0]);
        ring.push(&stored(episode, cell, class, action, &out));
        run.discounted += gamma.powi(run.steps) * out.reward[0] as f64;
        run.steps += 1;
        if last || options.reached(real, run.option, out.label[0]) {
            run.finish(real, options, meta, gamma, task, &out, done);
            running = None;
        }
        if last {
            episode += 1;
            next_episode(&mut curriculum, &acting, &mut envs, &real.world, task, &out);
        }
        curriculum.record_step(&acting, 1);
        step += 1;
        window.catch_up(schedule.due(step), &mut learner, &ring, &tables, update)?;
        if step % cfg.eval_every == 0 || step >= cfg.steps {
            let mut m = test(real, options, &learner, meta, cfg, step, eps)?;
            (m.loss, m.updates_per_sec) = window.close(learner.updates());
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

/// The step `out` took from `cell` as the replay keeps it: the option's
/// class stands for the sub-task (the options learn from their own).
fn stored(episode: u64, cell: u32, class: SubtaskId, action: u8, out: &Steps) -> Transition {
    let last = out.done[0] || out.truncated[0];
    Transition {
        episode: episode as u32,
        cell,
        next_cell: out.next_cell[0],
        subtask: class.0,
        root: class.0,
        reward: out.reward[0],
        next_label: out.label[0].0,
        action,
        flags: Transition::flags(false, last),
    }
}

/// An episode of `task` ended with `out`: the curriculum counts it, and
/// the environment moves to the task the curriculum is on.
fn next_episode(
    curriculum: &mut Curriculum,
    acting: &actor::ActingConfig,
    envs: &mut Envs,
    world: &world::World,
    task: usize,
    out: &Steps,
) {
    if task == curriculum.current() {
        curriculum.record_episode(acting, out.next_subtask[0] == SubtaskId::TRUE);
    }
    if curriculum.current() != task {
        envs.set_task(world, 0, curriculum.current());
    }
}

/// A greedy test row at `step`.
fn test(
    real: &Setup,
    options: &Options,
    learner: &Learner,
    meta: &Meta,
    cfg: &TrainConfig,
    step: u64,
    eps: f64,
) -> Result<Metrics> {
    Ok(Metrics {
        step,
        epsilon: eps,
        loss: f64::NAN,
        updates: learner.updates(),
        updates_per_sec: 0.0,
        eval: evaluate(real, options, learner, meta, cfg.eval_max_steps)?,
    })
}

/// Greedy rollouts of every task from `A`: the meta-controller's best
/// option (ties broken by a fixed seed), then the option's greedy moves
/// until its proposition holds.
pub fn evaluate(
    real: &Setup,
    options: &Options,
    learner: &Learner,
    meta: &Meta,
    max_steps: u32,
) -> Result<Vec<TaskResult>> {
    let world = &real.world;
    let mut rng = SmallRng::seed_from_u64(0x7E57);
    let mut x = Vec::new();
    let mut results = Vec::new();
    for i in 0..real.tasks.tasks.len() {
        let mut cell = world.start();
        let mut s = world.initial_subtask(i, cell);
        let mut option: Option<usize> = None;
        let mut finished = None;
        for t in 1..=max_steps as usize {
            let k = match option {
                Some(k) => k,
                None => {
                    let valid = options.valid(real, s, world.label(cell));
                    *option.insert(meta.best(key(real, i, cell, s), &valid, &mut rng))
                }
            };
            let a = argmax(&option_q(options, learner, cell, k, &mut x)?);
            cell = world.next_cell(cell, a);
            let label = world.label(cell);
            s = world.subtasks().step(s, label);
            if s.is_terminal() {
                finished = Some((s == SubtaskId::TRUE, t));
                break;
            }
            if options.reached(real, k, label) {
                option = None;
            }
        }
        let steps = finished.filter(|f| f.0).map(|f| f.1);
        results.push(TaskResult::of(real, i, steps));
    }
    Ok(results)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_option_is_always_offered_even_standing_on_the_only_proposition() {
        let map = world::GridMap::parse("m.map", "A.a\n").unwrap();
        let mut arena = ltl::Arena::new();
        let tasks = TaskSet::parse(&mut arena, "t.ltl", "a: F a\n").unwrap();
        let props = job::layout(&map, &arena, &tasks);
        let cfg = TrainConfig::default();
        let real = Setup::new(arena, tasks, map, &props, &cfg).unwrap();
        let options = Options::new(&real, &cfg).unwrap();
        assert_eq!(options.len(), 1);
        let root = real.world.roots()[0];
        let on_a = real.world.label(2);
        let off_a = real.world.label(0);
        assert!(options.reached(&real, 0, on_a) && !options.reached(&real, 0, off_a));
        assert_eq!(options.valid(&real, root, off_a), [0]);
        assert_eq!(options.valid(&real, root, on_a), [0]);
    }
}
