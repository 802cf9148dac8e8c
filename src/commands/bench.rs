//! `mqmt bench`: every hot path measured on this machine, in one run
//! ([`lab::bench`]).

use lab::bench::{PARTS, Plan, PublishArgs};

use super::{CliError, CliResult};

#[derive(clap::Args)]
pub struct Args {
    /// Smaller runs: under a minute in all.
    #[arg(long)]
    quick: bool,
    /// One JSON object with the figures, instead of the table.
    #[arg(long)]
    json: bool,
    /// Only these measurements (comma-separated: env, actor, transport,
    /// learner, train), and only their figures (what `cargo bench --bench
    /// service` repeats for its statistics); `scaling` (never by default)
    /// is its own table: train runs with 1, 2 and 4 actors at replay
    /// ratios 1, 0.25 and 0.01.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    #[command(flatten)]
    publish: PublishArgs,
}

pub fn run(args: &Args) -> CliResult {
    if args.publish.publish.is_some() {
        return lab::bench::publish(&args.publish).map_err(CliError::Other);
    }
    if let Some(bad) = args.only.iter().find(|p| !PARTS.contains(&p.as_str())) {
        return Err(CliError::Input(format!(
            "--only {bad}: use {}",
            PARTS.join(", ")
        )));
    }
    let dir = std::env::temp_dir().join(format!("mqmt-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).map_err(anyhow::Error::from)?;
    let json = args.json;
    let say = |what: &str| {
        if !json {
            tracing::info!("bench: {what}");
        }
    };
    let plan = Plan {
        quick: args.quick,
        only: args.only.clone(),
    };
    let measured = if args.only.iter().any(|p| p == "scaling") {
        // Its own table, not part of the figures.
        let steps = if args.quick { 4_000 } else { 12_000 };
        lab::bench::scaling(&dir, steps, &say).map(Err)
    } else {
        lab::bench::run(&plan, &dir, &say).map(Ok)
    };
    let _ = std::fs::remove_dir_all(&dir);
    let figures = match measured.map_err(CliError::Other)? {
        Err(table) => return super::emit(&table),
        Ok(figures) => figures,
    };
    if json {
        let map: serde_json::Map<String, serde_json::Value> = figures
            .figures
            .iter()
            .map(|(k, v)| ((*k).to_string(), serde_json::json!(*v)))
            .collect();
        return super::emit(&format!("{}\n", serde_json::Value::Object(map)));
    }
    let mut table = String::from("| measurement | value |\n| --- | --- |\n");
    for (k, v) in figures.figures {
        table.push_str(&format!("| {k} | {v:.3} |\n"));
    }
    if let Some(summary) = figures.summary {
        table.push_str(&format!("\n{summary}\n"));
    }
    super::emit(&table)
}
