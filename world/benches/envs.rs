//! Batched stepping with observations: E = 1 and E = 256 environments on
//! LPOPL craft map 0 with the interleaving suite, random actions, slip 0.1.

#![allow(missing_docs)]

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use ltl::{Arena, TaskSet};
use world::{EnvConfig, Envs, Features, GridMap, Steps, World, WorldConfig, feature_props};

fn world(features: Features) -> World {
    let map = GridMap::parse(
        "map_0",
        include_str!("../../data/lpopl-craft/maps/map_0.txt"),
    )
    .unwrap();
    let mut arena = Arena::new();
    let set = TaskSet::parse(
        &mut arena,
        "int",
        include_str!("../../data/lpopl-craft/interleaving.ltl"),
    )
    .unwrap();
    let tasks = set.formulas();
    let props = feature_props(&map, &arena, &tasks);
    let cfg = WorldConfig {
        features,
        ..Default::default()
    };
    World::new(&map, &mut arena, &tasks, &props, &cfg).unwrap()
}

fn stepping(c: &mut Criterion) {
    const STEPS: usize = 1024;
    for features in [Features::Sensor, Features::Planner, Features::Lpopl] {
        let w = world(features);
        let mut group = c.benchmark_group(format!("env_step_obs_{features:?}").to_lowercase());
        for e in [1usize, 256] {
            let cfg = EnvConfig {
                slip: 0.1,
                ..Default::default()
            };
            let mut envs = Envs::new(&w, e, 9, 1, cfg);
            let mut x = 12345u64;
            let actions: Vec<Vec<u8>> = (0..STEPS)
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
            let mut out = Steps::default();
            let mut obs = Vec::new();
            group.throughput(Throughput::Elements((STEPS * e) as u64));
            group.bench_function(format!("E={e}"), |b| {
                b.iter(|| {
                    for a in &actions {
                        envs.step(&w, a, &mut out);
                        envs.observe(&w, &mut obs);
                    }
                    black_box((&out.shaped, &obs));
                })
            });
        }
        group.finish();
    }
}

criterion_group!(benches, stepping);
criterion_main!(benches);
