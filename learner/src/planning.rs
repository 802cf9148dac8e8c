//! Q-learning of the value-iteration network ([`net::vin`]) across
//! generated homes: the agent acts ε-greedily on homes drawn from a pool
//! of seeds (or a fresh one each episode), keeps every transition
//! (home, cell, action, next cell) in a replay, and makes the simultaneous
//! sub-task double-DQN update of MQMT (Alg. 2) through the network: every
//! sub-task ψ is relabelled on each transition, with target
//! `r(ψ, ψ') + γ · Q_target(s', argmax_a' Q(s', a', ψ'), ψ')`.
//!
//! The network reads the floor plan and its own cell; it is given the
//! task's automaton, not the dynamics (see [`net::vin`]). Its Q-values are
//! the return of the base reward (1 on finishing the task); shaping's
//! potential (eq. 2) would shift each sub-task's values by a constant and
//! leave the greedy policy as it is, so this learner does without it.
//!
//! A batch comes from a few homes (each forward pass plans a whole home
//! for every sub-task at once), so the cost of an update is that of its
//! homes, not of its transitions.

use std::collections::HashMap;
use std::time::Instant;

use ltl::{Arena, Shaping, SubtaskId, TaskSet};
use net::vin::{self, FlatAdam, Layout, Plan};
use serde::{Deserialize, Serialize};
use world::{GridMap, NUM_ACTIONS, SplitMix64, World, WorldConfig, optimum};

use crate::error::{Error, Result};

/// The most value-iteration steps a sub-task gets.
pub const ITERATIONS: usize = 160;
/// When a sub-task's values have settled.
pub const TOLERANCE: f32 = 1e-5;

/// Which homes training draws from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Layouts {
    /// A fixed pool of this many seeds, from the first training seed.
    Pool(u64),
    /// A home never seen before, every episode.
    Fresh,
}

/// How the value-iteration network is trained.
#[derive(Clone, Debug)]
pub struct PlanConfig {
    /// Environment steps.
    pub steps: u64,
    /// Environments stepped together.
    pub envs: usize,
    /// The homes.
    pub layouts: Layouts,
    /// The first training seed.
    pub first_seed: u64,
    /// The most steps of an episode.
    pub episode_steps: u32,
    /// ε from `epsilon.0` to `epsilon.1` over `epsilon.2` steps.
    pub epsilon: (f64, f64, u64),
    /// Adam's step size.
    pub lr: f32,
    /// The discount of the targets.
    pub gamma: f64,
    /// Transitions an update.
    pub batch: usize,
    /// Homes an update draws its batch from.
    pub homes_per_update: usize,
    /// Environment steps per update.
    pub steps_per_update: u64,
    /// Updates between copies of the network to its target.
    pub target_every: u64,
    /// Updates between the actors' new plans.
    pub replan_every: u64,
    /// Transitions the replay keeps.
    pub replay: usize,
    /// Steps before the first update.
    pub warmup: u64,
    /// Seeds everything random.
    pub seed: u64,
    /// Threads an update plans its homes on (the result is the same).
    pub threads: usize,
}

impl Default for PlanConfig {
    fn default() -> Self {
        PlanConfig {
            steps: 80_000,
            envs: 8,
            layouts: Layouts::Pool(100),
            first_seed: 0,
            episode_steps: 200,
            epsilon: (1.0, 0.1, 40_000),
            lr: 0.02,
            gamma: 0.9,
            batch: 64,
            homes_per_update: 2,
            steps_per_update: 32,
            target_every: 50,
            replan_every: 10,
            replay: 100_000,
            warmup: 8_000,
            seed: 0,
            threads: 1,
        }
    }
}

/// A home: its world, its planning problem, and its name.
pub struct Home {
    /// The dynamics, labels and sub-task table.
    pub world: World,
    /// What the network plans on.
    pub layout: Layout,
}

