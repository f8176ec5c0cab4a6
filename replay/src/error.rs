//! Errors of the replay core; timeouts and closure are variants callers match.

use std::path::PathBuf;
use std::time::Duration;

/// Which side of the rate limiter waited.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    Insert,
    Sample,
}

impl std::fmt::Display for Side {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Side::Insert => "insert",
            Side::Sample => "sample",
        })
    }
}

/// What can go wrong in the replay core.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The rate limiter kept the caller waiting past its timeout.
    #[error("{side} timed out after {waited:?}: {reason}")]
    Timeout {
        side: Side,
        waited: Duration,
        reason: String,
    },
    /// The table is shutting down.
    #[error("the replay table is closed")]
    Closed,
    /// The caller went away while it waited; nothing was drawn.
    #[error("the sampler went away while it waited; nothing was drawn")]
    Cancelled,
    /// An item or request is malformed; nothing was stored.
    #[error("invalid {what}: {msg}")]
    Invalid { what: &'static str, msg: String },
    /// Configuration that cannot work.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A checkpoint is missing, partial or corrupt.
    #[error("checkpoint {path}: {msg}")]
    Checkpoint { path: PathBuf, msg: String },
    /// A remote call failed (client side): the gRPC status code and message.
    #[error("replay service {code:?}: {message}")]
    Rpc { code: tonic::Code, message: String },
    /// Shared-memory transport (iceoryx2) failure: what was being done and why.
    #[error("shared-memory transport: {0}")]
    Shm(String),
    /// A blocking task (ingest start or stop, checkpoint) panicked or was
    /// cancelled.
    #[error("task: {0}")]
    Task(#[from] tokio::task::JoinError),
    /// No subscriber drained the shared-memory queue in time (the replay
    /// service is gone or overloaded); the step was not delivered.
    #[error("shared-memory transport: the replay service took no step within {0:?} (not running, or its queue stayed full)")]
    ShmUndelivered(Duration),
    /// I/O with the path it happened on.
    #[error("I/O error on {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

impl ReplayError {
    pub(crate) fn invalid(what: &'static str, msg: impl Into<String>) -> Self {
        ReplayError::Invalid {
            what,
            msg: msg.into(),
        }
    }
}

/// Result alias of the crate.
pub type Result<T, E = ReplayError> = std::result::Result<T, E>;
