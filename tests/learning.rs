//! The learner against closed-form optimal Q-values: on a corridor, with
//! every transition in the replay, the simultaneous sub-task update must
//! bring Q(s, a) for F b within 1e-2 of the shaped optimum.

use job::LearnerConfig;
use learner::{Learner, Tables};
use ltl::{Arena, SubtaskId};
use net::{Dims, ModelConfig};
use replay::{Features, Ring, Transition};
use world::Encoding;
use world::{GridMap, NUM_ACTIONS, World, WorldConfig, feature_props};

/// Updates to run: the error is about 1.6e-2 after 6,000 and 1e-3 after
/// 10,000 (seed 11).
const UPDATES: usize = 10_000;

#[test]
fn q_values_on_a_corridor_match_the_closed_form() {
    let gamma = 0.9f64;
    // A corridor of five cells; b at the right end.
    let map = GridMap::parse("corridor", "A...b\n").unwrap();
    let mut arena = Arena::new();
    let task = ltl::parse(&mut arena, "F b").unwrap();
    let props = feature_props(&map, &arena, &[task]);
    let world = World::new(
        &map,
        &mut arena,
        &[task],
        &props,
        &WorldConfig {
            gamma,
            ..Default::default()
        },
    )
    .unwrap();
    let subtasks = world.subtasks();
    let root = world.roots()[0];
    let encoding = Encoding::for_props(subtasks, world.shaping(), &arena, &props, 3);
    let tables = Tables {
        subtasks,
        shaping: world.shaping(),
        encoding: &encoding,
        chains: None,
        compact: false,
        dense_context: true,
        features: Features::new(world.obs_dim(), world.feature_table()),
    };

    // Every (cell, action) transition, each its own one-step episode.
    let mut ring = Ring::new(1024);
    let mut episode = 0;
    for _ in 0..8 {
        for c in 0..world.num_cells() as u32 {
            for a in 0..NUM_ACTIONS {
                let next = world.next_cell(c, a);
                ring.push(&Transition {
                    episode,
                    cell: c,
                    next_cell: next,
                    next_label: world.label(next).0,
                    action: a as u8,
                    flags: Transition::LAST,
                    ..Transition::default()
                });
                episode += 1;
            }
        }
    }
    let cfg = LearnerConfig {
        gamma,
        lr: 2e-3,
        // The step size halves every 1,000 updates from update 5,000: at a
        // constant 2e-3 the Q-values' last digits wander with the float
        // rounding of the updates (a TD error of 1e-4 on values near 1),
        // and the worst cell's error at 10,000 updates ranged 0.001–0.04
        // over seeds; with the decay it is under 0.003 on each of ten.
        lr_decay_after: 5_000,
        lr_decay: 1_000,
        batch_size: 64,
        target_sync: 50,
        model: ModelConfig {
            hidden: vec![64, 64],
            context_len: 0,
            context_dim: 0,
            ..Default::default()
        },
        ..Default::default()
    };
    let dims = Dims {
        obs: world.obs_dim(),
        enc: encoding.dim(),
        actions: NUM_ACTIONS,
        moves: job::move_values(&world),
    };
    let mut learner = Learner::new(dims, cfg, 11).unwrap();
    for _ in 0..UPDATES {
        learner.update(&ring, &tables).unwrap();
    }

    // Closed form: from a cell d moves from b, Q*(s, a) = γ^(k-1) where k is
    // 1 + the distance after the move (1 when the move lands on b). With
    // potentials Ω(F b) = -v*(F b) = -1 the shaped optimum is Q* - Ω = Q* + 1.
    let b_col = 4i64;
    let omega = world.shaping().potential(root);
    assert!((omega + 1.0).abs() < 1e-12);
    let mut worst = 0.0f64;
    for c in 0..world.num_cells() as u32 {
        let mut x = world.obs(c).to_vec();
        x.extend_from_slice(encoding.row(root));
        let q = learner.q_values(&x, 1, &[]).unwrap();
        for (a, &qa) in q.iter().enumerate() {
            let next = world.next_cell(c, a);
            let d_next = (b_col - world.row_col(next).1 as i64).unsigned_abs() as i32;
            let q_star = gamma.powi(d_next);
            let want = q_star - omega;
            worst = worst.max((qa as f64 - want).abs());
        }
    }
    assert!(subtasks.step(root, world.label(4)) == SubtaskId::TRUE);
    assert!(worst < 1e-2, "largest error {worst}");
}

/// A map with a wall between the agent and its goal: the compass points
/// right, into the wall, and the way is down, right and up again.
const AROUND: &str = "A.X..\n..X..\n..X.b\n.....\n";

#[test]
fn a_sensor_network_learns_to_go_around_a_wall_and_an_untrained_one_does_not() {
    let map = GridMap::parse("around.map", AROUND).unwrap();
    let mut arena = Arena::new();
    let tasks = ltl::TaskSet::parse(&mut arena, "around.ltl", "goal: F b\n").unwrap();
    let props = job::layout(&map, &arena, &tasks);
    let cfg = job::TrainConfig {
        steps: 3_000,
        learning_starts: 200,
        epsilon_steps: 1_500,
        eval_every: 3_000,
        max_episode_steps: 40,
        eval_max_steps: 40,
        learner: LearnerConfig {
            model: ModelConfig {
                hidden: vec![64, 64],
                context_len: 0,
                context_dim: 0,
                ..Default::default()
            },
            ..Default::default()
        },
        ..Default::default()
    };
    assert_eq!(cfg.features, world::Features::Sensor, "the default");
    let setup = job::Setup::new(arena, tasks, map, &props, &cfg).unwrap();
    assert_eq!(setup.optimal, [Some(8)]);
    let untrained = Learner::new(setup.dims(), cfg.learner.clone(), cfg.seed).unwrap();
    let before = learner::Metrics::before_any_step(&setup, &untrained, &cfg).unwrap();
    assert!(!before.eval[0].success, "the untrained network: {before:?}");
    let trained = learner::train(&setup, &cfg, |_| {}).unwrap();
    let after = trained.metrics.last().unwrap();
    assert!(after.eval[0].success, "trained for 3,000 steps: {after:?}");
    assert!(after.eval[0].steps <= Some(10), "{after:?}");
    // Beyond the path from A: the share of the map's cells whose greedy
    // action is optimal against the exact Q̃*.
    let share = |l: &Learner| learner::against_optimum(&setup, l).unwrap()[0].clone();
    let (before, after) = (share(&untrained), share(&trained.learner));
    assert_eq!(before.cells, after.cells);
    assert!(after.cells >= 15, "{after:?}");
    assert!(
        after.optimal_share >= 0.8 && after.optimal_share > before.optimal_share,
        "untrained {before:?}, trained {after:?}"
    );
    assert!(after.rms_error < before.rms_error, "{before:?} {after:?}");
    // The normalised reward discounts by the metric's γ, not the learner's.
    let mut setup = setup;
    setup.metric_gamma = 0.5;
    let result = &learner::evaluate(&setup, &trained.learner, 40).unwrap()[0];
    let k = result.steps.unwrap() as i32;
    assert!(
        (result.normalized - 0.5f64.powi(k - 8)).abs() < 1e-12,
        "{result:?}"
    );
    assert_eq!(trained.learner.config().gamma, 0.95);
}
