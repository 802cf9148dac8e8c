//! `mqmt check`: validates a task file.

use ltl::{SubtaskId, print};

use super::{AlphabetKind, CliError, CliResult, Loaded, TaskArgs, emit};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    input: TaskArgs,
}

pub fn run(args: &Args) -> CliResult {
    let args = &args.input;
    let Loaded {
        arena,
        set,
        map,
        subtasks,
        ..
    } = args.load()?;
    let mut problems = Vec::new();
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
    let place = match (&args.map, args.alphabet) {
        (Some(m), _) => format!("on the map {m}"),
        (None, AlphabetKind::Singletons) => "when each step carries at most one proposition, as on a grid map (--alphabet powerset allows several)".to_string(),
        (None, AlphabetKind::Powerset) => "on any sequence of labels".to_string(),
    };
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
