//! `mqmt render`: a picture of a map and, for a task, the path that solves
//! it. Until trained policies exist the path is the optimal one.

use std::path::Path;

use ::world::optimum;
use lab::render::{Overlay, render};
use learner::greedy_path;

use super::optimal::world;
use super::{CliError, CliResult, check_max_steps, load_map};

#[derive(clap::Args)]
pub struct Args {
    /// The map file.
    #[arg(long)]
    map: String,
    /// A task file, to draw the path of one of its tasks.
    #[arg(long, requires = "task")]
    tasks: Option<String>,
    /// The task (by name) whose path to draw.
    #[arg(long, requires = "tasks")]
    task: Option<String>,
    /// Draw the path this trained model takes (greedy, from A) instead of
    /// the optimal one.
    #[arg(long, requires = "task", conflicts_with = "network")]
    checkpoint: Option<String>,
    /// Draw the path this value-iteration network takes (greedy, from A;
    /// a `network.safetensors` that `mqmt homes` wrote) instead.
    #[arg(long, requires = "task")]
    network: Option<String>,
    /// The most moves of a policy's path.
    #[arg(long, default_value_t = 100)]
    max_steps: u32,
    /// The PNG to write.
    #[arg(long)]
    out: String,
}

pub fn run(args: &Args) -> CliResult {
    check_max_steps(args.max_steps)?;
    if !args.out.to_ascii_lowercase().ends_with(".png") {
        return Err(CliError::Input(format!(
            "--out {}: the picture is a PNG; name it *.png",
            args.out
        )));
    }
    let map_name = Path::new(&args.map)
        .file_name()
        .map_or(args.map.clone(), |n| n.to_string_lossy().into_owned());
    let (map, title, overlay) = match (&args.tasks, &args.task) {
        (Some(tasks), Some(name)) => {
            let (arena, set, map, world) = world(&args.map, tasks, 0.9)?;
            let Some(index) = set.tasks.iter().position(|t| t.name == *name) else {
                let names: Vec<_> = set.tasks.iter().map(|t| t.name.as_str()).collect();
                return Err(CliError::Input(format!(
                    "{tasks}: no task named '{name}' (the tasks are: {})",
                    names.join(", ")
                )));
            };
            let formula = ltl::print(&arena, set.tasks[index].formula);
            if let Some(file) = &args.network {
                let overlay = network_path(file, &map, &arena, &set, index, args.max_steps)?;
                return draw(
                    &map,
                    &format!("{map_name} — {name}: {formula}"),
                    Some(&overlay),
                    &args.out,
                );
            }
            if let Some(ck) = &args.checkpoint {
                let (setup, ck) = super::eval::setup_for_checkpoint(ck, &args.map, tasks)?;
                let (cells, success) = greedy_path(&setup, &ck.learner, index, args.max_steps)?;
                let outcome = if success { "done" } else { "not done" };
                let overlay = Overlay {
                    caption: format!("{name}: {} steps, {outcome} (policy)", cells.len() - 1),
                    cells: cells.iter().map(|&c| setup.world.row_col(c)).collect(),
                };
                return draw(
                    &setup.map,
                    &format!("{map_name} — {name}: {formula}"),
                    Some(&overlay),
                    &args.out,
                );
            }
            let best = optimum(&world, index, world.start()).ok_or_else(|| {
                CliError::Input(format!(
                    "{tasks}:{}: task '{name}' ({formula}) cannot be finished on {}",
                    set.tasks[index].line, args.map
                ))
            })?;
            let overlay = Overlay {
                caption: format!("{name}: {} steps (optimal)", best.steps),
                cells: best.path.iter().map(|&c| world.row_col(c)).collect(),
            };
            (
                map,
                format!("{map_name} — {name}: {formula}"),
                Some(overlay),
            )
        }
        _ => (load_map(&args.map)?, map_name, None),
    };
    draw(&map, &title, overlay.as_ref(), &args.out)
}

/// The greedy path of the value-iteration network in `file` on task
/// `index` of `set`, from `A`.
fn network_path(
    file: &str,
    map: &world::GridMap,
    arena: &ltl::Arena,
    set: &ltl::TaskSet,
    index: usize,
    max_steps: u32,
) -> Result<Overlay, CliError> {
    let bytes =
        std::fs::read(file).map_err(|e| CliError::Input(format!("{file}: cannot read: {e}")))?;
    let params =
        net::vin::from_bytes(&bytes).map_err(|e| CliError::Input(format!("{file}: {e}")))?;
    let home = learner::planning::Home::new(map, arena, set)
        .map_err(|e| CliError::Input(format!("{file} on this map: {e}")))?;
    let plan = learner::planning::plan(&params, &home);
    let (cells, done) = learner::planning::greedy_path(&plan, &home, index, max_steps as usize);
    let outcome = if done { "done" } else { "not done" };
    Ok(Overlay {
        caption: format!(
            "{}: {} steps, {outcome} (value-iteration network)",
            set.tasks[index].name,
            cells.len() - 1
        ),
        cells: cells.iter().map(|&c| home.world.row_col(c)).collect(),
    })
}

fn draw(map: &world::GridMap, title: &str, overlay: Option<&Overlay>, out: &str) -> CliResult {
    render(map, title, overlay, Path::new(out))?;
    Ok(())
}
