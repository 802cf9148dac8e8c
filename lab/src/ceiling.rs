//! The ceiling test, a **diagnostic**: can an observation and a network
//! carry a policy to homes they have never seen at all, learning aside?
//!
//! It trains the job's own network (the same observation, encoding and
//! head, without the context) by supervised imitation of the exact optimal
//! actions, from the optimum solver ([`world::q_star`] without shaping), on
//! generated training homes, for every cell and every sub-task of the
//! tasks. Then it rolls the network out greedily on held-out generated
//! homes, from random cells, for every task, normalised by each start's
//! optimum as the greedy tests are (γ^(k − k*)).
//!
//! Imitation is the easiest way to learn a policy: the labels are exact,
//! every state is covered, and nothing is explored or bootstrapped. So an
//! observation whose imitated policy scores below the targets on held-out
//! homes cannot reach them by reinforcement learning either; the fix is in
//! what the network sees and how it is built, not in RL's settings.
//!
//! Nothing here is part of training: it is a measurement, `mqmt diagnose
//! ceiling`.

use std::time::Instant;

use actor::argmax;
use candle_core::{D, DType, Device, Tensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use job::{Setup, TrainConfig};
use ltl::{Arena, SubtaskId, TaskSet};
use net::{QNet, vin};
use serde::{Deserialize, Serialize};
use world::{NUM_ACTIONS, SplitMix64, World, WorldConfig, generate, optimum};

/// Which network a ceiling test trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Trunk {
    /// The job's own network over the job's observation.
    Job,
    /// The value-iteration network over the floor plan ([`net::vin`]).
    Vin,
}

/// What a ceiling test trains and tests.
#[derive(Clone, Debug)]
pub struct CeilingConfig {
    /// Which network.
    pub trunk: Trunk,
    /// The observation and the network (its `learner.model`), as a job's
    /// settings give them; the context is turned off.
    pub train: TrainConfig,
    /// The seeds of the homes it imitates on.
    pub train_layouts: std::ops::Range<u64>,
    /// The seeds of the held-out homes it is tested on.
    pub test_layouts: std::ops::Range<u64>,
    /// Gradient steps.
    pub updates: usize,
    /// Samples a step.
    pub batch: usize,
    /// Adam's step size.
    pub lr: f64,
    /// Random start cells per home and task in the greedy test.
    pub starts: usize,
    /// Seeds the network, the batches and the start cells.
    pub seed: u64,
}

/// A ceiling test's result.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Ceiling {
    /// The observation's features and window.
    pub features: String,
    /// The observation's width (for the floor plan: its cells, on the
    /// first training home).
    pub obs_dim: usize,
    /// The network's trained parameters.
    pub parameters: usize,
    /// Homes imitated on, and held out.
    pub train_layouts: usize,
    /// Held-out homes.
    pub test_layouts: usize,
    /// Gradient steps and their batch.
    pub updates: usize,
    /// Samples a step.
    pub batch: usize,
    /// The share of (cell, sub-task) states whose greedy action is
    /// optimal, on training homes and on held-out ones.
    pub accuracy_train: f64,
    /// The same on held-out homes.
    pub accuracy_test: f64,
    /// The mean normalised return of greedy rollouts, training homes.
    pub normalized_train: f64,
    /// The same on held-out homes: the ceiling.
    pub normalized_test: f64,
    /// The share of those rollouts that finished their task.
    pub success_test: f64,
    /// Milliseconds per gradient step (forward and backward), here.
    pub ms_per_update: f64,
}

/// One home's world, its imitation targets, and its greedy test's
/// starts.
struct Home {
    setup: Setup,
    /// (cell, sub-task, mask of optimal actions), where actions differ.
    states: Vec<(u32, SubtaskId, u8)>,
}

