//! A job's directory on a worker: the spec and its files, as the worker
//! writes them and each role reads them.

use std::path::{Path, PathBuf};

use mqmt_proto::v1::JobSpec;
use prost::Message;

use crate::JobError;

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

    /// A file of the job.
    pub fn file(&self, name: &str) -> String {
        self.dir.join(name).display().to_string()
    }
}
