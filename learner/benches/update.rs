//! Learner speed: one simultaneous sub-task double-DQN update on a full
//! ring of real observations, for
//!
//! - the default network (sensor features, the FiLM head, 2×256, context
//!   8) on LPOPL's craft shapes (craft map 0, sequence suite: 32
//!   transitions × 27 sub-tasks; also without the context) and on the home
//!   world's (64 × 21, the default batch);
//! - an LPOPL-like network (LPOPL's features, 3×64, plain head, no
//!   context) at 32 × 27,
//!
//! - the value-iteration network's update on two generated homes
//!   (`bench_vin`),
//!
//! each next to an sgemm of its trunk's layer shapes (transitions × in →
//! out, forward only) in the same run. The printed line gives the update's
//! GFLOP/s from the layer shapes (`flops_per_update`: forward 2·rows·in·out
//! per layer, backward twice that) and its share of the sgemm's rate. The
//! count is nominal, the dense unfactored update's: the factored update of
//! the sensor cases does a fraction of it (sparse inputs, shared GRU
//! windows), so its share can pass 100 %.
//!
//! It runs as `mqmt`'s processes do: one compute thread, and glibc's
//! allocator keeping freed memory. A long-running `mqmt` gets the latter by
//! itself (glibc raises its mmap threshold as large blocks are freed:
//! `mqmt bench` measures the update at the rate this bench gives with the
//! setting); this process did not, and spent a fifth of each update in
//! page faults (18.9 ms an update on craft shapes against 8.2 ms).
//! Both are read at start-up, so the bench starts itself again with them
//! set unless they already are.

#![allow(missing_docs)]

use std::hint::black_box;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use criterion::{Criterion, criterion_group};
use job::{LearnerConfig, Setup, TrainConfig, layout};
use learner::{Learner, Tables};
use net::{Head, ModelConfig, QNet};
use replay::{Ring, Transition};
use world::{Features, GridMap, NUM_ACTIONS};

struct Case {
    name: &'static str,
    map: &'static str,
    tasks: &'static str,
    cfg: TrainConfig,
}

fn craft(cfg: TrainConfig) -> TrainConfig {
    TrainConfig {
        learner: LearnerConfig {
            batch_size: 32,
            ..cfg.learner
        },
        ..cfg
    }
}

fn cases() -> Vec<Case> {
    let craft_map = include_str!("../../data/lpopl-craft/maps/map_0.txt");
    let sequence = include_str!("../../data/lpopl-craft/sequence.ltl");
    vec![
        Case {
            name: "sensor_craft_32x27",
            map: craft_map,
            tasks: sequence,
            cfg: craft(TrainConfig::default()),
        },
        // What the context GRU costs.
        Case {
            name: "sensor_craft_32x27_no_context",
            map: craft_map,
            tasks: sequence,
            cfg: craft(TrainConfig {
                learner: LearnerConfig {
                    model: ModelConfig {
                        context_len: 0,
                        context_dim: 0,
                        ..ModelConfig::default()
                    },
                    ..LearnerConfig::default()
                },
                ..TrainConfig::default()
            }),
        },
        Case {
            name: "sensor_home_64x21",
            map: include_str!("../../maps/home-21.map"),
            tasks: include_str!("../../tasks/home-sequential-train.ltl"),
            cfg: TrainConfig::default(),
        },
        Case {
            name: "lpopl_3x64_craft_32x27",
            map: craft_map,
            tasks: sequence,
            cfg: craft(TrainConfig {
                features: Features::Lpopl,
                learner: LearnerConfig {
                    model: ModelConfig {
                        hidden: vec![64, 64, 64],
                        context_len: 0,
                        context_dim: 0,
                        head: Head::Plain,
                        ..ModelConfig::default()
                    },
                    ..LearnerConfig::default()
                },
                ..TrainConfig::default()
            }),
        },
    ]
}

/// A ring of 4,096 transitions between the map's open cells, in episodes
/// of 50, with every label of the alphabet.
fn ring(setup: &Setup) -> Ring {
    let cells = setup.world.num_cells() as u64;
    let labels = setup.world.subtasks().alphabet().len() as u64;
    let classes = setup.world.subtasks().num_classes() as u64;
    let mut ring = Ring::new(4096);
    for i in 0..4096u64 {
        ring.push(&Transition {
            episode: (i / 50) as u32,
            cell: (i * 7919 % cells) as u32,
            next_cell: ((i * 7919 + 1) % cells) as u32,
            subtask: (i % classes) as u32,
            root: (i % classes) as u32,
            reward: 0.0,
            next_label: (i * 31 % labels) as u16,
            action: (i % NUM_ACTIONS as u64) as u8,
            flags: Transition::flags(false, i % 50 == 49),
        });
    }
    ring
}

/// Seconds per call of `f`, over `n` calls.
fn per_call(n: usize, mut f: impl FnMut()) -> f64 {
    let t = Instant::now();
    for _ in 0..n {
        f();
    }
    t.elapsed().as_secs_f64() / n as f64
}