/// Builds a generated home's world and its exact optimal actions.
fn home(seed: u64, arena: &Arena, tasks: &TaskSet, cfg: &TrainConfig) -> anyhow::Result<Home> {
    let map = generate(seed, None)?.map;
    let props = job::setup::layout(&map, arena, tasks);
    let setup = Setup::new(arena.clone(), tasks.clone(), map.clone(), &props, cfg)?;
    // The same world without shaping: its Q̃* ranks moves by the true
    // return alone.
    let mut plain_arena = arena.clone();
    let wcfg = WorldConfig {
        shaping: false,
        gamma: cfg.learner.gamma,
        ..WorldConfig::default()
    };
    let plain = World::new(&map, &mut plain_arena, &tasks.formulas(), &props, &wcfg)?;
    anyhow::ensure!(
        plain.subtasks().num_classes() == setup.world.subtasks().num_classes(),
        "the two worlds of home {seed} disagree on the sub-tasks"
    );
    let q = world::q_star(&plain, 1e-10);
    let classes = plain.subtasks().num_classes();
    let mut states = Vec::new();
    for c in 0..plain.num_cells() as u32 {
        for s in plain.subtasks().ids() {
            let row = &q[(c as usize * classes + s.index()) * NUM_ACTIONS..][..NUM_ACTIONS];
            let best = row.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let worst = row.iter().copied().fold(f64::INFINITY, f64::min);
            if best - worst < 1e-12 {
                continue;
            }
            let mask = (0..NUM_ACTIONS)
                .filter(|&a| row[a] >= best - 1e-12)
                .fold(0u8, |m, a| m | 1 << a);
            states.push((c, s, mask));
        }
    }
    Ok(Home { setup, states })
}

fn homes(
    seeds: std::ops::Range<u64>,
    arena: &Arena,
    tasks: &TaskSet,
    cfg: &TrainConfig,
) -> anyhow::Result<Vec<Home>> {
    seeds.map(|s| home(s, arena, tasks, cfg)).collect()
}

/// −log Σ_{a optimal} softmax(logits)_a, averaged: the probability the
/// network gives the set of optimal actions.
fn set_loss(logits: &Tensor, masks: &Tensor) -> candle_core::Result<Tensor> {
    let lse = |x: &Tensor| -> candle_core::Result<Tensor> {
        let m = x.max_keepdim(D::Minus1)?.detach();
        x.broadcast_sub(&m)?
            .exp()?
            .sum_keepdim(D::Minus1)?
            .log()?
            .add(&m)
    };
    let kept = (logits + masks)?;
    (lse(logits)? - lse(&kept)?)?.mean_all()
}

/// The network's logits for `rows` of (home, cell, sub-task).
fn logits(
    q: &QNet,
    homes: &[Home],
    rows: &[(usize, u32, SubtaskId)],
    x: &mut Vec<f32>,
) -> candle_core::Result<Tensor> {
    x.clear();
    for &(h, c, s) in rows {
        homes[h].setup.push_input(c, s, x);
    }
    let width = x.len() / rows.len().max(1);
    let t = Tensor::from_slice(x, (rows.len(), width), &Device::Cpu)?;
    q.q(&t, None, None)
}

/// The share of `homes`' states (at most `cap` a home) whose greedy
/// action is optimal.
fn accuracy(q: &QNet, homes: &[Home], cap: usize) -> candle_core::Result<f64> {
    let (mut right, mut all) = (0usize, 0usize);
    let mut x = Vec::new();
    for (h, home) in homes.iter().enumerate() {
        let step = (home.states.len() / cap).max(1);
        let picked: Vec<_> = home.states.iter().step_by(step).collect();
        for chunk in picked.chunks(1024) {
            let rows: Vec<_> = chunk.iter().map(|&&(c, s, _)| (h, c, s)).collect();
            let out = logits(q, homes, &rows, &mut x)?.to_vec2::<f32>()?;
            for (row, &&(_, _, mask)) in out.iter().zip(chunk) {
                right += (mask >> argmax(row) & 1) as usize;
                all += 1;
            }
        }
    }
    Ok(right as f64 / all.max(1) as f64)
}

