//! A job's inputs as a role's flags name them, read with errors for the
//! user; the job's settings and directory are [`coordinator::job`]'s.

use learner::adapt::AdaptConfig;
use learner::{Setup, TrainConfig, layout};
use ltl::Arena;
use mqmt_proto::v1::JobSpec;

pub use coordinator::job::{JobDir, settings, validate, with_defaults};

use super::CliError;

/// A deployment's job defaults (`mqmt serve --job-defaults`), checked.
pub fn load_defaults(path: &str) -> Result<toml::Table, CliError> {
    let text = super::client::read_text(path)?;
    let table: toml::Table =
        toml::from_str(&text).map_err(|e| CliError::Input(format!("{path}: {e}")))?;
    let probe = JobSpec {
        config_toml: text,
        config_name: path.to_string(),
        ..JobSpec::default()
    };
    settings(&probe).map_err(|e| CliError::Input(e.to_string()))?;
    Ok(table)
}

/// Where a job's processes on one host meet: its directory and the
/// iceoryx2 channel from its actors to its replay shard.
#[derive(clap::Args)]
pub struct HostJob {
    /// The job's directory (written by the worker).
    #[arg(long)]
    pub job_dir: String,
    /// The iceoryx2 prefix of this host's deployment.
    #[arg(long, default_value = "mqmt_")]
    pub prefix: String,
    /// The iceoryx2 service from the job's actors to its replay shard.
    #[arg(long)]
    pub service: String,
}

impl HostJob {
    /// The shared-memory channel.
    pub fn channel(&self) -> replay::shm::Channel {
        replay::shm::Channel {
            prefix: self.prefix.clone(),
            service: self.service.clone(),
        }
    }
}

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