fn bench(c: &mut Criterion) {
    for case in cases() {
        let map = GridMap::parse("map", case.map).unwrap();
        let mut arena = ltl::Arena::new();
        let tasks = ltl::TaskSet::parse(&mut arena, "tasks", case.tasks).unwrap();
        let props = layout(&map, &arena, &tasks);
        let setup = Setup::new(arena, tasks, map, &props, &case.cfg).unwrap();
        let tables = Tables::of(&setup);
        let ring = ring(&setup);
        let dims = setup.dims();
        let model = &case.cfg.learner.model;
        let batch = case.cfg.learner.batch_size;
        let mut learner = Learner::new(dims, case.cfg.learner.clone(), 1).unwrap();
        let rows = batch * setup.world.subtasks().count();
        let flops = net::flops_per_update(dims, model, rows, batch);
        c.bench_function(&format!("update/{}", case.name), |b| {
            b.iter(|| black_box(learner.update(&ring, &tables).unwrap()))
        });
        let per = per_call(100, || {
            learner.update(&ring, &tables).unwrap();
        });
        // The trunk's layers, once per transition under the FiLM head and
        // once per row under the others.
        let trunk_rows = if model.head == Head::Film {
            batch
        } else {
            rows
        };
        let mut width = QNet::input_width(&dims, model);
        let (mut gemm_flops, mut gemm_secs) = (0.0, 0.0);
        for &out in &model.hidden {
            let a = Tensor::ones((trunk_rows, width), DType::F32, &Device::Cpu).unwrap();
            let w = Tensor::ones((width, out), DType::F32, &Device::Cpu).unwrap();
            gemm_secs += per_call(200, || {
                black_box(a.matmul(&w).unwrap());
            });
            gemm_flops += 2.0 * (trunk_rows * width * out) as f64;
            width = out;
        }
        let (rate, gemm_rate) = (flops / per / 1e9, gemm_flops / gemm_secs / 1e9);
        println!(
            "{}: {batch} transitions × {} sub-tasks, {:.2} ms/update = {:.0} updates/s, \
             {rate:.2} GFLOP/s; sgemm of the trunk ({trunk_rows} rows, {:?}): \
             {gemm_rate:.2} GFLOP/s; {:.0} % of it",
            case.name,
            setup.world.subtasks().count(),
            per * 1e3,
            1.0 / per,
            model.hidden,
            100.0 * rate / gemm_rate,
        );
    }
}

/// The value-iteration network's update ([`learner::planning`]) on two
/// generated homes (seeds 0 and 1, the sequential training tasks), each
/// planned by the online and the target parameters and back-propagated
/// once, with the exact model's parameters (a trained network's
/// iteration counts; the untrained one settles sooner). Beside it, an
/// sgemm of the iteration's own shape, (cells × 9) · (9 × 4), as many
/// times as the update iterates.
fn bench_vin(c: &mut Criterion) {
    use learner::planning::{self, Home};
    let mut arena = ltl::Arena::new();
    let text = include_str!("../../tasks/home-sequential-train.ltl");
    let tasks = ltl::TaskSet::parse(&mut arena, "tasks", text).unwrap();
    let homes: Vec<Home> = (0..2)
        .map(|s| Home::generated(s, &arena, &tasks).unwrap())
        .collect();
    let mut params = net::vin::init();
    net::vin::set_exact(&mut params, 0.9);
    let update = |params: &[f32]| {
        let mut grads = vec![0.0f32; params.len()];
        let mut steps = 0;
        for home in &homes {
            let online = planning::plan(params, home);
            let target = planning::plan(params, home);
            let gq = vec![1e-3f32; online.q.len()];
            net::vin::backward(params, &home.layout, &online, &gq, &mut grads);
            steps += home.layout.cells
                * (online.iterations(&home.layout) + target.iterations(&home.layout));
        }
        (grads, steps)
    };
    c.bench_function("update/vin-2-homes", |b| {
        b.iter(|| black_box(update(&params)))
    });
    let per = per_call(10, || {
        black_box(update(&params));
    });
    // Forward passes' cell-steps of real sub-tasks (padding lanes do not
    // count); the backward pass does about twice a forward's work (the
    // model's and the values' gradients), once per home.
    let (_, cell_steps) = update(&params);
    let flops = 2.0 * (cell_steps * net::vin::FLOPS_PER_CELL_STEP) as f64;
    let cells = homes[0].layout.cells;
    let a = Tensor::ones((cells, 9), DType::F32, &Device::Cpu).unwrap();
    let w = Tensor::ones((9, NUM_ACTIONS), DType::F32, &Device::Cpu).unwrap();
    let gemm = per_call(2_000, || {
        black_box(a.matmul(&w).unwrap());
    });
    let gemm_rate = 2.0 * (cells * 9 * NUM_ACTIONS) as f64 / gemm / 1e9;
    let rate = flops / per / 1e9;
    println!(
        "vin-2-homes: {:.2} ms/update = {:.1} updates/s, {} cell-steps, {rate:.2} GFLOP/s; \
         sgemm ({cells} × 9) · (9 × 4): {gemm_rate:.2} GFLOP/s; {:.0} % of it",
        per * 1e3,
        1.0 / per,
        cell_steps,
        100.0 * rate / gemm_rate
    );
}

criterion_group!(benches, bench, bench_vin);

fn main() {
    let malloc = (
        "GLIBC_TUNABLES",
        "glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=1073741824",
    );
    if let Some(err) =
        learner::startup::restart_with_defaults(&[learner::startup::ONE_COMPUTE_THREAD, malloc])
    {
        panic!("could not start the bench again: {err}");
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}
