//! The measurements made inside this process: environment steps, one
//! actor's acting, and the learner's update beside an sgemm.

use std::time::Instant;

use actor::Acting;
use anyhow::Result;
use candle_core::{Device, Tensor};
use job::{Setup, TrainConfig};
use learner::{Inputs, Learner, Net, Tables};
use net::{QNet, flops_per_update};
use replay::Ring;
use world::{EnvConfig, Envs, Steps};

/// Batched environment steps with observations per second (E = 256, one
/// thread).
pub fn env_rate(setup: &Setup, steps: usize) -> f64 {
    let e = 256;
    let mut envs = Envs::new(
        &setup.world,
        e,
        0,
        9,
        EnvConfig {
            slip: 0.1,
            ..EnvConfig::default()
        },
    );
    let mut x = 12345u64;
    let actions: Vec<Vec<u8>> = (0..64)
        .map(|_| {
            (0..e)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    (x % 4) as u8
                })
                .collect()
        })
        .collect();
    let (mut out, mut obs) = (Steps::default(), Vec::new());
    let rounds = (steps / e).max(64);
    let start = Instant::now();
    for r in 0..rounds {
        envs.step(&setup.world, &actions[r % actions.len()], &mut out);
        envs.observe(&setup.world, &mut obs);
    }
    std::hint::black_box((&out.shaped, &obs));
    (rounds * e) as f64 / start.elapsed().as_secs_f64()
}

/// One actor's ε-greedy steps per second with the default network.
pub fn actor_rate(setup: &Setup, cfg: &TrainConfig, acts: usize) -> Result<f64> {
    let learner = Learner::new(setup.dims(), cfg.learner.clone(), 1)?;
    let mut acting = Acting::new(&setup.world, setup.tasks.len(), &cfg.acting(), 1, 1);
    let context = cfg.learner.model.context_len + 1;
    let mut ring = Ring::new((cfg.envs * context * 4).max(64));
    let mut inputs = Inputs::default();
    let mut net = Net {
        setup,
        learner: &learner,
        inputs: &mut inputs,
    };
    let start = Instant::now();
    for _ in 0..acts {
        acting.act(&setup.world, &mut net, &mut ring, 0.1, &mut |_| {})?;
    }
    Ok((acts * cfg.envs) as f64 / start.elapsed().as_secs_f64())
}

/// Updates per second, achieved GFLOP/s and the sgemm GFLOP/s of the
/// first layer's shape, on a replay filled by acting.
pub fn learner_rates(setup: &Setup, cfg: &TrainConfig, updates: usize) -> Result<[f64; 3]> {
    let mut learner = Learner::new(setup.dims(), cfg.learner.clone(), 1)?;
    let mut acting = Acting::new(&setup.world, setup.tasks.len(), &cfg.acting(), 2, 2);
    let mut ring = Ring::new(4096);
    let mut inputs = Inputs::default();
    for _ in 0..4096 / cfg.envs {
        let mut net = Net {
            setup,
            learner: &learner,
            inputs: &mut inputs,
        };
        acting.act(&setup.world, &mut net, &mut ring, 1.0, &mut |_| {})?;
    }
    let tables = Tables::of(setup);
    // One untimed update: candle allocates its buffers.
    learner.update(&ring, &tables)?;
    let start = Instant::now();
    for _ in 0..updates {
        learner.update(&ring, &tables)?;
    }
    let per = start.elapsed().as_secs_f64() / updates as f64;
    let dims = setup.dims();
    let model = &cfg.learner.model;
    let rows = cfg.learner.batch_size * setup.world.subtasks().count();
    let flops = flops_per_update(dims, model, rows, cfg.learner.batch_size);
    let (k, m) = (QNet::input_width(&dims, model), model.hidden[0]);
    let dev = Device::Cpu;
    let a = Tensor::ones((rows, k), candle_core::DType::F32, &dev)?;
    let w = Tensor::ones((k, m), candle_core::DType::F32, &dev)?;
    let n = (updates * 10).max(50);
    a.matmul(&w)?;
    let start = Instant::now();
    for _ in 0..n {
        std::hint::black_box(a.matmul(&w)?);
    }
    let gemm = start.elapsed().as_secs_f64() / n as f64;
    Ok([
        1.0 / per,
        flops / per / 1e9,
        2.0 * (rows * k * m) as f64 / gemm / 1e9,
    ])
}
