//! `mqmt`: one binary whose subcommands are both the user's CLI and the
//! process roles. Bad input exits with code 2 and a message naming the file
//! and position; other failures exit with 1.

mod commands;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Temporal-logic guided meta Q-learning of multiple tasks.
#[derive(Parser)]
#[command(name = "mqmt", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Validate a task file (and, given a map, that every task can be done on it).
    Check(commands::check::Args),
    /// Print the extended sub-task set Φ̃ of a task file, with each v*.
    Subtasks(commands::subtasks::Args),
    /// The fewest actions from the start for each task on a map (exact, by search).
    Optimal(commands::optimal::Args),
    /// Draw a map (and the path that solves a task) as a PNG.
    Render(commands::render::Args),
    /// Train a meta Q-model (default: the paper's home world, embedded).
    Train(commands::train::Args),
    /// Adapt a checkpoint to new tasks (and a new map) with little new data.
    Adapt(commands::adapt::Args),
    /// Greedy rollouts of a checkpoint, normalised by the exact optimum.
    Eval(commands::eval::Args),
    /// Every algorithm on a suite with the same budgets and seeds: the paper's figures.
    Experiment(commands::experiment::Args),
    /// LPOPL's benchmark protocol on its craft maps: percentile curves and a summary.
    Lpopl(commands::lpopl::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Check(args) => commands::check::run(&args),
        Command::Subtasks(args) => commands::subtasks::run(&args),
        Command::Optimal(args) => commands::optimal::run(&args),
        Command::Render(args) => commands::render::run(&args),
        Command::Train(args) => commands::train::run(&args),
        Command::Adapt(args) => commands::adapt::run(&args),
        Command::Eval(args) => commands::eval::run(&args),
        Command::Experiment(args) => commands::experiment::run(&args),
        Command::Lpopl(args) => commands::lpopl::run(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{e}");
            ExitCode::from(e.exit_code())
        }
    }
}