impl Home {
    /// The home of `map` for `tasks`.
    pub fn new(map: &GridMap, arena: &Arena, tasks: &TaskSet) -> Result<Home> {
        let mut arena = arena.clone();
        let props = job::layout(map, &arena, tasks);
        // The network reads the layout, not the world's per-cell features:
        // the smallest window keeps a home's table small (33 numbers a cell).
        let wcfg = WorldConfig {
            shaping: false,
            window: 0,
            ..WorldConfig::default()
        };
        let world = World::new(map, &mut arena, &tasks.formulas(), &props, &wcfg)
            .map_err(|e| Error::Tasks(e.to_string()))?;
        let layout = layout_of(&world).map_err(Error::Tasks)?;
        Ok(Home { world, layout })
    }

    /// The generated home of `seed`.
    pub fn generated(seed: u64, arena: &Arena, tasks: &TaskSet) -> Result<Home> {
        let home = world::generate(seed, None).map_err(|e| Error::Settings(e.to_string()))?;
        Home::new(&home.map, arena, tasks)
    }
}

/// The planning problem of a world: its free cells' 3×3 neighbourhoods
/// and its progression table.
pub fn layout_of(w: &World) -> std::result::Result<Layout, String> {
    let n = w.num_cells();
    let (width, height) = w.size();
    let mut id = vec![u32::MAX; height * width];
    for c in 0..n as u32 {
        let (r, col) = w.row_col(c);
        id[r * width + col] = c;
    }
    let mut neighbours = vec![u32::MAX; n * vin::TAPS];
    for c in 0..n {
        let (r, col) = w.row_col(c as u32);
        let taps = (-1isize..=1).flat_map(|dr| (-1isize..=1).map(move |dc| (dr, dc)));
        for (t, (dr, dc)) in taps.enumerate() {
            let (rr, cc) = (r as isize + dr, col as isize + dc);
            if rr >= 0 && cc >= 0 && (rr as usize) < height && (cc as usize) < width {
                neighbours[c * vin::TAPS + t] = id[rr as usize * width + cc as usize];
            }
        }
    }
    let classes = w.subtasks().num_classes();
    let next = (0..classes as u32)
        .flat_map(|s| (0..n as u32).map(move |y| (s, y)))
        .map(|(s, y)| w.subtasks().step(SubtaskId(s), w.label(y)).0)
        .collect();
    Layout::new(n, neighbours, classes, next)
}

/// Plans `home` with `params`.
pub fn plan(params: &[f32], home: &Home) -> Plan {
    vin::forward(params, &home.layout, ITERATIONS, TOLERANCE)
}

/// The greedy action of `plan` at cell `c` under sub-task `s`.
pub fn greedy(plan: &Plan, home: &Home, c: u32, s: SubtaskId) -> usize {
    let at = (s.index() * home.layout.cells + c as usize) * NUM_ACTIONS;
    actor::argmax(&plan.q[at..at + NUM_ACTIONS])
}

/// One task's greedy test from the home's `A`: the moves it took, when it
/// finished, and its optimum's.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Test {
    /// The moves to finish (`None`: not within the cap).
    pub steps: Option<usize>,
    /// The fewest moves.
    pub optimal: usize,
}

impl Test {
    /// γ^(k − k*), 0 when unfinished.
    pub fn normalized(&self, gamma: f64) -> f64 {
        self.steps
            .map_or(0.0, |k| gamma.powi(k as i32 - self.optimal as i32))
    }
}

/// The cells the greedy policy of `plan` visits on task `task` from `A`,
/// up to `max_steps` moves, and whether it finished the task.
pub fn greedy_path(plan: &Plan, home: &Home, task: usize, max_steps: usize) -> (Vec<u32>, bool) {
    let w = &home.world;
    let (mut c, mut s) = (w.start(), w.initial_subtask(task, w.start()));
    let mut cells = vec![c];
    for _ in 0..max_steps {
        if s.is_terminal() {
            break;
        }
        c = w.next_cell(c, greedy(plan, home, c, s));
        s = w.subtasks().step(s, w.label(c));
        cells.push(c);
    }
    (cells, s == SubtaskId::TRUE)
}

/// Greedy tests of every task on `home` from `A`, capped at
/// `max_steps` moves.
pub fn test(params: &[f32], home: &Home, max_steps: usize) -> Vec<Test> {
    let plan = plan(params, home);
    let w = &home.world;
    (0..w.roots().len())
        .filter_map(|task| {
            let best = optimum(w, task, w.start())?;
            let (cells, done) = greedy_path(&plan, home, task, max_steps);
            Some(Test {
                steps: done.then(|| cells.len() - 1),
                optimal: best.steps,
            })
        })
        .collect()
}