/// Greedy rollouts on every home, for every task from `starts` random
/// cells: the mean of γ^(k − k*) (0 when not finished within 2k* + 20
/// moves) and the share finished.
fn rollouts<E>(
    homes: &[Home],
    starts: usize,
    gamma: f64,
    draw: &mut SplitMix64,
    mut act: impl FnMut(usize, &[(u32, SubtaskId)]) -> Result<Vec<usize>, E>,
) -> Result<(f64, f64), E> {
    let (mut score, mut finished, mut count) = (0.0, 0usize, 0usize);
    for (h, home) in homes.iter().enumerate() {
        let w = &home.setup.world;
        // (cell, sub-task, optimum, moves, task finished or failed).
        let mut runs: Vec<(u32, SubtaskId, usize, usize, Option<bool>)> = Vec::new();
        for task in 0..home.setup.tasks.len() {
            let mut made = 0;
            while made < starts {
                let c = draw.below(w.num_cells()) as u32;
                let s = w.initial_subtask(task, c);
                let Some(best) = optimum(w, task, c) else {
                    continue;
                };
                if s.is_terminal() || best.steps == 0 {
                    continue;
                }
                runs.push((c, s, best.steps, 0, None));
                made += 1;
            }
        }
        loop {
            let live: Vec<usize> = (0..runs.len()).filter(|&i| runs[i].4.is_none()).collect();
            if live.is_empty() {
                break;
            }
            let rows: Vec<_> = live.iter().map(|&i| (runs[i].0, runs[i].1)).collect();
            let actions = act(h, &rows)?;
            for (&i, &a) in live.iter().zip(&actions) {
                let r = &mut runs[i];
                let next = w.next_cell(r.0, a);
                r.1 = w.subtasks().step(r.1, w.label(next));
                r.0 = next;
                r.3 += 1;
                if r.1 == SubtaskId::TRUE {
                    r.4 = Some(true);
                } else if r.1.is_terminal() || r.3 >= 2 * r.2 + 20 {
                    r.4 = Some(false);
                }
            }
        }
        for r in &runs {
            count += 1;
            if r.4 == Some(true) {
                finished += 1;
                score += gamma.powi(r.3 as i32 - r.2 as i32);
            }
        }
    }
    let n = count.max(1) as f64;
    Ok((score / n, finished as f64 / n))
}

/// Trains the job's network `q` (its variables `vars`) by imitation on
/// `train_homes`; returns the milliseconds a step took.
fn imitate(
    q: &QNet,
    vars: &VarMap,
    train_homes: &[Home],
    cfg: &CeilingConfig,
    draw: &mut SplitMix64,
) -> anyhow::Result<f64> {
    let mut opt = candle_nn::AdamW::new(
        vars.all_vars(),
        candle_nn::ParamsAdamW {
            lr: cfg.lr,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let pool: Vec<(usize, usize)> = train_homes
        .iter()
        .enumerate()
        .flat_map(|(h, home)| (0..home.states.len()).map(move |i| (h, i)))
        .collect();
    let (mut x, mut masks) = (Vec::new(), Vec::new());
    let clock = Instant::now();
    for step in 0..cfg.updates {
        let mut rows = Vec::with_capacity(cfg.batch);
        masks.clear();
        for _ in 0..cfg.batch {
            let (h, i) = pool[draw.below(pool.len())];
            let (c, s, mask) = train_homes[h].states[i];
            rows.push((h, c, s));
            masks.extend((0..NUM_ACTIONS).map(|a| if mask >> a & 1 == 1 { 0.0 } else { -1e9f32 }));
        }
        let out = logits(q, train_homes, &rows, &mut x)?;
        let m = Tensor::from_slice(&masks, (cfg.batch, NUM_ACTIONS), &Device::Cpu)?;
        let loss = set_loss(&out, &m)?;
        opt.backward_step(&loss)?;
        if (step + 1) % 1000 == 0 {
            tracing::info!(
                "ceiling: step {} of {}, loss {:.4}",
                step + 1,
                cfg.updates,
                loss.to_scalar::<f32>()?
            );
        }
    }
    Ok(clock.elapsed().as_secs_f64() * 1e3 / cfg.updates.max(1) as f64)
}

/// The network's greedy actions on `homes`.
fn greedy<'a>(
    q: &'a QNet,
    homes: &'a [Home],
) -> impl FnMut(usize, &[(u32, SubtaskId)]) -> candle_core::Result<Vec<usize>> + 'a {
    let mut x = Vec::new();
    move |h, rows| {
        let rows: Vec<_> = rows.iter().map(|&(c, s)| (h, c, s)).collect();
        let out = logits(q, homes, &rows, &mut x)?.to_vec2::<f32>()?;
        Ok(out.iter().map(|r| argmax(r)).collect())
    }
}

