//! `mqmt experiment`: every algorithm on a suite's worlds with the same
//! budgets and seeds; CSV, PNG plots and `report.md`. Reruns skip the
//! cells already finished.

use std::path::PathBuf;
use std::time::Instant;

use job::{AdaptConfig, TrainConfig};
use lab::experiment::{AdaptMap, Algorithm, Study, Suite, run_study, write_study};

use super::{CliError, CliResult};

#[derive(clap::Args)]
pub struct Args {
    /// `home-sequential`, `home-interleaving`, `lpopl-sequence` or `lpopl-interleaving`.
    #[arg(long)]
    suite: String,
    /// Seeds per algorithm (0, 1, ...).
    #[arg(long, default_value_t = 5)]
    seeds: u64,
    /// Comma-separated, of mqmt, lpopl-rs, lpopl-rs-context, mqmt-no-shaping, dqn, mql,
    /// e-ldgba, hrl-l, gnn-prog and untrained (MQMT's network never updated: the architecture's prior
    /// alone). Default: all of them.
    #[arg(long)]
    algorithms: Option<String>,
    /// Training steps per cell (default: 20,000 on the home suites, LPOPL's 100,000 on craft).
    #[arg(long)]
    train_steps: Option<u64>,
    /// Adaptation steps per cell (home suites; default 2,000).
    #[arg(long)]
    adapt_steps: Option<u64>,
    /// The craft maps the LPOPL suites run on, as a list such as `0,1,5` or a range `0-9`.
    #[arg(long, default_value = "0-9")]
    maps: String,
    /// Run no cell: write the figures and the report from the cells already finished under
    /// `--out`, whatever settings they record.
    #[arg(long)]
    report_only: bool,
    /// The map the home suites adapt on: `home-25` (the paper's) or `home-21` (the training map: the adaptation rule on new tasks alone).
    #[arg(long, default_value = "home-25")]
    adapt_map: String,
    /// Extra training lengths to adapt MQMT from, comma-separated (Fig. 3b/4b; the paper's: 10000,25000,75000,150000).
    #[arg(long)]
    lengths: Option<String>,
    /// A TOML file of training settings (as `mqmt train --config`).
    #[arg(long)]
    config: Option<String>,
    /// A TOML file of adaptation settings (as `mqmt adapt --config`).
    #[arg(long)]
    adapt_config: Option<String>,
    /// Cells at once (default: the machine's cores).
    #[arg(long)]
    workers: Option<usize>,
    /// Where to write the cells, CSVs, plots and report.md.
    #[arg(long, default_value = "mqmt-experiment")]
    out: String,
}

fn list<T>(
    flag: &str,
    text: &str,
    parse: impl Fn(&str) -> Result<T, String>,
) -> Result<Vec<T>, CliError> {
    text.split(',')
        .map(|s| parse(s.trim()).map_err(|e| CliError::Input(format!("--{flag} {text}: {e}"))))
        .collect()
}

pub fn run(args: &Args) -> CliResult {
    let study = study(args)?;
    let (suite, workers) = (study.suite, study.workers);
    let out = PathBuf::from(&args.out);
    std::fs::create_dir_all(&out)
        .map_err(|e| CliError::Input(format!("{}: cannot create: {e}", out.display())))?;
    let clock = Instant::now();
    tracing::info!(
        "experiment {}: {} algorithm(s) × {} seed(s), {} training steps per cell, {} worker(s)",
        suite.name(),
        study.algorithms.len(),
        study.seeds,
        study.train.steps,
        workers
    );
    let cells = run_study(&study, &out, |line| tracing::info!("{line}"))?;
    write_study(&study, &cells, &out, clock.elapsed().as_secs_f64())?;
    tracing::info!(
        "done in {:.1} min: wrote {}",
        clock.elapsed().as_secs_f64() / 60.0,
        out.join("report.md").display()
    );
    Ok(())
}

/// The study `args` describe, every flag checked.
fn study(args: &Args) -> Result<Study, CliError> {
    let suite = Suite::parse(&args.suite).map_err(|e| CliError::Input(format!("--suite: {e}")))?;
    let all = lab::experiment::ALGORITHMS.join(",");
    let names = args.algorithms.as_deref().unwrap_or(&all);
    let mut algorithms = list("algorithms", names, Algorithm::parse)?;
    algorithms.sort();
    algorithms.dedup();
    let lengths = match &args.lengths {
        Some(text) => list("lengths", text, |s| {
            s.parse::<u64>()
                .ok()
                .filter(|&n| n > 0)
                .ok_or_else(|| format!("'{s}' is not a positive step count"))
        })?,
        None => Vec::new(),
    };
    if args.seeds == 0 || args.seeds > 1_000 {
        return Err(CliError::Input("--seeds must lie in 1..=1000".into()));
    }
    let mut train = match &args.config {
        Some(path) => TrainConfig::from_toml(std::path::Path::new(path))
            .map_err(|e| CliError::Input(format!("{e:#}")))?,
        None => TrainConfig::default(),
    };
    train.steps = args
        .train_steps
        .unwrap_or(if suite.adapts() { 20_000 } else { 100_000 });
    train
        .validate()
        .map_err(|e| CliError::Input(format!("settings: {e}")))?;
    let mut adapt = match &args.adapt_config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| CliError::Input(format!("{path}: cannot read: {e}")))?;
            toml::from_str::<AdaptConfig>(&text)
                .map_err(|e| CliError::Input(format!("{path}: {e}")))?
        }
        None => AdaptConfig::default(),
    };
    if let Some(s) = args.adapt_steps {
        adapt.steps = s;
    }
    adapt
        .validate()
        .map_err(|e| CliError::Input(format!("adaptation settings: {e}")))?;
    let workers = args
        .workers
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let adapt_map = AdaptMap::parse(&args.adapt_map)
        .map_err(|e| CliError::Input(format!("--adapt-map: {e}")))?;
    let maps = if suite.adapts() {
        vec![0]
    } else {
        super::lpopl::parse_maps(&args.maps)?
    };
    Ok(Study {
        suite,
        maps,
        adapt_map,
        seeds: args.seeds,
        algorithms,
        train,
        adapt,
        lengths,
        workers,
        report_only: args.report_only,
    })
}
