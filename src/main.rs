//! `mqmt`: one binary whose subcommands are both the user's CLI and the
//! process roles. Bad input exits with code 2 and a message naming the file
//! and position; other failures exit with 1.

mod commands;

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use job::roles::{LogFormat, Role};

/// Training allocates and frees many small tensors per update; glibc's
/// allocator gives their pages back and faults them in again (650,000 page
/// faults in 3,000 LPOPL steps), mimalloc keeps them. Results are the same
/// to every digit.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Temporal-logic guided meta Q-learning of multiple tasks.
#[derive(Parser)]
#[command(name = "mqmt", version, about, long_about = None)]
struct Cli {
    /// How log lines are written on standard error: `text` for people,
    /// `json` (one object a line) for a cluster's log collector. Which
    /// lines: `RUST_LOG` (default `info`).
    #[arg(
        long,
        global = true,
        value_enum,
        default_value_t,
        env = "MQMT_LOG_FORMAT"
    )]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Command,
}

/// Logs go to standard error (standard output carries commands' results),
/// filtered by `RUST_LOG`.
fn init_logs(format: LogFormat) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    // Colours only for a person at a terminal, not in a role's log file.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let logs = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(ansi)
        .with_target(false);
    let _ = match format {
        LogFormat::Text => logs.try_init(),
        LogFormat::Json => logs.json().try_init(),
    };
}

#[derive(Subcommand)]
enum Command {
    /// Validate a task file (and, given a map, that every task can be done on it).
    Check(commands::check::Args),
    /// Print the extended sub-task set Φ̃ of a task file, with each v*.
    Subtasks(commands::subtasks::Args),
    /// The fewest actions from the start for each task on a map (exact, by search).
    Optimal(commands::optimal::Args),
    /// Generate maps: homes laid out anew from a seed.
    Map(commands::map::Args),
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
    /// The unseen-homes study: the value-iteration network on generated homes.
    Homes(commands::homes::Args),
    /// LPOPL's benchmark protocol on its craft maps: percentile curves and a summary.
    Lpopl(commands::lpopl::Args),
    /// Diagnostics: what an observation can carry to unseen homes (not training).
    Diagnose(commands::diagnose::Args),
    /// Every hot path measured on this machine, in one run.
    Bench(commands::bench::Args),
    /// The coordinator: jobs over gRPC, kept in SQLite, run by workers.
    Serve(job::roles::ServeArgs),
    /// Submit a job to a running `mqmt serve`; prints its id.
    Submit(commands::client::SubmitArgs),
    /// List the jobs of a running `mqmt serve`.
    Jobs(commands::client::JobsArgs),
    /// Follow a job to its end (exit 0 when it succeeds, 1 otherwise).
    Watch(commands::client::WatchArgs),
    /// Cancel a job.
    Cancel(commands::client::CancelArgs),
    /// Download a job's checkpoint (its sha256 checked).
    Download(commands::client::DownloadArgs),
    /// The processes a worker starts (and the worker itself).
    #[command(flatten)]
    Role(Role),
}

/// One compute thread per process unless `RAYON_NUM_THREADS` says
/// otherwise ([`learner::startup::ONE_COMPUTE_THREAD`]); returns why not
/// when the process could not be started again with it (candle's default
/// then stands).
fn one_compute_thread_by_default() -> Option<std::io::Error> {
    learner::startup::restart_with_defaults(&[learner::startup::ONE_COMPUTE_THREAD])
}

/// Tells the user why the command failed: the line `error: FILE:LINE:COL:
/// ...` a person reads (and tests match), or with `--log-format json` the
/// same as a log record, as a cluster's collector reads every line.
fn report(e: &commands::CliError, format: LogFormat) {
    match format {
        LogFormat::Json => tracing::error!(exit_code = e.exit_code(), "{e}"),
        LogFormat::Text => {
            use std::io::Write;
            let _ = writeln!(std::io::stderr(), "{e}");
        }
    }
}

fn main() -> ExitCode {
    let not_restarted = one_compute_thread_by_default();
    let cli = Cli::parse();
    init_logs(cli.log_format);
    if let Some(err) = not_restarted {
        tracing::warn!("could not set one compute thread ({err}); going on with candle's default");
    }
    let result = match cli.command {
        Command::Check(args) => commands::check::run(&args),
        Command::Subtasks(args) => commands::subtasks::run(&args),
        Command::Optimal(args) => commands::optimal::run(&args),
        Command::Map(args) => commands::map::run(&args),
        Command::Render(args) => commands::render::run(&args),
        Command::Train(args) => commands::train::run(&args),
        Command::Adapt(args) => commands::adapt::run(&args),
        Command::Eval(args) => commands::eval::run(&args),
        Command::Experiment(args) => commands::experiment::run(&args),
        Command::Homes(args) => commands::homes::run(&args),
        Command::Lpopl(args) => commands::lpopl::run(&args),
        Command::Diagnose(args) => commands::diagnose::run(&args),
        Command::Bench(args) => commands::bench::run(&args),
        Command::Serve(args) => commands::serve::run(&args),
        Command::Submit(args) => commands::client::submit(&args),
        Command::Jobs(args) => commands::client::jobs(&args),
        Command::Watch(args) => match commands::client::watch(&args) {
            Ok(code) => return ExitCode::from(code),
            Err(e) => Err(e),
        },
        Command::Cancel(args) => commands::client::cancel(&args),
        Command::Download(args) => commands::client::download(&args),
        Command::Role(Role::Worker(args)) => commands::worker::run(&args, cli.log_format),
        Command::Role(Role::Replay(args)) => commands::replay::run(&args),
        Command::Role(Role::Learner(args)) => match commands::learner::run(&args) {
            Ok(code) => return ExitCode::from(code),
            Err(e) => Err(e),
        },
        Command::Role(Role::Actor(args)) => commands::actor::run(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            report(&e, cli.log_format);
            ExitCode::from(e.exit_code())
        }
    }
}