/// Runs the ceiling test of `cfg` for `tasks`.
pub fn run(arena: &Arena, tasks: &TaskSet, cfg: &CeilingConfig) -> anyhow::Result<Ceiling> {
    if cfg.trunk == Trunk::Vin {
        return run_vin(arena, tasks, cfg);
    }
    let mut train = cfg.train.clone();
    train.learner.model.context_len = 0;
    let started = Instant::now();
    let train_homes = homes(cfg.train_layouts.clone(), arena, tasks, &train)?;
    let test_homes = homes(cfg.test_layouts.clone(), arena, tasks, &train)?;
    tracing::info!(
        "ceiling: {} training and {} held-out homes built in {:.1} s",
        train_homes.len(),
        test_homes.len(),
        started.elapsed().as_secs_f64()
    );
    let dims = train_homes[0].setup.dims();
    let vars = VarMap::new();
    let q = QNet::new(
        dims,
        &train.learner.model,
        VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu),
    )?;
    net::vars::seed(&vars, train.learner.model.context_dim, cfg.seed)?;
    let parameters = vars.all_vars().iter().map(|v| v.elem_count()).sum();
    let mut draw = SplitMix64(cfg.seed ^ 0xce11);
    let ms_per_update = imitate(&q, &vars, &train_homes, cfg, &mut draw)?;
    let gamma = train.metric_gamma;
    let (normalized_train, _) = rollouts(
        &train_homes,
        cfg.starts,
        gamma,
        &mut draw,
        greedy(&q, &train_homes),
    )?;
    let (normalized_test, success_test) = rollouts(
        &test_homes,
        cfg.starts,
        gamma,
        &mut draw,
        greedy(&q, &test_homes),
    )?;
    Ok(Ceiling {
        features: format!("{:?} window {}", train.features, train.window).to_lowercase(),
        obs_dim: dims.obs,
        parameters,
        train_layouts: train_homes.len(),
        test_layouts: test_homes.len(),
        updates: cfg.updates,
        batch: cfg.batch,
        accuracy_train: accuracy(&q, &train_homes, 2_000)?,
        accuracy_test: accuracy(&q, &test_homes, 2_000)?,
        normalized_train,
        normalized_test,
        success_test,
        ms_per_update,
    })
}

/// The most value-iteration steps a sub-task gets, and when its values
/// have settled.
const VIN_ITERATIONS: usize = 160;
const VIN_TOLERANCE: f32 = 1e-5;
/// Homes a VIN step learns from.
const VIN_HOMES_PER_STEP: usize = 2;

/// log Σ_{a in mask} e^{l_a}.
fn lse(l: &[f32], mask: u8) -> f32 {
    let m = (0..l.len())
        .filter(|&a| mask >> a & 1 == 1)
        .map(|a| l[a])
        .fold(f32::NEG_INFINITY, f32::max);
    let sum: f32 = (0..l.len())
        .filter(|&a| mask >> a & 1 == 1)
        .map(|a| (l[a] - m).exp())
        .sum();
    m + sum.ln()
}

/// The softmax of `l` over the actions in `mask` (0 outside it).
fn softmax(l: &[f32], mask: u8) -> Vec<f32> {
    let z = lse(l, mask);
    (0..l.len())
        .map(|a| {
            if mask >> a & 1 == 1 {
                (l[a] - z).exp()
            } else {
                0.0
            }
        })
        .collect()
}

