//! What can go wrong in training, adapting, and reading or writing
//! checkpoints: one enum, each variant naming what failed and where.

use std::path::{Path, PathBuf};

use crate::WriteError;
use job::SetupError;

/// An error of the learner library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The network's computation failed (candle).
    #[error(transparent)]
    Network(#[from] candle_core::Error),
    /// Settings that cannot run.
    #[error("{0}")]
    Settings(String),
    /// The tasks or the world could not be set up.
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// A checkpoint that cannot be read or used as asked.
    #[error("{}: {reason}", path.display())]
    Checkpoint {
        /// The checkpoint's file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A file that could not be written.
    #[error("writing {}: {reason}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
    /// The metrics could not be written.
    #[error(transparent)]
    Metrics(#[from] WriteError),
    /// The checkpoint's tasks do not hold on this map.
    #[error("{0}")]
    Tasks(String),
}

impl From<job::checkpoint::HeaderError> for Error {
    fn from(e: job::checkpoint::HeaderError) -> Self {
        Error::Checkpoint {
            path: e.path,
            reason: e.reason,
        }
    }
}

impl Error {
    /// A checkpoint at `path` that is wrong for `reason`.
    pub fn checkpoint(path: &Path, reason: impl std::fmt::Display) -> Error {
        Error::Checkpoint {
            path: path.to_path_buf(),
            reason: reason.to_string(),
        }
    }
}

/// The learner library's result.
pub type Result<T, E = Error> = std::result::Result<T, E>;
