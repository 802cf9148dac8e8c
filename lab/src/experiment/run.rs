//! Training and adapting one algorithm on one world: the path every cell
//! of a study takes, and what the baseline tests call.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow};
use job::{AdaptConfig, Setup, TrainConfig, layout};
use learner::{Learner, Metrics, adapt, load_checkpoint, save_checkpoint, train, train_from};
use ltl::{Arena, TaskSet};
use net::GnnConfig;
use world::GridMap;

use super::Algorithm;

pub(super) fn curve(rows: &[Metrics]) -> Vec<(u64, f64)> {
    rows.iter().map(|m| (m.step, m.mean_normalized())).collect()
}

fn parse_world(
    arena: &mut Arena,
    map_name: &str,
    map: &str,
    tasks_name: &str,
    tasks: &str,
) -> Result<(GridMap, TaskSet)> {
    let map = GridMap::parse(map_name, map).map_err(|e| anyhow!("{e}"))?;
    let tasks = TaskSet::parse(arena, tasks_name, tasks).map_err(|e| anyhow!("{e}"))?;
    Ok((map, tasks))
}

/// Joins per-task runs (each with one task, tested on the same schedule)
/// into one, steps counted over all tasks.
pub(super) fn join_per_task(runs: Vec<Vec<Metrics>>) -> Vec<Metrics> {
    let n = runs.len() as u64;
    let rows = runs.iter().map(Vec::len).min().unwrap_or(0);
    (0..rows)
        .map(|j| Metrics {
            step: runs[0][j].step * n,
            epsilon: runs[0][j].epsilon,
            loss: runs.iter().map(|r| r[j].loss).sum::<f64>() / n as f64,
            updates: runs.iter().map(|r| r[j].updates).sum(),
            updates_per_sec: runs.iter().map(|r| r[j].updates_per_sec).sum::<f64>() / n as f64,
            eval: runs.iter().flat_map(|r| r[j].eval.clone()).collect(),
        })
        .collect()
}

/// `cfg` run for `steps` instead of `cfg.steps`, every schedule counted in
/// steps or updates scaled by the same factor: a per-task network given a
/// twelfth of the steps starts learning, stops exploring and decays its
/// step size a twelfth of the way in, as the shared network does over the
/// whole run. Tests come every `eval_every` steps.
pub fn own_share(cfg: &TrainConfig, steps: u64, eval_every: u64) -> TrainConfig {
    let f = steps as f64 / cfg.steps.max(1) as f64;
    // 0 (off, for lr_decay) stays 0; anything else stays at least 1.
    let scale = |n: u64| match n {
        0 => 0,
        n => ((n as f64 * f).round() as u64).max(1),
    };
    let mut c = cfg.clone();
    c.steps = steps.max(1);
    c.eval_every = eval_every.max(1);
    c.learning_starts = scale(cfg.learning_starts);
    c.epsilon_steps = scale(cfg.epsilon_steps);
    c.curriculum_min_steps = scale(cfg.curriculum_min_steps);
    c.curriculum_max_steps = scale(cfg.curriculum_max_steps);
    c.learner.lr_decay = scale(cfg.learner.lr_decay);
    c.learner.lr_decay_after = scale(cfg.learner.lr_decay_after);
    c
}

/// A network per task of `tasks`, each trained from scratch with `cfg`;
/// their tests joined on a step count over all tasks.
fn train_per_task(
    arena: &Arena,
    tasks: &TaskSet,
    grid: &GridMap,
    props: &[String],
    cfg: &TrainConfig,
) -> Result<Vec<Metrics>> {
    let mut runs = Vec::new();
    for i in 0..tasks.tasks.len() {
        let setup = Setup::new(arena.clone(), only(tasks, i), grid.clone(), props, cfg)?;
        runs.push(train(&setup, cfg, |_| {})?.metrics);
    }
    Ok(join_per_task(runs))
}

/// The subset of `tasks` holding only task `i`.
fn only(tasks: &TaskSet, i: usize) -> TaskSet {
    TaskSet {
        tasks: vec![tasks.tasks[i].clone()],
    }
}

/// A world to train or adapt on: a map and its tasks, parsed.
pub struct World {
    /// The formulas' arena.
    pub arena: Arena,
    /// The map.
    pub grid: GridMap,
    /// The tasks.
    pub tasks: TaskSet,
}

impl World {
    /// Parses a map and a task file (names for the errors).
    pub fn parse(map_name: &str, map: &str, tasks_name: &str, tasks: &str) -> Result<World> {
        let mut arena = Arena::new();
        let (grid, tasks) = parse_world(&mut arena, map_name, map, tasks_name, tasks)?;
        Ok(World { arena, grid, tasks })
    }
}

