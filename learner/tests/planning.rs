//! The value-iteration network learns by Q-learning on a few generated
//! homes to act on homes it has never seen, well above its untrained
//! floor.

use learner::planning::{self, Home, Layouts, PlanConfig, Start};

#[test]
fn a_short_run_on_ten_homes_carries_to_held_out_homes() {
    let mut arena = ltl::Arena::new();
    let text =
        "reach: F Kitchen\nserve: F(Kitchen & F Dinning_Room)\ncare: F(Baby_Room & F Charge)\n";
    let tasks = ltl::TaskSet::parse(&mut arena, "t.ltl", text).unwrap();
    let cfg = PlanConfig {
        steps: 16_000,
        layouts: Layouts::Pool(10),
        warmup: 2_000,
        epsilon: (1.0, 0.1, 8_000),
        ..PlanConfig::default()
    };
    let start = Start {
        map: None,
        params: None,
    };
    let trained = planning::train(&arena, &tasks, &cfg, start, 4_000, |_, _| {}).unwrap();
    assert!(trained.progress.last().unwrap().updates > 400);
    let held_out: Vec<Home> = (500_000..500_010)
        .map(|s| Home::generated(s, &arena, &tasks).unwrap())
        .collect();
    let score = |params: &[f32]| {
        let tests: Vec<f64> = held_out
            .iter()
            .flat_map(|h| planning::test(params, h, 400))
            .map(|t| t.normalized(0.9))
            .collect();
        tests.iter().sum::<f64>() / tests.len() as f64
    };
    let floor = score(&net::vin::init());
    let after = score(&trained.params);
    assert!(floor < 0.05, "the untrained network scores {floor}");
    assert!(after > 0.3, "trained {after} against the floor {floor}");
}

#[test]
fn the_same_seed_trains_the_same_network_on_any_number_of_threads() {
    let mut arena = ltl::Arena::new();
    let tasks = ltl::TaskSet::parse(&mut arena, "t.ltl", "a: F(Kitchen & F Bedroom)\n").unwrap();
    let cfg = PlanConfig {
        steps: 2_000,
        layouts: Layouts::Fresh,
        warmup: 500,
        ..PlanConfig::default()
    };
    let run_on = |seed, threads| {
        let cfg = PlanConfig {
            seed,
            threads,
            ..cfg.clone()
        };
        let start = Start {
            map: None,
            params: None,
        };
        planning::train(&arena, &tasks, &cfg, start, 1_000, |_, _| {})
            .unwrap()
            .params
    };
    let run = |seed| run_on(seed, 1);
    let (a, b) = (run(4), run(4));
    assert_eq!(a, b);
    assert_eq!(a, run_on(4, 2), "threads do not change the result");
    assert_ne!(a, run(5));
    assert_ne!(a, net::vin::init(), "it learned something");
}
