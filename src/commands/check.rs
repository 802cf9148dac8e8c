//! `mqmt check`: validates a task file.

use ltl::{Arena, DEFAULT_MAX_FORMULAS, SubtaskId, Subtasks, print};

use super::{AlphabetKind, CliError, CliResult, alphabet, emit, load_map, load_tasks};

#[derive(clap::Args)]
pub struct Args {
    /// The task file: one `name: formula` per line.
    #[arg(long)]
    tasks: String,
    /// A map: also check that every proposition appears on it and every
    /// task can be finished there.
    #[arg(long)]
    map: Option<String>,
    /// The labels a step can carry, when no map is given.
    #[arg(long, value_enum, default_value_t)]
    alphabet: AlphabetKind,
}

pub fn run(args: &Args) -> CliResult {
    let mut arena = Arena::new();
    let set = load_tasks(&mut arena, &args.tasks)?;
    let mut problems = Vec::new();
    let map = args.map.as_deref().map(load_map).transpose()?;
    if let (Some(path), Some(map)) = (&args.map, &map) {
        for task in &set.tasks {
            for (name, pos) in task.proposition_positions() {
                if !map.props().contains(&name) {
                    problems.push(format!(
                        "{}:{pos}: proposition '{name}' does not appear on the map {path}",
                        args.tasks
                    ));
                }
            }
        }
    }
    let map_ref = args.map.as_deref().zip(map.as_ref());
    let alphabet = alphabet(&mut arena, map_ref, args.alphabet)?;
    let subtasks = Subtasks::build(&mut arena, &set.formulas(), &alphabet, DEFAULT_MAX_FORMULAS)
        .map_err(|e| CliError::Input(format!("{}: {e}", args.tasks)))?;
    let place = args
        .map
        .as_deref()
        .map_or("when a step carries the labels chosen".to_string(), |m| {
            format!("on the map {m}")
        });
    for (task, &root) in set.tasks.iter().zip(subtasks.roots()) {
        let formula = print(&arena, task.formula);
        let col = task.offset
            + 1
            + task
                .source
                .chars()
                .take_while(|c| c.is_whitespace())
                .count();
        if root == SubtaskId::FALSE {
            problems.push(format!(
                "{}:{}:{col}: task '{}' ({formula}) can never be finished {place}",
                args.tasks, task.line, task.name
            ));
        } else if root == SubtaskId::TRUE {
            problems.push(format!(
                "{}:{}:{col}: task '{}' ({formula}) holds whatever happens: there is nothing to learn",
                args.tasks, task.line, task.name
            ));
        }
    }
    if !problems.is_empty() {
        return Err(CliError::Input(problems.join("\nerror: ")));
    }
    emit(&format!(
        "ok: {} tasks, {} propositions, {} sub-tasks ({})\n",
        set.len(),
        set.tasks
            .iter()
            .fold(0, |bits, t| bits | arena.props_of(t.formula).0)
            .count_ones(),
        subtasks.count(),
        args.tasks
    ))
}
