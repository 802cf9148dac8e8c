//! Receiving a checkpoint upload: its first message names the job, the
//! phase and the size, every chunk follows the last, and the whole is
//! checked against its size, the limit and its sha256.

use mqmt_proto::v1::UploadCheckpointRequest;
use tokio_stream::StreamExt;
use tonic::{Status, Streaming};

use super::Service;
use crate::blobs::sha256_hex;
use crate::store::valid_job_id;

/// A checkpoint received whole.
pub(super) struct Upload {
    pub(super) job: String,
    pub(super) phase: String,
    pub(super) steps: u64,
    pub(super) bytes: Vec<u8>,
}

impl Service {
    /// Reads an upload's stream, refusing one over the limit, out of order,
    /// short, or not matching its sha256.
    pub(super) async fn receive(
        &self,
        mut stream: Streaming<UploadCheckpointRequest>,
    ) -> Result<Upload, Status> {
        let mut head: Option<(String, String, u64, String, u64)> = None;
        let mut bytes = Vec::new();
        while let Some(msg) = stream.next().await {
            let msg = msg?;
            let chunk = msg
                .chunk
                .ok_or_else(|| Status::invalid_argument("an upload message without a chunk"))?;
            if head.is_none() {
                valid_job_id(&msg.job_id)?;
                self.store.get(&msg.job_id)?;
                if chunk.total_size > self.limits.max_checkpoint {
                    return Err(Status::invalid_argument(format!(
                        "a {}-byte checkpoint; the limit is {}",
                        chunk.total_size, self.limits.max_checkpoint
                    )));
                }
                if !matches!(msg.phase.as_str(), "train" | "adapt") {
                    return Err(Status::invalid_argument("phase must be train or adapt"));
                }
                head = Some((
                    msg.job_id.clone(),
                    msg.phase.clone(),
                    msg.env_steps,
                    chunk.sha256.clone(),
                    chunk.total_size,
                ));
            }
            if chunk.offset != bytes.len() as u64 {
                return Err(Status::invalid_argument(format!(
                    "chunk at offset {} after {} bytes",
                    chunk.offset,
                    bytes.len()
                )));
            }
            if bytes.len() as u64 + chunk.data.len() as u64 > self.limits.max_checkpoint {
                return Err(Status::invalid_argument("the checkpoint is over the limit"));
            }
            bytes.extend_from_slice(&chunk.data);
        }
        let Some((job, phase, steps, sha, total)) = head else {
            return Err(Status::invalid_argument("an empty upload"));
        };
        if bytes.len() as u64 != total {
            return Err(Status::invalid_argument(format!(
                "got {} bytes of {total}",
                bytes.len()
            )));
        }
        if !sha.is_empty() && sha256_hex(&bytes) != sha.to_ascii_lowercase() {
            return Err(Status::invalid_argument(
                "the checkpoint does not match its sha256",
            ));
        }
        Ok(Upload {
            job,
            phase,
            steps,
            bytes,
        })
    }
}
