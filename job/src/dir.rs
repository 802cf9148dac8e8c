//! A job's directory on a worker: the spec and its files, as the worker
//! writes them and each role reads them.

use std::path::{Path, PathBuf};

use ltl::{Arena, TaskSet};
use mqmt_proto::v1::JobSpec;
use prost::Message;
use world::GridMap;

use crate::{AdaptConfig, JobError, Setup, TrainConfig, layout, settings};

/// Written in the job's `out/` once `train.safetensors` is uploaded:
/// training is over, and a learner started again adapts from it.
pub const TRAINED_MARK: &str = "train.uploaded";

/// A job's directory on a worker: the spec and its files.
#[derive(Clone, Debug)]
pub struct JobDir {
    /// The directory.
    pub dir: PathBuf,
}

impl JobDir {
    /// Writes `spec` into `dir` (created).
    pub fn write(dir: &Path, spec: &JobSpec) -> std::io::Result<JobDir> {
        std::fs::create_dir_all(dir)?;
        std::fs::write(dir.join("spec.pb"), spec.encode_to_vec())?;
        std::fs::write(dir.join("train.map"), &spec.map_text)?;
        std::fs::write(dir.join("train.ltl"), &spec.tasks_text)?;
        if !spec.adapt_map_text.is_empty() {
            std::fs::write(dir.join("adapt.map"), &spec.adapt_map_text)?;
            std::fs::write(dir.join("adapt.ltl"), &spec.adapt_tasks_text)?;
        }
        Ok(JobDir {
            dir: dir.to_path_buf(),
        })
    }

    /// Opens a directory the worker wrote.
    pub fn open(dir: &str) -> JobDir {
        JobDir {
            dir: PathBuf::from(dir),
        }
    }

    /// The spec.
    pub fn spec(&self) -> Result<JobSpec, JobError> {
        let path = self.dir.join("spec.pb");
        let bad = |reason: String| JobError::Spec {
            path: path.clone(),
            reason,
        };
        let bytes = std::fs::read(&path).map_err(|e| bad(format!("cannot read: {e}")))?;
        JobSpec::decode(&bytes[..]).map_err(|e| bad(format!("not a job spec: {e}")))
    }

    /// The job's id: its directory's name.
    pub fn id(&self) -> String {
        self.dir
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .to_string()
    }

    /// A file of the job.
    pub fn file(&self, name: &str) -> String {
        self.dir.join(name).display().to_string()
    }

    /// The job's training world as its settings build it, the settings,
    /// and the feature layout's propositions.
    pub fn setup(&self) -> Result<(Setup, TrainConfig, AdaptConfig, Vec<String>), JobError> {
        let (train, adapt) = settings(&self.spec()?)?;
        let (map, arena, tasks) = self.world("train.map", "train.ltl")?;
        let props = layout(&map, &arena, &tasks);
        let setup = Setup::new(arena, tasks, map, &props, &train)?;
        Ok((setup, train, adapt, props))
    }

    /// The adaptation phase's map and tasks (their files' paths name
    /// them), when the job has one.
    pub fn adaptation(&self) -> Result<Option<(GridMap, Arena, TaskSet)>, JobError> {
        if self.spec()?.adapt_map_text.is_empty() {
            return Ok(None);
        }
        self.world("adapt.map", "adapt.ltl").map(Some)
    }

    /// The map and tasks of the job's files `map` and `tasks`.
    fn world(&self, map: &str, tasks: &str) -> Result<(GridMap, Arena, TaskSet), JobError> {
        let read = |name: &str| {
            let path = self.dir.join(name);
            std::fs::read(&path).map_err(|e| JobError::Spec {
                path,
                reason: format!("cannot read: {e}"),
            })
        };
        let map = GridMap::parse_bytes(&self.file(map), &read(map)?)?;
        let mut arena = Arena::new();
        let tasks = TaskSet::parse_bytes(&mut arena, &self.file(tasks), &read(tasks)?)
            .map_err(|e| JobError::Tasks(e.errors.iter().map(|e| e.to_string()).collect()))?;
        Ok((map, arena, tasks))
    }
}