/// What an algorithm's training leaves: its tests and, for a network
/// shared by the tasks, its checkpoint (what adaptation starts from).
pub struct Trained {
    /// The algorithm.
    pub algorithm: Algorithm,
    /// A row per greedy test, the untrained network's first.
    pub metrics: Vec<Metrics>,
    /// The checkpoint; `None` for the per-task algorithms, which start
    /// each new task from scratch.
    pub checkpoint: Option<PathBuf>,
    /// The propositions' feature layout, which a new map's world keeps.
    pub props: Vec<String>,
}

/// Trains `alg` on `world` with `tcfg` (the algorithm's settings, from
/// [`Algorithm::configs`]), keeping its checkpoint in `dir`. `tests` sees
/// each greedy test, and whether it sees it as it is made (one network
/// trains) or at the end (the per-task and hierarchical algorithms).
pub fn train_algorithm(
    alg: Algorithm,
    world: World,
    tcfg: &TrainConfig,
    dir: &Path,
    tests: &mut dyn FnMut(&Metrics, bool),
) -> Result<Trained> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let World { arena, grid, tasks } = world;
    let props = layout(&grid, &arena, &tasks);
    let n = tasks.tasks.len() as u64;
    if alg.per_task() {
        let cfg = own_share(tcfg, tcfg.steps / n, tcfg.eval_every / n);
        let metrics = train_per_task(&arena, &tasks, &grid, &props, &cfg)?;
        metrics.iter().for_each(|m| tests(m, false));
        return Ok(Trained {
            algorithm: alg,
            metrics,
            checkpoint: None,
            props,
        });
    }
    // GNN_prog's graph network gets a slot per proposition of the layout
    // (the bootcamp samples over every slot), unless the settings say.
    let mut tcfg = tcfg.clone();
    if alg == Algorithm::GnnProg
        && let Some(gnn) = tcfg.learner.model.gnn.as_mut()
        && gnn.props == GnnConfig::default().props
    {
        gnn.props = props.len().max(1);
    }
    let tcfg = &tcfg;
    let setup = Setup::new(arena, tasks, grid, &props, tcfg)?;
    let path = dir.join("checkpoint.safetensors");
    let trained = if alg == Algorithm::HrlL {
        // The checkpoint is of the options' network, on their world.
        let (options, trained) = learner::hrl::train(&setup, tcfg)?;
        save_checkpoint(&path, &options.setup, tcfg, &props, tcfg.steps, &trained)?;
        trained.metrics.iter().for_each(|m| tests(m, false));
        trained
    } else {
        let mut net = Learner::new(setup.dims(), tcfg.learner.clone(), tcfg.seed)?;
        if alg == Algorithm::GnnProg {
            // The graph network starts from its LTLBootcamp weights.
            let gnn = tcfg.learner.model.gnn.unwrap_or_default();
            let pre = learner::pretrain::pretrain(&gnn, &Default::default(), tcfg.seed)
                .map_err(learner::Error::from)?;
            std::fs::write(
                dir.join("pretrain.json"),
                serde_json::json!({"steps": gnn.pretrain_steps, "floor": pre.floor, "accuracy": pre.accuracy})
                    .to_string(),
            )?;
            net.load_matching(&pre.weights)?;
        }
        let trained = train_from(&setup, tcfg, net, |m| tests(m, true))?;
        save_checkpoint(&path, &setup, tcfg, &props, tcfg.steps, &trained)?;
        trained
    };
    Ok(Trained {
        algorithm: alg,
        metrics: trained.metrics,
        checkpoint: Some(path),
        props,
    })
}

/// Adapts what [`train_algorithm`] left to `world`'s tasks with `acfg`
/// (the algorithm's adaptation settings); `tcfg` is what it trained with.
/// Returns a row per test, the zero-shot one first; `tests` sees each as
/// [`train_algorithm`]'s does.
pub fn adapt_algorithm(
    trained: &Trained,
    world: World,
    tcfg: &TrainConfig,
    acfg: &AdaptConfig,
    tests: &mut dyn FnMut(&Metrics, bool),
) -> Result<Vec<Metrics>> {
    let World { arena, grid, tasks } = world;
    let mut live = false;
    let rows = match &trained.checkpoint {
        None => {
            // A new network per unseen task, from scratch, on the
            // training's schedules scaled to its share of the steps.
            let n = tasks.tasks.len() as u64;
            let cfg = TrainConfig {
                seed: acfg.seed,
                ..own_share(tcfg, acfg.steps / n, acfg.eval_every / n)
            };
            // From the untrained network's test at step 0 on.
            train_per_task(&arena, &tasks, &grid, &trained.props, &cfg)?
        }
        Some(path) => {
            let ck = load_checkpoint(path)?;
            let setup = Setup::new(arena, tasks, grid, &ck.props, &ck.config)?;
            if trained.algorithm == Algorithm::HrlL {
                learner::hrl::adapt(&setup, ck, acfg)?.metrics
            } else {
                live = true;
                adapt(&setup, ck, acfg, |m| tests(m, true))?.run.metrics
            }
        }
    };
    if !live {
        rows.iter().for_each(|m| tests(m, false));
    }
    Ok(rows)
}
