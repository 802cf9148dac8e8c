//! The factored update against candle's autograd on a real batch: the
//! default network (sensor features, FiLM head, context GRU) on LPOPL's
//! craft map 0 and sequence tasks. The factored loss and gradients, on the
//! compact batch, must be those of candle's autograd on the same
//! transitions laid out row by row (every (transition, sub-task) row with
//! its own observation and encoding).

use job::{LearnerConfig, Setup, TrainConfig, layout};
use learner::{Learner, Tables};
use net::Batch;
use replay::{Ring, Transition};
use world::{GridMap, NUM_ACTIONS};

fn setup(cfg: &TrainConfig) -> Setup {
    let map = GridMap::parse(
        "map_0",
        include_str!("../../data/lpopl-craft/maps/map_0.txt"),
    )
    .unwrap();
    let mut arena = ltl::Arena::new();
    let tasks = ltl::TaskSet::parse(
        &mut arena,
        "sequence",
        include_str!("../../data/lpopl-craft/sequence.ltl"),
    )
    .unwrap();
    let props = layout(&map, &arena, &tasks);
    Setup::new(arena, tasks, map, &props, cfg).unwrap()
}

/// 600 transitions in episodes of 40 (so contexts start zero-padded), over
/// the map's cells, every label and sub-task, some rewarded.
fn ring(setup: &Setup) -> Ring {
    let cells = setup.world.num_cells() as u64;
    let labels = setup.world.subtasks().alphabet().len() as u64;
    let classes = setup.world.subtasks().num_classes() as u64;
    let mut ring = Ring::new(1024);
    for i in 0..600u64 {
        ring.push(&Transition {
            episode: (i / 40) as u32,
            cell: (i * 7919 % cells) as u32,
            next_cell: ((i * 7919 + 1) % cells) as u32,
            subtask: (i % classes) as u32,
            root: (i % classes) as u32,
            reward: if i % 7 == 0 { 1.0 } else { 0.0 },
            next_label: (i * 31 % labels) as u16,
            action: (i % NUM_ACTIONS as u64) as u8,
            flags: Transition::flags(false, i % 40 == 39),
        });
    }
    ring
}

fn max_abs(v: &[f32]) -> f32 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

#[test]
fn the_factored_update_gives_the_row_by_row_loss_and_gradients() {
    let cfg = TrainConfig {
        learner: LearnerConfig {
            batch_size: 24,
            target_sync: 4,
            ..LearnerConfig::default()
        },
        ..TrainConfig::default()
    };
    let setup = setup(&cfg);
    let ring = ring(&setup);
    let tables = Tables::of(&setup);
    let mut l = Learner::new(setup.dims(), cfg.learner.clone(), 3).unwrap();
    assert!(
        l.is_factored(),
        "the default network takes the factored update"
    );
    // θ and θ⁻ apart, Adam's moments away from zero.
    let slots: Vec<usize> = (0..24).map(|k| (k * 37 + 5) % 600).collect();
    for _ in 0..6 {
        let b = l.batch_on(&ring, &slots, &tables);
        l.step(&b).unwrap();
    }
    let compact = l.batch_on(&ring, &slots, &tables);
    assert!(compact.compact);
    let all: Vec<ltl::SubtaskId> = setup.world.subtasks().ids().collect();
    let full = learner::batch::build(
        &ring,
        &slots,
        &all,
        &Tables {
            compact: false,
            ..tables
        },
        l.context_shape(),
    );
    assert!(!full.compact && full.rows == compact.rows && full.rows == 24 * all.len());
    let (loss_rows, grads_rows) = l.autograd_loss_and_grads(&full).unwrap();
    let (loss_compact, _) = l.autograd_loss_and_grads(&compact).unwrap();
    // What `step` gets: the sparse rows and no dense windows.
    let for_step = l.batch_for_step(&ring, &slots, &tables);
    assert!(for_step.context.is_empty() && for_step.sparse == compact.sparse);
    let (loss, grads) = l.factored_loss_and_grads(&for_step).unwrap().unwrap();
    // From the dense windows alone (no sparse rows), the same.
    let dense_only = Batch {
        sparse: None,
        ..compact.clone()
    };
    let (loss_dense, grads_dense) = l.factored_loss_and_grads(&dense_only).unwrap().unwrap();
    assert_eq!(loss_dense, loss);
    assert_eq!(grads_dense, grads);
    assert!(loss_rows > 1e-4, "a loss to compare: {loss_rows}");
    assert!(
        (loss - loss_rows).abs() <= 1e-5 * loss_rows.abs().max(1.0),
        "{loss} against {loss_rows}"
    );
    assert!(
        (loss_compact - loss_rows).abs() <= 1e-6,
        "{loss_compact} against {loss_rows}"
    );
    assert_eq!(
        grads.len(),
        grads_rows.len(),
        "every variable has a gradient"
    );
    for (name, g) in &grads {
        let want = &grads_rows[name];
        assert_eq!(g.len(), want.len(), "{name}");
        let scale = max_abs(want);
        assert!(scale > 0.0, "{name}: a gradient to compare");
        let diff = g
            .iter()
            .zip(want)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            diff <= 1e-5 * scale,
            "{name}: max difference {diff}, largest {scale}"
        );
    }
}

