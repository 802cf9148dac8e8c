//! Learner speed: one simultaneous sub-task double-DQN update on a full
//! ring, for the default network (2×128, context 8) on the home world's
//! shapes (64 features, 21 sub-tasks) and LPOPL's (3×64, no context, 27
//! sub-tasks), next to a plain f32 matrix multiply of the first hidden
//! layer's shape. Achieved GFLOP/s is printed from the layer shapes
//! (forward = 2·rows·in·out per layer; backward counted as twice forward).

#![allow(missing_docs)]

use std::hint::black_box;
use std::time::Instant;

use candle_core::{Device, Tensor};
use criterion::{Criterion, criterion_group, criterion_main};
use learner::{
    Encoding, Head, Learner, LearnerConfig, ModelConfig, MoveValues, QNet, Tables, encoding_dim,
    flops_per_update,
};
use ltl::{Alphabet, Arena, Shaping, Subtasks};
use replay::{Features, Ring, Transition};

struct Case {
    name: &'static str,
    obs: usize,
    moves: Option<MoveValues>,
    tasks: &'static str,
    model: ModelConfig,
}

fn bench(c: &mut Criterion) {
    let cases = [
        Case {
            name: "default_home",
            obs: 320,
            // The home world's layout: 24 window flags, 8 blocks of 5, then
            // 8 × 8 route blocks of 4.
            moves: Some(MoveValues {
                offset: 24,
                props: 8,
                stride: 5,
                lead: 1,
                gains: 321,
                routes: Some(64),
                chains: 0,
                sensed: None,
            }),
            tasks: include_str!("../../tasks/home-sequential-train.ltl"),
            model: ModelConfig::default(),
        },
        Case {
            name: "lpopl_3x64",
            moves: None,
            obs: 64,
            tasks: include_str!("../../data/lpopl-craft/sequence.ltl"),
            model: ModelConfig {
                hidden: vec![64, 64, 64],
                context_len: 0,
                context_dim: 0,
                head: Head::Plain,
                residual: false,
                gate_inputs: Default::default(),
                signed: false,
                chain_max: true,
                chain_weights: learner::ChainWeights::Shared,
                sensed: false,
                film_hidden: 64,
                joint: vec![],
            },
        },
    ];
    for case in cases {
        let mut arena = Arena::new();
        let set = ltl::TaskSet::parse(&mut arena, "t", case.tasks).unwrap();
        let props: Vec<_> = arena.props().collect();
        let alphabet = Alphabet::singletons(props.clone());
        let st = Subtasks::build(&mut arena, &set.formulas(), &alphabet, 10_000).unwrap();
        let sh = Shaping::new(&st, 0.9);
        let names: Vec<String> = props
            .iter()
            .map(|&p| arena.prop_name(p).to_string())
            .collect();
        let enc = Encoding::for_props(&st, &sh, &arena, &names, 2);
        assert_eq!(enc.dim(), encoding_dim(props.len(), 2));
        // A cell per transition, each sensing its own features.
        let table: Vec<f32> = (0..4096 * case.obs)
            .map(|j| (((j / case.obs) * 31 + j % case.obs) % 17) as f32 / 17.0)
            .collect();
        let tables = Tables {
            subtasks: &st,
            shaping: &sh,
            encoding: &enc,
            chains: None,
            compact: false,
            features: Features::new(case.obs, &table),
        };
        let mut ring = Ring::new(4096);
        for i in 0..4096u64 {
            ring.push(&Transition {
                episode: (i / 50) as u32,
                cell: i as u32,
                next_cell: i as u32,
                next_label: (i % alphabet.len() as u64) as u16,
                action: (i % 4) as u8,
                flags: Transition::flags(false, i % 50 == 49),
                ..Transition::default()
            });
        }
        let dims = learner::Dims {
            obs: case.obs,
            enc: enc.dim(),
            actions: 4,
            moves: case.moves,
        };
        let cfg = LearnerConfig {
            model: case.model.clone(),
            ..Default::default()
        };
        let mut learner = Learner::new(dims, cfg, 1).unwrap();
        let rows = 32 * st.count();
        let flops = flops_per_update(dims, &case.model, rows, 32);
        c.bench_function(&format!("update/{}", case.name), |b| {
            b.iter(|| black_box(learner.update(&ring, &tables).unwrap()))
        });
        // A direct timing for the GFLOP/s line.
        let n = 200;
        let t = Instant::now();
        for _ in 0..n {
            learner.update(&ring, &tables).unwrap();
        }
        let per = t.elapsed().as_secs_f64() / n as f64;
        // sgemm of the first layer's shape: rows × in → hidden.
        let (k, m) = (QNet::input_width(&dims, &case.model), case.model.hidden[0]);
        let a = Tensor::ones((rows, k), candle_core::DType::F32, &Device::Cpu).unwrap();
        let w = Tensor::ones((k, m), candle_core::DType::F32, &Device::Cpu).unwrap();
        let t = Instant::now();
        for _ in 0..n {
            black_box(a.matmul(&w).unwrap());
        }
        let gemm = t.elapsed().as_secs_f64() / n as f64;
        println!(
            "{}: {} rows, {:.2} ms/update = {:.0} updates/s, {:.2} GFLOP/s; sgemm {rows}×{k}×{m}: {:.2} GFLOP/s",
            case.name,
            rows,
            per * 1e3,
            1.0 / per,
            flops / per / 1e9,
            2.0 * (rows * k * m) as f64 / gemm / 1e9
        );
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
