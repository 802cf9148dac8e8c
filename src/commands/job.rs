//! A job's inputs as a role's flags name them, read with errors for the
//! user; the job's settings and directory are the [`job`] crate's.

use job::{AdaptConfig, JobDir, Setup, TrainConfig, layout, settings};
use ltl::Arena;

use super::CliError;

/// The training setup, settings and feature layout of a job directory.
pub fn train_setup(
    dir: &JobDir,
) -> Result<(Setup, TrainConfig, AdaptConfig, Vec<String>), CliError> {
    let spec = dir.spec().map_err(|e| CliError::Input(e.to_string()))?;
    let (cfg, adapt) = settings(&spec).map_err(|e| CliError::Input(e.to_string()))?;
    let map = super::load_map(&dir.file("train.map"))?;
    let mut arena = Arena::new();
    let tasks = super::load_tasks(&mut arena, &dir.file("train.ltl"))?;
    let props = layout(&map, &arena, &tasks);
    let setup = Setup::new(arena, tasks, map, &props, &cfg)
        .map_err(|e| CliError::Input(format!("{e:#}")))?;
    Ok((setup, cfg, adapt, props))
}
