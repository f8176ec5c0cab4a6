//! Errors of the learner core.

use std::path::PathBuf;

/// What can go wrong training, checkpointing or benchmarking.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// The loss of an update was NaN or infinite; the update was not applied.
    #[error("non-finite loss {loss} at iteration {iteration}: update skipped; restore the last checkpoint or lower the learning rate")]
    NonFiniteLoss { iteration: u64, loss: f64 },
    /// Parameters became non-finite; they are not saved.
    #[error("non-finite parameters at iteration {iteration}; refusing to continue or save")]
    NonFiniteParameters { iteration: u64 },
    /// A checkpoint is missing, incomplete, corrupt or for another network.
    #[error("checkpoint {path}: {msg}")]
    Checkpoint { path: PathBuf, msg: String },
    /// I/O with the path it happened on.
    #[error("I/O error on {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A configuration value is invalid.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// From the network crate (shapes, blobs, libtorch).
    #[error(transparent)]
    Net(#[from] qnet::QnetError),
    /// From libtorch directly.
    /// The replay service failed (learner process).
    #[error("replay service: {0}")]
    Replay(#[from] replay::ReplayError),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

impl LearnerError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        LearnerError::Io {
            path: path.into(),
            source,
        }
    }
    pub(crate) fn ckpt(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        LearnerError::Checkpoint {
            path: path.into(),
            msg: msg.into(),
        }
    }
}

/// Result alias of the crate.
pub type Result<T, E = LearnerError> = std::result::Result<T, E>;