/// The ceiling test of the value-iteration network.
fn run_vin(arena: &Arena, tasks: &TaskSet, cfg: &CeilingConfig) -> anyhow::Result<Ceiling> {
    let started = Instant::now();
    let train_homes = homes(cfg.train_layouts.clone(), arena, tasks, &cfg.train)?;
    let test_homes = homes(cfg.test_layouts.clone(), arena, tasks, &cfg.train)?;
    let layouts = |homes: &[Home]| -> anyhow::Result<Vec<vin::Layout>> {
        homes
            .iter()
            .map(|h| learner::planning::layout_of(&h.setup.world).map_err(anyhow::Error::msg))
            .collect()
    };
    let (train_layouts, test_layouts) = (layouts(&train_homes)?, layouts(&test_homes)?);
    tracing::info!(
        "ceiling: {} training and {} held-out homes built in {:.1} s",
        train_homes.len(),
        test_homes.len(),
        started.elapsed().as_secs_f64()
    );
    let mut draw = SplitMix64(cfg.seed ^ 0xce11);
    let (params, ms_per_update) = imitate_vin(&train_homes, &train_layouts, cfg, &mut draw);
    let gamma = cfg.train.metric_gamma;
    let train_scores = vin_scores(
        &params,
        &train_homes,
        &train_layouts,
        cfg.starts,
        gamma,
        &mut draw,
    );
    let test_scores = vin_scores(
        &params,
        &test_homes,
        &test_layouts,
        cfg.starts,
        gamma,
        &mut draw,
    );
    tracing::info!(
        "ceiling: learned discount {:.4}, readout scale {:.2}",
        1.0 / (1.0 + (-params[vin::PARAMS - 2]).exp()),
        vin::scale(&params)
    );
    Ok(Ceiling {
        features: "floor plan (value-iteration network)".into(),
        obs_dim: train_layouts[0].cells,
        parameters: params.len(),
        train_layouts: train_homes.len(),
        test_layouts: test_homes.len(),
        updates: cfg.updates,
        batch: cfg.batch,
        accuracy_train: train_scores.0,
        accuracy_test: test_scores.0,
        normalized_train: train_scores.1,
        normalized_test: test_scores.1,
        success_test: test_scores.2,
        ms_per_update,
    })
}

/// Trains the VIN by imitation on `homes`: its parameters, and the
/// milliseconds a step took.
fn imitate_vin(
    train_homes: &[Home],
    train_layouts: &[vin::Layout],
    cfg: &CeilingConfig,
    draw: &mut SplitMix64,
) -> (Vec<f32>, f64) {
    let mut params = vin::init();
    let mut adam = vin::FlatAdam::new(params.len(), cfg.lr as f32);
    let clock = Instant::now();
    let per_home = (cfg.batch / VIN_HOMES_PER_STEP).max(1);
    for step in 0..cfg.updates {
        let mut grads = vec![0.0f32; params.len()];
        let mut loss = 0.0f64;
        let scale = vin::scale(&params);
        let mut dscale = 0.0f32;
        for _ in 0..VIN_HOMES_PER_STEP {
            let h = draw.below(train_homes.len());
            let (home, layout) = (&train_homes[h], &train_layouts[h]);
            let plan = vin::forward(&params, layout, VIN_ITERATIONS, VIN_TOLERANCE);
            let mut gq = vec![0.0f32; plan.q.len()];
            let weight = 1.0 / (per_home * VIN_HOMES_PER_STEP) as f32;
            for _ in 0..per_home {
                let (c, s, mask) = home.states[draw.below(home.states.len())];
                let at = (s.index() * layout.cells + c as usize) * NUM_ACTIONS;
                let q = &plan.q[at..at + NUM_ACTIONS];
                let l: Vec<f32> = q.iter().map(|&v| scale * v).collect();
                let (all, opt) = (softmax(&l, 0b1111), softmax(&l, mask));
                loss += (lse(&l, 0b1111) - lse(&l, mask)) as f64;
                for a in 0..NUM_ACTIONS {
                    let g = weight * (all[a] - opt[a]);
                    gq[at + a] += g * scale;
                    dscale += g * q[a];
                }
            }
            vin::backward(&params, layout, &plan, &gq, &mut grads);
        }
        grads[vin::PARAMS - 1] += dscale * scale;
        adam.step(&mut params, &grads);
        if (step + 1) % 50 == 0 {
            tracing::info!(
                "ceiling: step {} of {}, loss {:.4}",
                step + 1,
                cfg.updates,
                loss / (per_home * VIN_HOMES_PER_STEP) as f64
            );
        }
    }
    let ms_per_update = clock.elapsed().as_secs_f64() * 1e3 / cfg.updates.max(1) as f64;
    (params, ms_per_update)
}

