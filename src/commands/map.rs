//! `mqmt map generate`: a home laid out anew from a seed, in the map
//! format (`world::generate`).

use super::{CliError, CliResult, emit};

#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: MapCommand,
}

#[derive(clap::Subcommand)]
enum MapCommand {
    /// Generate a home with the paper's eight places, deterministic by seed.
    Generate(GenerateArgs),
}

#[derive(clap::Args)]
struct GenerateArgs {
    /// The layout's seed: the same seed gives the same home.
    #[arg(long)]
    seed: u64,
    /// The home's side, 17 to 31 (default: drawn from the seed).
    #[arg(long)]
    size: Option<usize>,
    /// The map file to write (default: standard output).
    #[arg(long)]
    out: Option<String>,
}

pub fn run(args: &Args) -> CliResult {
    let MapCommand::Generate(g) = &args.command;
    let home =
        ::world::generate(g.seed, g.size).map_err(|e| CliError::Input(format!("--size: {e}")))?;
    match &g.out {
        None => emit(&home.text),
        Some(path) => std::fs::write(path, &home.text)
            .map_err(|e| CliError::Input(format!("{path}: cannot write: {e}"))),
    }
}
