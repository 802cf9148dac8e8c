//! What a checkpoint's header says about where its run stands, read
//! without building its network: the worker reads it to choose the
//! checkpoint a job goes on from, and the learner writes these keys.

use std::collections::HashMap;
use std::path::Path;

/// The checkpoint format this version writes and reads (3: observations
/// carry per-move and two-goal route values, the network a gated head, and
/// the file a sample of the training replay).
pub const CHECKPOINT_FORMAT: &str = "mqmt-checkpoint-3";

/// The metadata key of the format.
pub const FORMAT: &str = "format";
/// The metadata key of the run's environment steps when it was written.
pub const TRAINING_STEPS: &str = "training_steps";
/// The metadata key of the transitions a resumable checkpoint's run had
/// taken in.
pub const RESUME_INSERTED: &str = "resume.inserted";
/// The metadata key of the updates a resumable checkpoint's run had made.
pub const RESUME_UPDATES: &str = "resume.updates";

/// Why a checkpoint's header cannot be read; names the file.
#[derive(Debug, thiserror::Error)]
#[error("{}: {reason}", path.display())]
pub struct HeaderError {
    /// The checkpoint.
    pub path: std::path::PathBuf,
    /// What is wrong.
    pub reason: String,
}

/// A checkpoint's header.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Header {
    /// The run's environment steps when it was written.
    pub training_steps: u64,
    /// (transitions, updates) of a checkpoint written in the middle of
    /// training, which a run can go on from; `None` for a final one.
    pub resume: Option<(u64, u64)>,
}

impl Header {
    /// Reads the header of the checkpoint at `path`, checking that the
    /// file is whole (every tensor inside it) and of this format.
    pub fn read(path: &Path) -> Result<Header, HeaderError> {
        let bad = |reason: String| HeaderError {
            path: path.to_path_buf(),
            reason,
        };
        let (bytes, meta) = read_metadata(path)?;
        safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| bad(format!("not a readable checkpoint: {e}")))?;
        let field = |k: &str| {
            meta.get(k)
                .ok_or_else(|| bad(format!("the checkpoint has no '{k}' metadata")))
        };
        if field(FORMAT)? != CHECKPOINT_FORMAT {
            return Err(bad(format!(
                "unknown checkpoint format '{}'",
                field(FORMAT)?
            )));
        }
        let training_steps = field(TRAINING_STEPS)?
            .parse()
            .map_err(|e| bad(format!("its '{TRAINING_STEPS}' metadata: {e}")))?;
        Ok(Header {
            training_steps,
            resume: resume_of(&meta),
        })
    }
}

/// The (transitions, updates) of a checkpoint to resume from, reading only
/// its header; `None` for a checkpoint that cannot be resumed from (a
/// final one, or an older format).
pub fn resume_counts(path: &Path) -> Result<Option<(u64, u64)>, HeaderError> {
    Ok(resume_of(&read_metadata(path)?.1))
}

fn resume_of(meta: &HashMap<String, String>) -> Option<(u64, u64)> {
    let count = |k: &str| meta.get(k).and_then(|v| v.parse::<u64>().ok());
    count(RESUME_INSERTED).zip(count(RESUME_UPDATES))
}

/// The bytes of the checkpoint at `path` and its metadata, read from its
/// header alone.
fn read_metadata(path: &Path) -> Result<(Vec<u8>, HashMap<String, String>), HeaderError> {
    let bad = |reason: String| HeaderError {
        path: path.to_path_buf(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|e| bad(format!("cannot read: {e}")))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| bad(format!("not a readable checkpoint: {e}")))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    Ok((bytes, meta))
}
