//! A job as submitted ([`JobSpec`]): its typed settings ([`settings`]), a
//! deployment's defaults under them ([`with_defaults`]), and the check
//! made before it is queued ([`validate`]), with the user's file names in
//! every error.

use std::path::PathBuf;

use crate::{AdaptConfig, Setup, SetupError, TrainConfig, layout};
use ltl::{Arena, TaskSet};
use mqmt_proto::v1::JobSpec;
use world::{GridMap, MapError};

/// Why a job cannot run as submitted; each names the user's file (and
/// the position, where there is one). What a client gets back as
/// `INVALID_ARGUMENT`.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    /// The settings file does not parse, or its settings cannot run.
    #[error("{file}: {reason}")]
    Settings {
        /// The settings file's name.
        file: String,
        /// What is wrong.
        reason: String,
    },
    /// The adaptation settings cannot run.
    #[error("adapt settings: {0}")]
    AdaptSettings(String),
    /// A map does not parse.
    #[error(transparent)]
    Map(#[from] MapError),
    /// A task file does not parse: every error in it, in order.
    #[error("{}", .0.join("; "))]
    Tasks(Vec<String>),
    /// A task names a proposition the map does not have.
    #[error("{tasks}:{pos}: proposition '{name}' {where_}")]
    UnknownProposition {
        /// The task file.
        tasks: String,
        /// Where in it.
        pos: ltl::Pos,
        /// The proposition.
        name: String,
        /// Which map lacks it, in words.
        where_: String,
    },
    /// A task cannot be finished on its map.
    #[error("{tasks}: task '{task}' cannot be finished on {map}")]
    Unfinishable {
        /// The task file.
        tasks: String,
        /// The task.
        task: String,
        /// The map.
        map: String,
    },
    /// The adaptation map's propositions are not the training map's.
    #[error("{map}: the map's propositions [{}] are not the training map's [{}]", .on_map.join(", "), .trained.join(", "))]
    OtherPropositions {
        /// The adaptation map.
        map: String,
        /// Its propositions.
        on_map: Vec<String>,
        /// The training map's.
        trained: Vec<String>,
    },
    /// The world cannot be set up.
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// A job directory's spec cannot be read.
    #[error("{}: {reason}", path.display())]
    Spec {
        /// The spec's file.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
}

/// The training and adaptation settings a spec asks for: its TOML holds
/// `mqmt train --config` keys, and an `[adapt]` table of `mqmt adapt`'s.
pub fn settings(spec: &JobSpec) -> Result<(TrainConfig, AdaptConfig), JobError> {
    let name = or_default(&spec.config_name, "config_toml");
    let bad = |reason: String| JobError::Settings {
        file: name.to_string(),
        reason,
    };
    let mut table: toml::Table =
        toml::from_str(&spec.config_toml).map_err(|e| bad(e.to_string()))?;
    let adapt = table.remove("adapt");
    let mut train: TrainConfig = table
        .try_into()
        .map_err(|e: toml::de::Error| bad(e.to_string()))?;
    if spec.steps > 0 {
        train.steps = spec.steps;
    }
    train.seed = spec.seed;
    train
        .validate()
        .map_err(|e| bad(format!("settings: {e}")))?;
    let mut adapt: AdaptConfig = match adapt {
        Some(v) => v
            .try_into()
            .map_err(|e: toml::de::Error| bad(format!("[adapt]: {e}")))?,
        None => AdaptConfig::default(),
    };
    if spec.adapt_steps > 0 {
        adapt.steps = spec.adapt_steps;
    }
    adapt.seed = spec.seed;
    adapt.validate().map_err(JobError::AdaptSettings)?;
    Ok((train, adapt))
}

/// A text file's contents, naming it when it cannot be read or is not
/// UTF-8.
pub fn read_text(path: &str) -> Result<String, JobError> {
    let bad = |reason: String| JobError::Spec {
        path: PathBuf::from(path),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|e| bad(format!("cannot read: {e}")))?;
    String::from_utf8(bytes).map_err(|e| {
        bad(format!(
            "not UTF-8 text (byte {})",
            e.utf8_error().valid_up_to()
        ))
    })
}

/// The spec of a submission read from its files (each named after its
/// path): the map and tasks, the map and tasks to adapt to, and the
/// settings.
pub fn from_files(
    map: &str,
    tasks: &str,
    adapt: Option<(&str, &str)>,
    config: Option<&str>,
) -> Result<JobSpec, JobError> {
    let mut spec = JobSpec {
        map_name: map.to_string(),
        map_text: read_text(map)?,
        tasks_name: tasks.to_string(),
        tasks_text: read_text(tasks)?,
        ..JobSpec::default()
    };
    if let Some((m, t)) = adapt {
        spec.adapt_map_name = m.to_string();
        spec.adapt_map_text = read_text(m)?;
        spec.adapt_tasks_name = t.to_string();
        spec.adapt_tasks_text = read_text(t)?;
    }
    if let Some(c) = config {
        spec.config_toml = read_text(c)?;
        spec.config_name = c.to_string();
    }
    Ok(spec)
}

/// A deployment's job defaults (`mqmt serve --job-defaults`) from the
/// text of the file `name`, checked as a job's settings would be.
pub fn defaults(name: &str, text: &str) -> Result<toml::Table, JobError> {
    let table: toml::Table = toml::from_str(text).map_err(|e| JobError::Settings {
        file: name.to_string(),
        reason: e.to_string(),
    })?;
    let probe = JobSpec {
        config_toml: text.to_string(),
        config_name: name.to_string(),
        ..JobSpec::default()
    };
    settings(&probe)?;
    Ok(table)
}

/// Puts `defaults` under the spec's own settings: its keys win, table by
/// table.
pub fn with_defaults(spec: &mut JobSpec, defaults: &toml::Table) -> Result<(), JobError> {
    let name = or_default(&spec.config_name, "config_toml");
    let bad = |reason: String| JobError::Settings {
        file: name.to_string(),
        reason,
    };
    let own: toml::Table = toml::from_str(&spec.config_toml).map_err(|e| bad(e.to_string()))?;
    fn merge(into: &mut toml::Table, over: toml::Table) {
        for (k, v) in over {
            match (into.get_mut(&k), v) {
                (Some(toml::Value::Table(a)), toml::Value::Table(b)) => merge(a, b),
                (_, v) => {
                    into.insert(k, v);
                }
            }
        }
    }
    let mut merged = defaults.clone();
    merge(&mut merged, own);
    spec.config_toml = toml::to_string(&merged).map_err(|e| bad(e.to_string()))?;
    Ok(())
}

fn parse_tasks(arena: &mut Arena, name: &str, text: &str) -> Result<TaskSet, JobError> {
    TaskSet::parse(arena, name, text)
        .map_err(|e| JobError::Tasks(e.errors.iter().map(|e| e.to_string()).collect()))
}

fn or_default<'a>(name: &'a str, fallback: &'a str) -> &'a str {
    if name.is_empty() { fallback } else { name }
}

/// The first proposition of `tasks` that is not in `known`, and where.
fn unknown_proposition(tasks: &TaskSet, known: &[String]) -> Option<(String, ltl::Pos)> {
    tasks
        .tasks
        .iter()
        .flat_map(|t| t.proposition_positions())
        .find(|(name, _)| !known.contains(name))
}

/// Checks everything a job needs before it is queued: maps and tasks
/// parse, every task can be finished, the adaptation map has the training
/// map's propositions, the settings are valid. `Err` names the file and
/// position.
pub fn validate(spec: &JobSpec) -> Result<(), JobError> {
    let (cfg, _) = settings(spec)?;
    let map_name = or_default(&spec.map_name, "map");
    let tasks_name = or_default(&spec.tasks_name, "tasks");
    let map = GridMap::parse(map_name, &spec.map_text)?;
    let mut arena = Arena::new();
    let tasks = parse_tasks(&mut arena, tasks_name, &spec.tasks_text)?;
    if let Some((name, pos)) = unknown_proposition(&tasks, map.props()) {
        return Err(JobError::UnknownProposition {
            tasks: tasks_name.to_string(),
            pos,
            name,
            where_: format!("does not appear on the map {map_name}"),
        });
    }
    let props = layout(&map, &arena, &tasks);
    let setup = Setup::new(arena, tasks, map, &props, &cfg)?;
    if let Some(i) = setup.optimal.iter().position(Option::is_none) {
        return Err(JobError::Unfinishable {
            tasks: tasks_name.to_string(),
            task: setup.tasks.tasks[i].name.clone(),
            map: map_name.to_string(),
        });
    }
    if spec.adapt_map_text.is_empty() {
        return Ok(());
    }
    let adapt_map_name = or_default(&spec.adapt_map_name, "adapt map");
    let adapt_tasks_name = or_default(&spec.adapt_tasks_name, "adapt tasks");
    let map = GridMap::parse(adapt_map_name, &spec.adapt_map_text)?;
    let mut on_map: Vec<String> = map.props().to_vec();
    on_map.sort();
    let mut sorted = props.clone();
    sorted.sort();
    if on_map != sorted {
        return Err(JobError::OtherPropositions {
            map: adapt_map_name.to_string(),
            on_map,
            trained: sorted,
        });
    }
    let mut arena = Arena::new();
    let tasks = parse_tasks(&mut arena, adapt_tasks_name, &spec.adapt_tasks_text)?;
    if let Some((name, pos)) = unknown_proposition(&tasks, &props) {
        return Err(JobError::UnknownProposition {
            tasks: adapt_tasks_name.to_string(),
            pos,
            name,
            where_: "is not on the training map".to_string(),
        });
    }
    let setup = Setup::new(arena, tasks, map, &props, &cfg)?;
    if let Some(i) = setup.optimal.iter().position(Option::is_none) {
        return Err(JobError::Unfinishable {
            tasks: adapt_tasks_name.to_string(),
            task: setup.tasks.tasks[i].name.clone(),
            map: adapt_map_name.to_string(),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_jobs_own_settings_override_the_defaults_key_by_key() {
        let defaults: toml::Table = toml::from_str(
            "steps = 5000\neval_every = 250\n[learner]\nlr = 0.001\n[adapt]\nsteps = 300\n",
        )
        .unwrap();
        let mut spec = JobSpec {
            config_toml: "eval_every = 100\n[learner]\nbatch_size = 64\n".into(),
            ..JobSpec::default()
        };
        with_defaults(&mut spec, &defaults).unwrap();
        let (train, adapt) = settings(&spec).unwrap();
        assert_eq!(train.steps, 5000);
        assert_eq!(train.eval_every, 100);
        assert_eq!(train.learner.lr, 0.001);
        assert_eq!(train.learner.batch_size, 64);
        assert_eq!(adapt.steps, 300);
        // A job's broken settings are still named.
        let mut bad = JobSpec {
            config_toml: "eval_every = [".into(),
            config_name: "job.toml".into(),
            ..JobSpec::default()
        };
        assert!(
            with_defaults(&mut bad, &defaults)
                .unwrap_err()
                .to_string()
                .starts_with("job.toml:")
        );
    }
}