/// A transition: the home's seed, and the move.
#[derive(Clone, Copy, Debug)]
struct Step {
    home: u64,
    cell: u32,
    next: u32,
    action: u8,
}

/// The replay: a ring of transitions, and each home's slots in it.
struct Replay {
    ring: Vec<Step>,
    next: usize,
    by_home: HashMap<u64, Vec<u32>>,
    /// Where each slot sits in its home's list.
    place: Vec<u32>,
}

impl Replay {
    fn new(capacity: usize) -> Replay {
        Replay {
            ring: Vec::with_capacity(capacity),
            next: 0,
            by_home: HashMap::new(),
            place: Vec::with_capacity(capacity),
        }
    }

    fn push(&mut self, s: Step, capacity: usize) {
        let slot = if self.ring.len() < capacity {
            self.ring.push(s);
            self.place.push(0);
            self.ring.len() - 1
        } else {
            let slot = self.next;
            let old = self.ring[slot];
            let list = self.by_home.get_mut(&old.home).expect("the slot's home");
            let at = self.place[slot] as usize;
            list.swap_remove(at);
            if let Some(&moved) = list.get(at) {
                self.place[moved as usize] = at as u32;
            }
            if list.is_empty() {
                self.by_home.remove(&old.home);
            }
            self.ring[slot] = s;
            slot
        };
        self.next = (slot + 1) % capacity;
        let list = self.by_home.entry(s.home).or_default();
        self.place[slot] = list.len() as u32;
        list.push(slot as u32);
    }
}

/// The homes in use, built on demand from their seeds and dropped when
/// the cache is full (a home is its seed: the generator rebuilds it); or
/// one fixed map, whatever the seed.
struct Homes<'a> {
    arena: &'a Arena,
    tasks: &'a TaskSet,
    built: HashMap<u64, Home>,
    limit: usize,
    fixed: Option<Home>,
}

impl Homes<'_> {
    /// Builds the homes of `seeds` (and drops none of them).
    fn keep(&mut self, seeds: &[u64]) -> Result<()> {
        if self.fixed.is_some() {
            return Ok(());
        }
        if self.built.len() + seeds.len() > self.limit {
            let drop: Vec<u64> = self
                .built
                .keys()
                .copied()
                .filter(|k| !seeds.contains(k))
                .take(self.limit / 2)
                .collect();
            for k in drop {
                self.built.remove(&k);
            }
        }
        for &seed in seeds {
            if !self.built.contains_key(&seed) {
                let home = Home::generated(seed, self.arena, self.tasks)?;
                self.built.insert(seed, home);
            }
        }
        Ok(())
    }

    /// A home [`Homes::keep`] built.
    fn peek(&self, seed: u64) -> &Home {
        self.fixed.as_ref().unwrap_or_else(|| &self.built[&seed])
    }

    fn get(&mut self, seed: u64) -> Result<&Home> {
        if let Some(home) = &self.fixed {
            return Ok(home);
        }
        if !self.built.contains_key(&seed) {
            if self.built.len() >= self.limit {
                let drop: Vec<u64> = self.built.keys().copied().take(self.limit / 2).collect();
                for k in drop {
                    self.built.remove(&k);
                }
            }
            let home = Home::generated(seed, self.arena, self.tasks)?;
            self.built.insert(seed, home);
        }
        Ok(&self.built[&seed])
    }
}

/// One environment's episode.
struct Episode {
    home: u64,
    cell: u32,
    subtask: SubtaskId,
    steps: u32,
}

/// What a training run reports at each test.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Progress {
    /// Environment steps so far.
    pub step: u64,
    /// Updates so far.
    pub updates: u64,
    /// The mean TD loss since the last report.
    pub loss: f64,
    /// Updates per second since the last report.
    pub updates_per_sec: f64,
}

/// The result of a training run.
pub struct PlanTrained {
    /// The network's parameters.
    pub params: Vec<f32>,
    /// One row per report.
    pub progress: Vec<Progress>,
    /// Wall-clock seconds.
    pub seconds: f64,
}

