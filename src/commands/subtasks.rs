//! `mqmt subtasks`: prints the extended set Φ̃ with each sub-task's v*.

use ltl::{Shaping, SubtaskId, print};
use serde::Serialize;

use super::{CliResult, Loaded, TaskArgs, check_gamma, emit, emit_json, name_width};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    input: TaskArgs,
    /// The discount for Alg. 1's value iteration.
    #[arg(long, default_value_t = 0.9)]
    gamma: f64,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct Report {
    count: usize,
    gamma: f64,
    labels: Vec<Vec<String>>,
    tasks: Vec<TaskRow>,
    subtasks: Vec<SubtaskRow>,
}

#[derive(Serialize)]
struct TaskRow {
    name: String,
    formula: String,
    /// The task's sub-task id, or "true"/"false".
    subtask: serde_json::Value,
}

#[derive(Serialize)]
struct SubtaskRow {
    id: u32,
    formula: String,
    value: f64,
}

fn id_json(s: SubtaskId) -> serde_json::Value {
    match s {
        SubtaskId::TRUE => "true".into(),
        SubtaskId::FALSE => "false".into(),
        s => s.0.into(),
    }
}

pub fn run(args: &Args) -> CliResult {
    check_gamma(args.gamma)?;
    let Loaded {
        arena,
        set,
        alphabet,
        subtasks,
        ..
    } = args.input.load()?;
    let shaping = Shaping::new(&subtasks, args.gamma);
    let report = Report {
        count: subtasks.count(),
        gamma: args.gamma,
        labels: alphabet
            .iter()
            .map(|(_, l)| l.props().map(|p| arena.prop_name(p).to_string()).collect())
            .collect(),
        tasks: set
            .tasks
            .iter()
            .zip(subtasks.roots())
            .map(|(t, &root)| TaskRow {
                name: t.name.clone(),
                formula: print(&arena, t.formula),
                subtask: id_json(root),
            })
            .collect(),
        subtasks: subtasks
            .ids()
            .map(|s| SubtaskRow {
                id: s.0,
                formula: print(&arena, subtasks.formula(s)),
                value: shaping.value(s),
            })
            .collect(),
    };
    if args.json {
        return emit_json(&report);
    }
    let mut text = format!(
        "{} sub-tasks over {} labels (γ = {}), not counting true and false\n",
        report.count,
        report.labels.len(),
        report.gamma
    );
    text += &format!("{:>5}  {:>9}  formula\n", "id", "v*");
    for row in &report.subtasks {
        text += &format!("{:>5}  {:>9.6}  {}\n", row.id, row.value, row.formula);
    }
    text += "\ntasks:\n";
    let width = name_width(report.tasks.iter().map(|t| t.name.as_str()), 0);
    for t in &report.tasks {
        let id = t.subtask.to_string();
        text += &format!(
            "  {:<width$}  → {:<5}  {}\n",
            t.name,
            id.trim_matches('"'),
            t.formula
        );
    }
    emit(&text)
}
