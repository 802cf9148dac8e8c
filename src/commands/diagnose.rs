//! `mqmt diagnose ceiling`: a diagnostic, not training. How well can the
//! job's observation and network carry a policy to unseen homes when the
//! exact optimal actions are imitated (`lab::ceiling`)?

use std::path::Path;

use job::TrainConfig;
use ltl::Arena;

use super::{CliError, CliResult, emit, emit_json, load_tasks};

#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: DiagnoseCommand,
}

#[derive(clap::Subcommand)]
enum DiagnoseCommand {
    /// Imitate the optimal actions on generated homes, test on held-out ones.
    Ceiling(CeilingArgs),
}

#[derive(clap::Args)]
struct CeilingArgs {
    /// The network: the job's own over its observation, or the
    /// value-iteration network over the floor plan.
    #[arg(long, value_enum, default_value = "job")]
    trunk: lab::ceiling::Trunk,
    /// A TOML file of job settings: the observation (`features`, `window`)
    /// and the network (`[learner.model]`).
    #[arg(long)]
    config: Option<String>,
    /// The task file (default: the home's sequential training tasks).
    #[arg(long)]
    tasks: Option<String>,
    /// Homes imitated on: seeds 0 to N−1.
    #[arg(long, default_value_t = 100)]
    train_layouts: u64,
    /// Held-out homes: seeds 1,000,000 onwards.
    #[arg(long, default_value_t = 40)]
    test_layouts: u64,
    /// Gradient steps (0: the untrained network, the floor).
    #[arg(long, default_value_t = 20_000)]
    updates: usize,
    /// Samples a step.
    #[arg(long, default_value_t = 256)]
    batch: usize,
    /// Adam's step size.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Random start cells per home and task in the greedy test.
    #[arg(long, default_value_t = 5)]
    starts: usize,
    /// Seeds the network and the draws.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

/// The first seed of the held-out homes: far from any training pool.
const TEST_SEEDS: u64 = 1_000_000;

pub fn run(args: &Args) -> CliResult {
    let DiagnoseCommand::Ceiling(a) = &args.command;
    let train = match &a.config {
        Some(path) => TrainConfig::from_toml(Path::new(path))
            .map_err(|e| CliError::Input(format!("{e:#}")))?,
        None => TrainConfig::default(),
    };
    train
        .validate()
        .map_err(|e| CliError::Input(format!("settings: {e}")))?;
    if a.train_layouts == 0 || a.test_layouts == 0 || a.batch == 0 {
        return Err(CliError::Input(
            "--train-layouts, --test-layouts and --batch must be positive".into(),
        ));
    }
    let mut arena = Arena::new();
    let tasks = match &a.tasks {
        Some(path) => load_tasks(&mut arena, path)?,
        None => {
            let (_, home, tasks) = lab::home::training_world();
            arena = home;
            tasks
        }
    };
    let cfg = lab::ceiling::CeilingConfig {
        trunk: a.trunk,
        train,
        train_layouts: 0..a.train_layouts,
        test_layouts: TEST_SEEDS..TEST_SEEDS + a.test_layouts,
        updates: a.updates,
        batch: a.batch,
        lr: a.lr,
        starts: a.starts,
        seed: a.seed,
    };
    let c = lab::ceiling::run(&arena, &tasks, &cfg)?;
    if a.json {
        return emit_json(&c);
    }
    emit(&format!(
        "ceiling (a diagnostic: imitation of the optimal actions)\n\
         observation        {} ({} wide), {} parameters\n\
         homes              {} imitated on, {} held out; {} steps of {}\n\
         optimal actions    {:.3} on training homes, {:.3} held out\n\
         normalised return  {:.3} on training homes, {:.3} held out ({:.3} finished)\n\
         cost               {:.2} ms a step\n",
        c.features,
        c.obs_dim,
        c.parameters,
        c.train_layouts,
        c.test_layouts,
        c.updates,
        c.batch,
        c.accuracy_train,
        c.accuracy_test,
        c.normalized_train,
        c.normalized_test,
        c.success_test,
        c.ms_per_update,
    ))
}