/// Where a run trains, and from what.
pub struct Start<'a> {
    /// One map to train on instead of generated homes (adaptation).
    pub map: Option<&'a GridMap>,
    /// The parameters to start from (default: [`vin::init`]).
    pub params: Option<&'a [f32]>,
}

/// Trains the network for `tasks` on generated homes (or on `from.map`),
/// calling `report` every `report_every` steps.
pub fn train(
    arena: &Arena,
    tasks: &TaskSet,
    cfg: &PlanConfig,
    from: Start<'_>,
    report_every: u64,
    mut report: impl FnMut(&Progress, &[f32]),
) -> Result<PlanTrained> {
    if cfg.envs == 0 || cfg.batch == 0 || cfg.homes_per_update == 0 || cfg.replay == 0 {
        return Err(Error::Settings(
            "envs, batch, homes_per_update and replay must be positive".into(),
        ));
    }
    let started = Instant::now();
    let mut homes = Homes {
        arena,
        tasks,
        built: HashMap::new(),
        limit: 256.max(2 * cfg.envs + 2 * cfg.homes_per_update),
        fixed: from.map.map(|m| Home::new(m, arena, tasks)).transpose()?,
    };
    let mut draw = SplitMix64(cfg.seed ^ 0x706c_616e);
    let mut fresh = cfg.first_seed;
    let mut pick_home = |draw: &mut SplitMix64| pick(cfg, &mut fresh, draw);
    let mut params = from.params.map_or_else(vin::init, <[f32]>::to_vec);
    let mut target = params.clone();
    let mut adam = FlatAdam::new(params.len(), cfg.lr);
    let mut replay = Replay::new(cfg.replay);
    let mut plans: HashMap<u64, Plan> = HashMap::new();
    let mut episodes: Vec<Episode> = Vec::new();
    for _ in 0..cfg.envs {
        let seed = pick_home(&mut draw);
        episodes.push(start(homes.get(seed)?, seed, tasks.len(), &mut draw));
    }
    let mut tally = Tally::new();
    let mut progress = Vec::new();
    // One environment step at a time, the environments in turn: `step`
    // counts environment steps, as every schedule here does.
    for step in 1..=cfg.steps {
        let (e0, e1, decay) = cfg.epsilon;
        let eps = e0 + (e1 - e0) * (step as f64 / decay.max(1) as f64).min(1.0);
        let i = (step as usize - 1) % episodes.len();
        let home = homes.get(episodes[i].home)?;
        let plan = plans
            .entry(episodes[i].home)
            .or_insert_with(|| plan(&params, home));
        let (s, ended) = act(
            &mut episodes[i],
            home,
            plan,
            eps,
            cfg.episode_steps,
            &mut draw,
        );
        replay.push(s, cfg.replay);
        if ended {
            let seed = pick_home(&mut draw);
            episodes[i] = start(homes.get(seed)?, seed, tasks.len(), &mut draw);
        }
        if step >= cfg.warmup && step % cfg.steps_per_update.max(1) == 0 {
            let l = update(
                &mut params,
                &target,
                &mut adam,
                &replay,
                &mut homes,
                cfg,
                &mut draw,
            )?;
            let updates = tally.add(l);
            if updates % cfg.target_every.max(1) == 0 {
                target.copy_from_slice(&params);
            }
            if updates % cfg.replan_every.max(1) == 0 {
                plans.clear();
            }
        }
        if step % report_every.max(1) == 0 || step == cfg.steps {
            let p = tally.close(step);
            report(&p, &params);
            progress.push(p);
        }
    }
    Ok(PlanTrained {
        params,
        progress,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// The next training home: from the pool at random, or the next fresh
/// seed.
fn pick(cfg: &PlanConfig, fresh: &mut u64, draw: &mut SplitMix64) -> u64 {
    match cfg.layouts {
        Layouts::Pool(n) => cfg.first_seed + (draw.next_u64() % n.max(1)),
        Layouts::Fresh => {
            *fresh += 1;
            *fresh - 1
        }
    }
}

/// The updates since the last report: their count, mean loss and rate.
struct Tally {
    updates: u64,
    loss_sum: f64,
    loss_n: u64,
    clock: Instant,
    updates_at: u64,
}

impl Tally {
    fn new() -> Tally {
        Tally {
            updates: 0,
            loss_sum: 0.0,
            loss_n: 0,
            clock: Instant::now(),
            updates_at: 0,
        }
    }

    /// Counts an update of loss `l`; returns the updates so far.
    fn add(&mut self, l: f64) -> u64 {
        self.loss_sum += l;
        self.loss_n += 1;
        self.updates += 1;
        self.updates
    }

    /// The report at `step`; the next window opens.
    fn close(&mut self, step: u64) -> Progress {
        let secs = self.clock.elapsed().as_secs_f64().max(1e-9);
        let p = Progress {
            step,
            updates: self.updates,
            loss: if self.loss_n > 0 {
                self.loss_sum / self.loss_n as f64
            } else {
                f64::NAN
            },
            updates_per_sec: (self.updates - self.updates_at) as f64 / secs,
        };
        (self.loss_sum, self.loss_n) = (0.0, 0);
        (self.clock, self.updates_at) = (Instant::now(), self.updates);
        p
    }
}

/// One ε-greedy step of `ep` on `home` by `plan`: the transition, and
/// whether the episode ended.
fn act(
    ep: &mut Episode,
    home: &Home,
    plan: &Plan,
    eps: f64,
    episode_steps: u32,
    draw: &mut SplitMix64,
) -> (Step, bool) {
    let action = if draw.unit() < eps {
        draw.below(NUM_ACTIONS)
    } else {
        greedy(plan, home, ep.cell, ep.subtask)
    };
    let w = &home.world;
    let next = w.next_cell(ep.cell, action);
    let s = Step {
        home: ep.home,
        cell: ep.cell,
        next,
        action: action as u8,
    };
    ep.subtask = w.subtasks().step(ep.subtask, w.label(next));
    ep.cell = next;
    ep.steps += 1;
    (s, ep.subtask.is_terminal() || ep.steps >= episode_steps)
}

/// A new episode on home `seed`: a random task, from a random cell where
/// it is not already decided.
fn start(home: &Home, seed: u64, tasks: usize, draw: &mut SplitMix64) -> Episode {
    let w = &home.world;
    loop {
        let task = draw.below(tasks);
        let cell = draw.below(w.num_cells()) as u32;
        let subtask = w.initial_subtask(task, cell);
        if !subtask.is_terminal() {
            return Episode {
                home: seed,
                cell,
                subtask,
                steps: 0,
            };
        }
    }
}

/// One simultaneous sub-task double-DQN update from a batch drawn from
/// `homes_per_update` homes; returns the mean squared TD error. With
/// `threads` > 1 the homes are planned on that many threads; their
/// gradients are added in the homes' order, so the result does not depend
/// on the threads.
fn update(
    params: &mut [f32],
    target: &[f32],
    adam: &mut FlatAdam,
    replay: &Replay,
    homes: &mut Homes<'_>,
    cfg: &PlanConfig,
    draw: &mut SplitMix64,
) -> Result<f64> {
    let per_home = (cfg.batch / cfg.homes_per_update).max(1);
    // The draws first, in one order: each home, then its transitions.
    let mut batch: Vec<(u64, Vec<Step>)> = Vec::with_capacity(cfg.homes_per_update);
    for _ in 0..cfg.homes_per_update {
        let seed = replay.ring[draw.below(replay.ring.len())].home;
        let slots = &replay.by_home[&seed];
        let steps = (0..per_home)
            .map(|_| replay.ring[slots[draw.below(slots.len())] as usize])
            .collect();
        batch.push((seed, steps));
    }
    let seeds: Vec<u64> = batch.iter().map(|b| b.0).collect();
    homes.keep(&seeds)?;
    let weight = 1.0 / cfg.homes_per_update as f32;
    let work = |(seed, steps): &(u64, Vec<Step>)| {
        home_gradient(
            params,
            target,
            homes.peek(*seed),
            steps,
            cfg.gamma as f32,
            weight,
        )
    };
    let threads = cfg.threads.clamp(1, batch.len());
    let parts: Vec<(Vec<f32>, f64, usize)> = if threads == 1 {
        batch.iter().map(work).collect()
    } else {
        let chunk = batch.len().div_ceil(threads);
        std::thread::scope(|scope| {
            let handles: Vec<_> = batch
                .chunks(chunk)
                .map(|part| scope.spawn(|| part.iter().map(work).collect::<Vec<_>>()))
                .collect();
            handles
                .into_iter()
                .flat_map(|h| h.join().expect("a planning thread"))
                .collect()
        })
    };
    let mut grads = vec![0.0f32; params.len()];
    let (mut loss, mut count) = (0.0f64, 0usize);
    for (g, l, c) in parts {
        for (a, b) in grads.iter_mut().zip(&g) {
            *a += b;
        }
        loss += l;
        count += c;
    }
    adam.step(params, &grads);
    Ok(loss / count.max(1) as f64)
}

/// One home's part of an update: the gradient of its rows' squared TD
/// errors (each row weighed `weight` / rows), their sum, and their count.
fn home_gradient(
    params: &[f32],
    target: &[f32],
    home: &Home,
    steps: &[Step],
    gamma: f32,
    weight: f32,
) -> (Vec<f32>, f64, usize) {
    let (online, fixed) = (plan(params, home), plan(target, home));
    let n = home.layout.cells;
    let w = &home.world;
    let mut rows: Vec<(usize, f32, f32)> = Vec::new();
    for s in steps {
        for psi in 2..w.subtasks().num_classes() as u32 {
            let psi = SubtaskId(psi);
            let after = w.subtasks().step(psi, w.label(s.next));
            let mut y = Shaping::base_reward(psi, after) as f32;
            if !after.is_terminal() {
                let a = greedy(&online, home, s.next, after);
                y += gamma * fixed.q[(after.index() * n + s.next as usize) * NUM_ACTIONS + a];
            }
            let at = (psi.index() * n + s.cell as usize) * NUM_ACTIONS + s.action as usize;
            rows.push((at, online.q[at], y));
        }
    }
    let mut gq = vec![0.0f32; online.q.len()];
    let scale = weight / rows.len().max(1) as f32;
    let mut loss = 0.0f64;
    for &(at, q, y) in &rows {
        let e = q - y;
        loss += (e * e) as f64;
        gq[at] += 2.0 * e * scale;
    }
    let mut grads = vec![0.0f32; params.len()];
    vin::backward(params, &home.layout, &online, &gq, &mut grads);
    (grads, loss, rows.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Overwriting the ring keeps every home's list of slots exact.
    #[test]
    fn the_replay_indexes_each_homes_slots_through_overwrites() {
        let mut r = Replay::new(7);
        let mut draw = SplitMix64(3);
        for i in 0..100u32 {
            let home = draw.below(4) as u64;
            r.push(
                Step {
                    home,
                    cell: i,
                    next: i,
                    action: 0,
                },
                7,
            );
            let mut seen = 0;
            for (&h, slots) in &r.by_home {
                for (at, &slot) in slots.iter().enumerate() {
                    assert_eq!(r.ring[slot as usize].home, h);
                    assert_eq!(r.place[slot as usize] as usize, at);
                    seen += 1;
                }
            }
            assert_eq!(seen, r.ring.len());
        }
        // The newest seven are kept.
        let mut cells: Vec<u32> = r.ring.iter().map(|s| s.cell).collect();
        cells.sort_unstable();
        assert_eq!(cells, (93..100).collect::<Vec<_>>());
    }

    /// The exact model's plan is the optimum: greedy tests score 1.
    #[test]
    fn a_generated_home_is_solved_by_the_exact_model() {
        let mut arena = Arena::new();
        let tasks = TaskSet::parse(
            &mut arena,
            "t.ltl",
            "a: F(Kitchen & F(Bedroom & F Charge))\n",
        )
        .unwrap();
        let home = Home::generated(11, &arena, &tasks).unwrap();
        let mut p = vin::init();
        vin::set_exact(&mut p, 0.9);
        let tests = test(&p, &home, 400);
        assert_eq!(tests.len(), 1);
        assert_eq!(tests[0].steps, Some(tests[0].optimal));
    }
}
