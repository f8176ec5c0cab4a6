//! Errors of the `qnet` crate.

/// What can go wrong building, running or loading a network.
#[derive(Debug, thiserror::Error)]
pub enum QnetError {
    /// An observation or batch has the wrong shape or values.
    #[error("bad input: {0}")]
    Input(String),
    /// A parameter blob is malformed, corrupt or for another network.
    #[error("parameter blob refused: {0}")]
    Blob(String),
    /// An unknown model or action-set name.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// An error from libtorch.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// Result alias of the crate.
pub type Result<T, E = QnetError> = std::result::Result<T, E>;
