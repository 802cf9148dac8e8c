//! The mqmt coordinator: jobs in an embedded SQLite file ([`store`]),
//! checkpoints as content-addressed files ([`blobs`]), the gRPC job API
//! that users and workers call ([`service`]) behind an optional bearer
//! token ([`auth`]), the process that serves it ([`server::run`]), and
//! the worker that runs a job's processes on a host ([`worker`]).

pub use mqmt_proto::auth;
pub mod blobs;
pub mod download;
pub mod server;
pub mod service;
pub mod slots;
pub mod store;
pub mod worker;

/// What a coordinator call can fail with; each maps to one gRPC code.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The request is malformed (INVALID_ARGUMENT).
    #[error("{0}")]
    Invalid(String),
    /// No such job or checkpoint (NOT_FOUND).
    #[error("{0}")]
    NotFound(String),
    /// The data directory's disk is full (RESOURCE_EXHAUSTED).
    #[error("{0}")]
    Full(String),
    /// Anything else (INTERNAL).
    #[error("{0}")]
    Other(String),
}

/// Whether an I/O error is a full disk (ENOSPC, or EDQUOT: over quota).
pub fn is_full(e: &std::io::Error) -> bool {
    matches!(e.raw_os_error(), Some(28 | 122))
}

impl From<rusqlite::Error> for Error {
    fn from(e: rusqlite::Error) -> Self {
        match e.sqlite_error_code() {
            Some(rusqlite::ErrorCode::DiskFull) => {
                Error::Full(format!("job store: the data directory is full ({e})"))
            }
            _ => Error::Other(format!("job store: {e}")),
        }
    }
}

impl From<prost::DecodeError> for Error {
    fn from(e: prost::DecodeError) -> Self {
        Error::Other(format!("job store: a stored record does not decode: {e}"))
    }
}

impl From<Error> for tonic::Status {
    fn from(e: Error) -> Self {
        match e {
            Error::Invalid(m) => tonic::Status::invalid_argument(m),
            Error::NotFound(m) => tonic::Status::not_found(m),
            Error::Full(m) => tonic::Status::resource_exhausted(m),
            Error::Other(m) => tonic::Status::internal(m),
        }
    }
}

/// The coordinator's results.
pub type Result<T> = std::result::Result<T, Error>;
