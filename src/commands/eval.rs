//! `mqmt eval`: greedy rollouts of a checkpoint from `A`, normalised by the
//! exact optimum.

use std::path::Path;

use job::Setup;
use learner::{Checkpoint, SubtaskFit, TaskResult, against_optimum, evaluate, load_checkpoint};
use ltl::Arena;
use serde::Serialize;

use super::{
    CliError, CliResult, check_max_steps, emit, emit_json, load_map, load_tasks, name_width,
};

#[derive(clap::Args)]
pub struct Args {
    /// A checkpoint written by `mqmt train`.
    #[arg(long)]
    checkpoint: String,
    /// The map to run on (its propositions must be the checkpoint's).
    #[arg(long)]
    map: String,
    /// The tasks to run.
    #[arg(long)]
    tasks: String,
    /// Episodes are capped at this many steps.
    #[arg(long, default_value_t = 100)]
    max_steps: u32,
    /// Also compare the Q-values with the exact ones (value iteration over
    /// the map): per sub-task, the share of free cells whose greedy action
    /// is optimal, and the RMS error. Where the greedy test from `A` says
    /// whether one path got there, this says how much of the map is
    /// learned.
    #[arg(long)]
    subtasks: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct Report {
    tasks: Vec<TaskResult>,
    mean_normalized: f64,
    success_rate: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    subtasks: Option<Vec<SubtaskFit>>,
}

pub fn run(args: &Args) -> CliResult {
    check_max_steps(args.max_steps)?;
    let (setup, ck) = setup_for_checkpoint(&args.checkpoint, &args.map, &args.tasks)?;
    let results = evaluate(&setup, &ck.learner, args.max_steps)?;
    let n = results.len().max(1) as f64;
    let report = Report {
        mean_normalized: results.iter().map(|r| r.normalized).sum::<f64>() / n,
        success_rate: results.iter().filter(|r| r.success).count() as f64 / n,
        tasks: results,
        subtasks: if args.subtasks {
            Some(against_optimum(&setup, &ck.learner)?)
        } else {
            None
        },
    };
    if args.json {
        return emit_json(&report);
    }
    let width = name_width(report.tasks.iter().map(|t| t.name.as_str()), 4);
    let mut text = format!(
        "{:<width$}  {:>7}  {:>5}  {:>7}  {:>10}  formula\n",
        "task", "success", "steps", "optimal", "normalised"
    );
    for t in &report.tasks {
        let show = |x: Option<usize>| x.map_or("-".to_string(), |k| k.to_string());
        text += &format!(
            "{:<width$}  {:>7}  {:>5}  {:>7}  {:>10.3}  {}\n",
            t.name,
            if t.success { "yes" } else { "no" },
            show(t.steps),
            show(t.optimal_steps),
            t.normalized,
            t.formula
        );
    }
    text += &format!(
        "mean normalised reward {:.3}, success {:.0}% (checkpoint trained {} steps)\n",
        report.mean_normalized,
        100.0 * report.success_rate,
        ck.training_steps
    );
    if let Some(fits) = &report.subtasks {
        text += "\noptimal greedy  rms error  cells  sub-task\n";
        for f in fits {
            text += &format!(
                "{:>13.1}%  {:>9.4}  {:>5}  {}\n",
                100.0 * f.optimal_share,
                f.rms_error,
                f.cells,
                f.formula
            );
        }
    }
    emit(&text)
}

/// Loads a checkpoint and builds the world of `map_path` and `tasks_path`
/// for it, refusing a map or tasks whose propositions are not the
/// checkpoint's, or features of another size.
pub fn setup_for_checkpoint(
    checkpoint: &str,
    map_path: &str,
    tasks_path: &str,
) -> Result<(Setup, Checkpoint), CliError> {
    let ck =
        load_checkpoint(Path::new(checkpoint)).map_err(|e| CliError::Input(format!("{e:#}")))?;
    let map = load_map(map_path)?;
    let mut arena = Arena::new();
    let tasks = load_tasks(&mut arena, tasks_path)?;
    learner::checkpoint::setup_for(ck, checkpoint, map, map_path, arena, tasks, tasks_path)
        .map_err(CliError::Input)
}