/// The VIN's share of optimal actions over `homes`' states, and its
/// greedy rollouts' mean normalised return and share finished.
fn vin_scores(
    params: &[f32],
    homes: &[Home],
    layouts: &[vin::Layout],
    starts: usize,
    gamma: f64,
    draw: &mut SplitMix64,
) -> (f64, f64, f64) {
    let plans: Vec<vin::Plan> = layouts
        .iter()
        .map(|l| vin::forward(params, l, VIN_ITERATIONS, VIN_TOLERANCE))
        .collect();
    let act = |h: usize, c: u32, s: SubtaskId| {
        let at = (s.index() * layouts[h].cells + c as usize) * NUM_ACTIONS;
        argmax(&plans[h].q[at..at + NUM_ACTIONS])
    };
    let (mut right, mut all) = (0usize, 0usize);
    for (h, home) in homes.iter().enumerate() {
        for &(c, s, mask) in &home.states {
            right += (mask >> act(h, c, s) & 1) as usize;
            all += 1;
        }
    }
    let greedy =
        |h: usize, rows: &[(u32, SubtaskId)]| -> Result<Vec<usize>, std::convert::Infallible> {
            Ok(rows.iter().map(|&(c, s)| act(h, c, s)).collect())
        };
    let Ok((normalized, finished)) = rollouts(homes, starts, gamma, draw, greedy);
    (right as f64 / all.max(1) as f64, normalized, finished)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The exact optimal actions score 1 in the greedy test, and a policy
    /// that always moves up scores nearly nothing: the test measures what
    /// it says.
    #[test]
    fn the_optimal_policy_scores_one_and_a_fixed_move_does_not() {
        let (_, arena, tasks) = crate::home::training_world();
        let cfg = TrainConfig::default();
        let homes = homes(3..5, &arena, &tasks, &cfg).unwrap();
        let q: Vec<Vec<f64>> = homes
            .iter()
            .map(|h| {
                let mut a = arena.clone();
                let wcfg = WorldConfig {
                    shaping: false,
                    ..WorldConfig::default()
                };
                let w = World::new(
                    &h.setup.map,
                    &mut a,
                    &tasks.formulas(),
                    h.setup.world.props(),
                    &wcfg,
                )
                .unwrap();
                world::q_star(&w, 1e-10)
            })
            .collect();
        let classes = homes[0].setup.world.subtasks().num_classes();
        let oracle = |h: usize, rows: &[(u32, SubtaskId)]| -> Result<Vec<usize>, ()> {
            Ok(rows
                .iter()
                .map(|&(c, s)| {
                    let row =
                        &q[h][(c as usize * classes + s.index()) * NUM_ACTIONS..][..NUM_ACTIONS];
                    let r: Vec<f32> = row.iter().map(|&v| v as f32).collect();
                    argmax(&r)
                })
                .collect())
        };
        let (score, done) = rollouts(&homes, 3, 0.9, &mut SplitMix64(1), oracle).unwrap();
        assert!((score - 1.0).abs() < 1e-9 && done == 1.0, "{score} {done}");
        let up = |_: usize, rows: &[(u32, SubtaskId)]| -> Result<Vec<usize>, ()> {
            Ok(vec![0; rows.len()])
        };
        let (score, _) = rollouts(&homes, 3, 0.9, &mut SplitMix64(1), up).unwrap();
        assert!(score < 0.1, "{score}");
    }
}
