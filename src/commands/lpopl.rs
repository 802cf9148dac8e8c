//! `mqmt lpopl`: LPOPL's benchmark protocol on its craft maps, with the
//! percentile curves as CSV and PNG and a summary table.

use std::path::{Path, PathBuf};

use job::TrainConfig;

use super::{CliError, CliResult};

#[derive(clap::Args)]
pub struct Args {
    /// `sequence`, `interleaving` or `both`.
    #[arg(long, default_value = "both")]
    suite: String,
    /// Maps to run, as a list such as `0,1,5` or a range `0-9`.
    #[arg(long, default_value = "0-9")]
    maps: String,
    /// Seeds per map.
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// Environment steps per run (LPOPL's protocol: 100,000).
    #[arg(long, default_value_t = 100_000)]
    steps: u64,
    /// A TOML file of training settings (the defaults are LPOPL's protocol:
    /// a greedy test every 1,000 steps, episodes capped at 100).
    #[arg(long)]
    config: Option<String>,
    /// Runs at once (default: the machine's cores).
    #[arg(long)]
    workers: Option<usize>,
    /// Where to write curve_<suite>.csv, curve_<suite>.png and summary.md.
    /// Each finished run is kept under `OUT/runs/`, and a rerun with the
    /// same OUT skips it (delete `runs/` after changing the settings).
    #[arg(long, default_value = "lpopl-report")]
    out: String,
}

/// Reads `--maps`: a list such as `0,1,5` or a range `0-9`.
pub(super) fn parse_maps(text: &str) -> Result<Vec<usize>, CliError> {
    let bad = || {
        CliError::Input(format!(
            "--maps {text}: use a list like 0,1,5 or a range like 0-9 (maps 0 to 9)"
        ))
    };
    let mut maps = Vec::new();
    for part in text.split(',') {
        let part = part.trim();
        if let Some((a, b)) = part.split_once('-') {
            let (a, b): (usize, usize) = (
                a.trim().parse().map_err(|_| bad())?,
                b.trim().parse().map_err(|_| bad())?,
            );
            if a > b {
                return Err(bad());
            }
            maps.extend(a..=b);
        } else {
            maps.push(part.parse().map_err(|_| bad())?);
        }
    }
    if maps.is_empty() || maps.iter().any(|&m| m > 9) {
        return Err(bad());
    }
    maps.sort_unstable();
    maps.dedup();
    Ok(maps)
}

pub fn run(args: &Args) -> CliResult {
    let suites: Vec<&str> = match args.suite.as_str() {
        "both" => vec!["sequence", "interleaving"],
        "sequence" | "interleaving" => vec![args.suite.as_str()],
        other => {
            return Err(CliError::Input(format!(
                "--suite {other}: use sequence, interleaving or both"
            )));
        }
    };
    let maps = parse_maps(&args.maps)?;
    if args.seeds == 0 {
        return Err(CliError::Input("--seeds must be at least 1".into()));
    }
    let mut cfg = match &args.config {
        Some(p) => {
            TrainConfig::from_toml(Path::new(p)).map_err(|e| CliError::Input(format!("{e:#}")))?
        }
        None => TrainConfig::default(),
    };
    cfg.steps = args.steps;
    cfg.validate()
        .map_err(|e| CliError::Input(format!("settings: {e}")))?;
    let out = PathBuf::from(&args.out);
    std::fs::create_dir_all(&out)
        .map_err(|e| CliError::Input(format!("{}: cannot create: {e}", out.display())))?;
    lab::lpopl::check_settings(&out.join("runs"), &cfg)?.map_err(CliError::Input)?;
    let workers = args
        .workers
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let summary = lab::lpopl::protocol(&suites, &maps, args.seeds, &cfg, workers, &out)?;
    super::emit(&summary)
}
