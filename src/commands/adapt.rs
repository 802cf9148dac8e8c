//! `mqmt adapt`: adapts a checkpoint to new tasks, on a new map if need be
//! (Sec. IV-C), and writes the adapted checkpoint, metrics, a plot and a
//! report like `mqmt train`.

use std::path::PathBuf;

use job::AdaptConfig;
use learner::{RunLog, adapt, out_paths};

use super::eval::setup_for_checkpoint;
use super::{CliError, CliResult};

#[derive(clap::Args)]
pub struct Args {
    /// A checkpoint written by `mqmt train` (θ_meta and its replay sample).
    #[arg(long)]
    checkpoint: String,
    /// The map to adapt on (its propositions must be the checkpoint's).
    #[arg(long)]
    map: String,
    /// The new tasks.
    #[arg(long)]
    tasks: String,
    /// A TOML file of adaptation settings (see the README); flags override it.
    #[arg(long)]
    config: Option<String>,
    /// Environment steps on the new tasks.
    #[arg(long)]
    steps: Option<u64>,
    /// The seed of everything random.
    #[arg(long)]
    seed: Option<u64>,
    /// Where to write checkpoint.safetensors, metrics.csv, curve.png and report.md.
    #[arg(long, default_value = "mqmt-adapt")]
    out: String,
}

/// Reads an adaptation TOML file over the defaults.
fn read_config(path: &str) -> Result<AdaptConfig, CliError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| CliError::Input(format!("{path}: cannot read: {e}")))?;
    toml::from_str(&text).map_err(|e| CliError::Input(format!("{path}: {e}")))
}

pub fn run(args: &Args) -> CliResult {
    let cfg = settings(args)?;
    let (setup, ck) = setup_for_checkpoint(&args.checkpoint, &args.map, &args.tasks)?;
    if let Some(i) = setup.optimal.iter().position(Option::is_none) {
        return Err(CliError::Input(format!(
            "{}: task '{}' cannot be finished on {}",
            args.tasks, setup.tasks.tasks[i].name, args.map
        )));
    }
    let run_cfg = cfg.run_config(&ck.config);
    run_cfg
        .validate()
        .map_err(|e| CliError::Input(format!("settings: {e}")))?;
    let trained_steps = ck.training_steps;
    let out = PathBuf::from(&args.out);
    std::fs::create_dir_all(&out)
        .map_err(|e| CliError::Input(format!("{}: cannot create: {e}", out.display())))?;
    let source = format!("{} with {}", args.map, args.tasks);
    tracing::info!(
        "adapting {} ({} training steps) to {source}: {} tasks, {} sub-tasks, {} steps, seed {}",
        args.checkpoint,
        trained_steps,
        setup.tasks.len(),
        setup.world.subtasks().count(),
        cfg.steps,
        cfg.seed
    );
    let (ck_path, csv) = out_paths(&out);
    // Each test's row and scalars are on disk as soon as it is measured.
    let mut log = RunLog::create("adapt", &csv, &out).map_err(anyhow::Error::from)?;
    let bar = super::step_bar(cfg.steps)?;
    let adapted = adapt(&setup, ck, &cfg, |m| {
        log.keep(m, true);
        bar.set_position(m.step);
        bar.set_message(format!(
            "normalised {:.3}  success {:.0}%",
            m.mean_normalized(),
            100.0 * m.success_rate(),
        ));
    })?;
    bar.finish();
    log.check().map_err(|e| CliError::Other(e.into()))?;
    let metrics = &adapted.run.metrics;
    adapted.save(&setup, &ck_path, &csv)?;
    let curve = out.join("curve.png");
    let report = out.join("report.md");
    lab::report::write_run(
        &curve,
        &report,
        "adaptation",
        &source,
        &run_cfg,
        &setup,
        metrics,
    )?;
    let zero = metrics.first().map_or(0.0, |m| m.mean_normalized());
    let last = metrics.last();
    let ess = adapted
        .reweighing
        .last()
        .map_or("no D_meta".to_string(), |r| {
            format!("ESS {:.3}, η {:.3}", r.ess, r.eta)
        });
    tracing::info!(
        "done: zero-shot {zero:.3} → mean normalised reward {:.3}, success {:.0}% ({} D_meta transitions, {ess}); wrote {}, {}, {} and {}",
        last.map_or(0.0, |m| m.mean_normalized()),
        100.0 * last.map_or(0.0, |m| m.success_rate()),
        adapted.meta_transitions,
        ck_path.display(),
        csv.display(),
        curve.display(),
        report.display()
    );
    Ok(())
}

/// The adaptation's settings: the `--config` file's over the defaults,
/// and the flags over both.
fn settings(args: &Args) -> Result<AdaptConfig, CliError> {
    let mut cfg = match &args.config {
        Some(path) => read_config(path)?,
        None => AdaptConfig::default(),
    };
    if let Some(s) = args.steps {
        cfg.steps = s;
    }
    if let Some(s) = args.seed {
        cfg.seed = s;
    }
    cfg.validate()
        .map_err(|e| CliError::Input(format!("settings: {e}")))?;
    Ok(cfg)
}