/// A compact batch's sparse rows are its dense rows' nonzero entries: the
/// observations of s and s', then each transition's window of s and the
/// step that ends the window of s'.
#[test]
fn a_compact_batch_holds_its_inputs_as_sparse_rows() {
    let cfg = TrainConfig {
        learner: LearnerConfig {
            batch_size: 12,
            ..LearnerConfig::default()
        },
        ..TrainConfig::default()
    };
    let setup = setup(&cfg);
    let ring = ring(&setup);
    let tables = Tables::of(&setup);
    let mut l = Learner::new(setup.dims(), cfg.learner.clone(), 1).unwrap();
    // Slots at and near episodes' starts: padded windows.
    let slots = [0, 1, 2, 39, 40, 41, 45, 100, 301, 302, 550, 599];
    let b = l.batch_on(&ring, &slots, &tables);
    let rows = b.sparse.as_ref().unwrap();
    let (obs, shape) = (setup.dims().obs, l.context_shape());
    let (len, step) = (shape.len, shape.step());
    let mut dense: Vec<Vec<f32>> = Vec::new();
    dense.extend(b.x.chunks(obs).map(|r| r[..shape.obs].to_vec()));
    dense.extend(b.next_x.chunks(obs).map(|r| r[..shape.obs].to_vec()));
    for (w, w2) in b
        .context
        .chunks(len * step)
        .zip(b.next_context.chunks(len * step))
    {
        dense.extend(w.chunks(step).map(<[f32]>::to_vec));
        dense.push(w2[(len - 1) * step..].to_vec());
    }
    assert_eq!(rows.rows(), dense.len());
    let mut padded = 0;
    for (i, row) in dense.iter().enumerate() {
        let (a, z) = (rows.ptr[i], rows.ptr[i + 1]);
        let mut back = vec![0f32; row.len()];
        for (&j, &v) in rows.idx[a..z].iter().zip(&rows.val[a..z]) {
            back[j as usize] = v;
        }
        assert_eq!(&back, row, "row {i}");
        padded += usize::from(a == z);
    }
    assert!(padded > 0, "some windows start before their episode");
}

/// Ten factored steps and ten of candle's from the same start end at the
/// same network, to float rounding: the two paths learn the same.
#[test]
fn factored_and_autograd_steps_move_the_network_alike() {
    let cfg = TrainConfig {
        learner: LearnerConfig {
            batch_size: 16,
            target_sync: 3,
            ..LearnerConfig::default()
        },
        ..TrainConfig::default()
    };
    let setup = setup(&cfg);
    let ring = ring(&setup);
    let tables = Tables::of(&setup);
    let all: Vec<ltl::SubtaskId> = setup.world.subtasks().ids().collect();
    let rows_tables = Tables {
        compact: false,
        ..tables
    };
    let (mut a, mut b) = (
        Learner::new(setup.dims(), cfg.learner.clone(), 5).unwrap(),
        Learner::new(setup.dims(), cfg.learner.clone(), 5).unwrap(),
    );
    let shape = a.context_shape();
    for k in 0..10usize {
        let slots: Vec<usize> = (0..16).map(|j| (j * 53 + k * 11) % 600).collect();
        let compact = a.batch_on(&ring, &slots, &tables);
        let la = a.step(&compact).unwrap();
        // A row-by-row batch takes candle's path.
        let lb = b
            .step(&learner::batch::build(
                &ring,
                &slots,
                &all,
                &rows_tables,
                shape,
            ))
            .unwrap();
        assert!(
            (la - lb).abs() <= 1e-4 * lb.abs().max(1e-2),
            "step {k}: {la} against {lb}"
        );
    }
    let (wa, wb) = (a.weights().unwrap(), b.weights().unwrap());
    for (name, t) in &wa {
        let (x, y) = (
            t.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            wb[name].flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        let diff = x
            .iter()
            .zip(&y)
            .fold(0f32, |m, (p, q)| m.max((p - q).abs()));
        assert!(diff < 1e-4, "{name}: {diff}");
    }
}
