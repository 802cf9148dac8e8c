//! `mqmt train`: trains a meta Q-model in process (actor, replay and
//! learner on one schedule) and writes the checkpoint, metrics, a plot and
//! a report. With no map or tasks it trains on the paper's home world.

use std::path::{Path, PathBuf};

use ::world::GridMap;
use job::{Setup, TrainConfig, layout};
use learner::{RunLog, out_paths, save_checkpoint, train};
use ltl::{Arena, TaskSet};

use super::{CliError, CliResult, load_map, load_tasks};

#[derive(clap::Args)]
pub struct Args {
    /// Run actor, replay and learner in this process, on one schedule
    /// (training only); without it, the job runs on a local service: a
    /// coordinator, a replay shard, a learner and `--actors` actors.
    #[arg(long)]
    pub inprocess: bool,
    /// Actor processes (the service only).
    #[arg(long, default_value_t = 2)]
    pub actors: u32,
    /// A map to adapt on after training (the service only; default with
    /// the embedded world: the 25×25 home).
    #[arg(long, requires = "adapt_tasks")]
    pub adapt_map: Option<String>,
    /// The new tasks to adapt to (default with the embedded world: the
    /// unseen sequential suite).
    #[arg(long, requires = "adapt_map")]
    pub adapt_tasks: Option<String>,
    /// Environment steps of adaptation.
    #[arg(long)]
    pub adapt_steps: Option<u64>,
    /// The training map (default: the embedded home-21 map).
    #[arg(long, requires = "tasks")]
    pub map: Option<String>,
    /// The training tasks (default: the embedded home sequential suite).
    #[arg(long, requires = "map")]
    pub tasks: Option<String>,
    /// A TOML file of settings (see the README); flags override it.
    #[arg(long)]
    pub config: Option<String>,
    /// Environment steps to train for.
    #[arg(long)]
    pub steps: Option<u64>,
    /// The seed of everything random.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Environments stepped together.
    #[arg(long)]
    pub envs: Option<usize>,
    /// Where to write checkpoint.safetensors, metrics.csv, curve.png and
    /// report.md (default: `mqmt-run` in process, `runs/<job>` on the
    /// service).
    #[arg(long)]
    pub out: Option<String>,
}

pub fn run(args: &Args) -> CliResult {
    if !args.inprocess {
        return super::local::run(args);
    }
    let cfg = settings(args)?;
    let mut arena = Arena::new();
    let (map, tasks, source) = world(args, &mut arena)?;
    let props = layout(&map, &arena, &tasks);
    let setup = Setup::new(arena, tasks, map, &props, &cfg)
        .map_err(|e| CliError::Input(format!("{e:#}")))?;
    if let Some(i) = setup.optimal.iter().position(Option::is_none) {
        return Err(CliError::Input(format!(
            "task '{}' cannot be finished on this map",
            setup.tasks.tasks[i].name
        )));
    }
    let out = PathBuf::from(args.out.as_deref().unwrap_or("mqmt-run"));
    std::fs::create_dir_all(&out)
        .map_err(|e| CliError::Input(format!("{}: cannot create: {e}", out.display())))?;
    tracing::info!(
        "training on {source}: {} tasks, {} sub-tasks, {} steps, seed {}",
        setup.tasks.len(),
        setup.world.subtasks().count(),
        cfg.steps,
        cfg.seed
    );
    let (ck, csv) = out_paths(&out);
    // Each test's row and scalars are on disk as soon as it is measured.
    let mut log = RunLog::create("train", &csv, &out).map_err(anyhow::Error::from)?;
    let bar = super::step_bar(cfg.steps)?;
    let trained = train(&setup, &cfg, |m| {
        log.keep(m, true);
        bar.set_position(m.step);
        bar.set_message(format!(
            "normalised {:.3}  success {:.0}%  loss {:.4}  {:.0} upd/s",
            m.mean_normalized(),
            100.0 * m.success_rate(),
            m.loss,
            m.updates_per_sec
        ));
    })?;
    bar.finish();
    log.check().map_err(|e| CliError::Other(e.into()))?;
    // `metrics.csv` is complete: every test went through the log.
    save_checkpoint(&ck, &setup, &cfg, &props, cfg.steps, &trained)?;
    let curve = out.join("curve.png");
    let report = out.join("report.md");
    lab::report::write_run(
        &curve,
        &report,
        "training",
        &source,
        &cfg,
        &setup,
        &trained.metrics,
    )?;
    let (first, last) = (trained.metrics.first(), trained.metrics.last());
    tracing::info!(
        "done: mean normalised reward {:.3}, success {:.0}% (untrained: {:.3}, {:.0}%); wrote {}, {}, {} and {}",
        last.map_or(0.0, |m| m.mean_normalized()),
        100.0 * last.map_or(0.0, |m| m.success_rate()),
        first.map_or(0.0, |m| m.mean_normalized()),
        100.0 * first.map_or(0.0, |m| m.success_rate()),
        ck.display(),
        csv.display(),
        curve.display(),
        report.display()
    );
    Ok(())
}

/// The run's settings: the `--config` file's over the defaults, and the
/// flags over both.
fn settings(args: &Args) -> Result<TrainConfig, CliError> {
    let mut cfg = match &args.config {
        Some(path) => TrainConfig::from_toml(Path::new(path))
            .map_err(|e| CliError::Input(format!("{e:#}")))?,
        None => TrainConfig::default(),
    };
    if let Some(s) = args.steps {
        cfg.steps = s;
    }
    if let Some(s) = args.seed {
        cfg.seed = s;
    }
    if let Some(e) = args.envs {
        cfg.envs = e;
    }
    cfg.validate()
        .map_err(|e| CliError::Input(format!("settings: {e}")))?;
    Ok(cfg)
}

/// The map and tasks to train on (the files given, or the embedded home
/// world), and how to name them.
fn world(args: &Args, arena: &mut Arena) -> Result<(GridMap, TaskSet, String), CliError> {
    Ok(match (&args.map, &args.tasks) {
        (Some(m), Some(t)) => (load_map(m)?, load_tasks(arena, t)?, format!("{m} with {t}")),
        _ => {
            let (map, home, tasks) = lab::home::training_world();
            *arena = home;
            (
                map,
                tasks,
                "the embedded home-21 map with home-sequential-train".to_string(),
            )
        }
    })
}
