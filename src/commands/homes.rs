//! `mqmt homes`: the unseen-homes study (`lab::homes`): the
//! value-iteration network trained on generated homes, tested on held-out
//! ones, home-21 and home-25.

use std::path::PathBuf;

use lab::homes::{HomesConfig, Suite};
use learner::planning::{Layouts, PlanConfig};

use super::{CliError, CliResult, emit};

#[derive(clap::Args)]
pub struct Args {
    /// The paper's task suite.
    #[arg(long, value_enum, default_value = "sequential")]
    suite: Suite,
    /// The training pools, one curve point each: numbers of homes, or
    /// `fresh` (a new home every episode).
    #[arg(long, default_value = "100", value_delimiter = ',')]
    pools: Vec<String>,
    /// Seeds 0 to N−1.
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// Environment steps of training (all environments together).
    #[arg(long, default_value_t = 80_000)]
    steps: u64,
    /// Environments stepped together.
    #[arg(long, default_value_t = 8)]
    envs: usize,
    /// Adam's step size.
    #[arg(long, default_value_t = 0.02)]
    lr: f32,
    /// Threads an update plans its two homes on (the result is the same;
    /// 1, as every mqmt process computes, unless asked).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Held-out generated homes tested on.
    #[arg(long, default_value_t = 200)]
    test_homes: u64,
    /// The held-out homes: `test` (seeds from 1,000,000, what is
    /// reported) or `validation` (seeds from 2,000,000, where settings are
    /// chosen).
    #[arg(long, value_enum, default_value = "test")]
    held_out: lab::homes::HeldOut,
    /// Environment steps of the learning period on home-25.
    #[arg(long, default_value_t = 100)]
    adapt_steps: u64,
    /// The study's folder: its cells and report (a rerun reads back the
    /// cells whose settings match).
    #[arg(long)]
    out: String,
}

fn pool(text: &str) -> Result<Layouts, CliError> {
    if text == "fresh" {
        return Ok(Layouts::Fresh);
    }
    match text.parse::<u64>() {
        Ok(n) if n > 0 => Ok(Layouts::Pool(n)),
        _ => Err(CliError::Input(format!(
            "--pools: '{text}' is neither a positive number of homes nor 'fresh'"
        ))),
    }
}

pub fn run(args: &Args) -> CliResult {
    let pools = args
        .pools
        .iter()
        .map(|p| pool(p))
        .collect::<Result<Vec<_>, _>>()?;
    if args.seeds == 0 || args.envs == 0 || args.test_homes == 0 || args.steps == 0 {
        return Err(CliError::Input(
            "--seeds, --envs, --steps and --test-homes must be positive".into(),
        ));
    }
    if args.test_homes > 10_000 || args.envs > 1_024 || !(1..=64).contains(&args.threads) {
        return Err(CliError::Input(
            "--test-homes is at most 10,000, --envs at most 1,024 and --threads 1 to 64".into(),
        ));
    }
    if !(args.lr > 0.0 && args.lr.is_finite()) {
        return Err(CliError::Input("--lr must be a positive number".into()));
    }
    let cfg = HomesConfig {
        suite: args.suite,
        plan: PlanConfig {
            steps: args.steps,
            envs: args.envs,
            lr: args.lr,
            threads: args.threads,
            warmup: (args.steps / 10).min(8_000),
            epsilon: (1.0, 0.1, args.steps / 2),
            ..PlanConfig::default()
        },
        pools: pools.clone(),
        seeds: (0..args.seeds).collect(),
        test_homes: args.test_homes,
        held_out: args.held_out,
        adapt_steps: args.adapt_steps,
        out: PathBuf::from(&args.out),
    };
    let cells = lab::homes::run(&cfg)?;
    emit(&format!(
        "{}\n(wrote {}/report.md)\n",
        lab::homes::table(&cells, &pools),
        args.out
    ))
}
