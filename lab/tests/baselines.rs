//! Each baseline learns what it is built for, through the same code the
//! experiment harness runs: a low score in a study is then the algorithm's
//! and not its set-up's. `dqn` and `e-ldgba` (a network per task on the
//! product with the task's automaton) solve a two-goal task on a small
//! map; `mql` (one context-conditioned Q, told the progressed formula)
//! learns a two-goal task, which it could not while it saw only the
//! task's whole formula; `hrl-l` solves single-goal tasks with one option
//! each; `gnn-prog` learns a two-goal task through its pre-trained graph
//! network; `mqmt` and `mql` adapt to a new task with eq. 6's default
//! proximal weight. Each against its untrained floor.

use job::{AdaptConfig, LearnerConfig, TrainConfig};
use lab::experiment::{Algorithm, Trained, World, adapt_algorithm, train_algorithm};
use learner::Metrics;
use net::{GnnConfig, ModelConfig};

/// A small open map: a random walk finds a then b within an episode
/// often enough for the base reward alone.
const MAP: &str = "A...b\n.....\na...c\n";

fn world(tasks: &str) -> World {
    World::parse("small.map", MAP, "small.ltl", tasks).unwrap()
}

/// Short runs of a small network: 4,000 steps, learning from 200,
/// exploring for 2,000.
fn settings(context: bool) -> (TrainConfig, AdaptConfig) {
    let train = TrainConfig {
        steps: 4_000,
        learning_starts: 200,
        epsilon_steps: 2_000,
        eval_every: 1_000,
        max_episode_steps: 50,
        eval_max_steps: 50,
        learner: LearnerConfig {
            batch_size: 32,
            model: ModelConfig {
                hidden: vec![64, 64],
                context_len: if context { 4 } else { 0 },
                context_dim: if context { 16 } else { 0 },
                ..Default::default()
            },
            ..Default::default()
        },
        ..Default::default()
    };
    (train, AdaptConfig::default())
}

fn last(rows: &[Metrics]) -> &Metrics {
    rows.last().expect("a run has tests")
}

fn solved(m: &Metrics) -> bool {
    m.eval.iter().all(|r| r.success)
}

/// `alg` trained on `tasks` with [`settings`] (and its context or not);
/// the folder holds its checkpoint.
fn trained(alg: Algorithm, tasks: &str, context: bool) -> (tempfile::TempDir, Trained) {
    let (mut base, adapt) = settings(context);
    // A small graph network, briefly pre-trained, for the map's three
    // propositions.
    base.learner.model.gnn = (alg == Algorithm::GnnProg).then_some(GnnConfig {
        props: 4,
        pretrain_steps: 3_000,
        ..Default::default()
    });
    let (cfg, _) = alg.configs(&base, &adapt);
    let dir = tempfile::tempdir().unwrap();
    let trained = train_algorithm(alg, world(tasks), &cfg, dir.path(), &mut |_, _| {}).unwrap();
    (dir, trained)
}

#[test]
fn dqn_and_e_ldgba_each_solve_a_two_goal_task() {
    for alg in [Algorithm::Dqn, Algorithm::ELdgba] {
        let (_dir, trained) = trained(alg, "ab: F(a & F b)\n", false);
        let rows = &trained.metrics;
        assert!(!solved(&rows[0]), "{}: the floor {:?}", alg.name(), rows[0]);
        let end = last(rows);
        assert!(
            solved(end),
            "{} after {} steps: {end:?}",
            alg.name(),
            end.step
        );
        let r = &end.eval[0];
        assert!(
            r.steps <= r.optimal_steps.map(|k| k + 2),
            "{}: {r:?}",
            alg.name()
        );
        assert!(trained.checkpoint.is_none(), "a network per task");
    }
}

#[test]
fn mql_learns_a_two_goal_task_from_the_progressed_formula() {
    let (_dir, trained) = trained(Algorithm::Mql, "ab: F(a & F b)\n", true);
    assert!(!solved(&trained.metrics[0]), "{:?}", trained.metrics[0]);
    let end = last(&trained.metrics);
    assert!(solved(end), "{end:?}");
    assert!(trained.checkpoint.is_some(), "one network for every task");
}

#[test]
fn hrl_l_solves_single_goal_tasks_and_orders_its_options() {
    let tasks = "a: F a\nb: F b\nc: F c\nab: F(a & F b)\n";
    let (_dir, trained) = trained(Algorithm::HrlL, tasks, false);
    let rows = &trained.metrics;
    assert!(!solved(&rows[0]), "the floor {:?}", rows[0]);
    let end = last(rows);
    assert!(solved(end), "after {} steps: {end:?}", end.step);
    // A single goal is one option: as short as the optimum, or nearly.
    for r in &end.eval[..3] {
        assert!(r.steps <= r.optimal_steps.map(|k| k + 2), "{r:?}");
    }
}

#[test]
fn gnn_prog_learns_a_two_goal_task_through_its_pretrained_graph_network() {
    let (dir, trained) = trained(Algorithm::GnnProg, "ab: F(a & F b)\n", false);
    assert!(!solved(&trained.metrics[0]), "{:?}", trained.metrics[0]);
    let end = last(&trained.metrics);
    assert!(solved(end), "{end:?}");
    let pre: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("pretrain.json")).unwrap())
            .unwrap();
    assert!(
        pre["accuracy"].as_f64().unwrap() > pre["floor"].as_f64().unwrap() + 0.3,
        "{pre}"
    );
}

/// Trained on `F(a & F b)`, each adapts to `F(c & F b)` (a new first goal)
/// in 2,000 steps with eq. 6 at its default proximal weight.
#[test]
fn mqmt_and_mql_adapt_to_a_new_task_with_the_default_proximal_weight() {
    for alg in [Algorithm::Mqmt, Algorithm::Mql] {
        let (_dir, trained) = trained(alg, "ab: F(a & F b)\n", true);
        let (base, adapt) = settings(true);
        let (tcfg, acfg) = alg.configs(
            &base,
            &AdaptConfig {
                steps: 2_000,
                eval_every: 500,
                ..adapt
            },
        );
        let rows = adapt_algorithm(
            &trained,
            world("cb: F(c & F b)\n"),
            &tcfg,
            &acfg,
            &mut |_, _| {},
        )
        .unwrap();
        assert!(!solved(&rows[0]), "{}: zero-shot {:?}", alg.name(), rows[0]);
        assert!(solved(last(&rows)), "{}: {:?}", alg.name(), last(&rows));
    }
}
