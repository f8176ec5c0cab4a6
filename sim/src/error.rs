//! The one error type of the `sim` crate.

use std::path::PathBuf;

/// Everything that can go wrong in the simulator. Variants carry the file,
/// seed or value at fault so that a message is actionable on its own.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The object-set specification names neither a built-in set nor a directory.
    #[error("unknown object set {0:?}: expected `ycb7` or a directory holding NAME/model.urdf")]
    UnknownObjectSet(String),
    /// A URDF or OBJ model could not be used.
    #[error("bad object model {path}: {msg}")]
    BadModel { path: PathBuf, msg: String },
    /// A cached pile file is missing, truncated, corrupt or for another object set.
    #[error("bad pile file {path}: {msg}")]
    BadPileFile { path: PathBuf, msg: String },
    /// An I/O error with the path it happened on.
    #[error("I/O error on {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A pile seed outside the valid range.
    #[error("pile seed {seed} is out of range: seeds are 0..{max} (0..8999 train, 9000..9999 evaluation)")]
    SeedOutOfRange { seed: u64, max: u64 },
    /// Pile generation could not place every object inside the bin.
    #[error("pile {seed}: generation failed: {reason}")]
    PileGeneration { seed: u64, reason: String },
    /// The pile has no object with a visibility strictly between the bounds.
    #[error("pile {seed}: no object with {lo} < visibility < {hi} to pick")]
    NoTarget { seed: u64, lo: f32, hi: f32 },
    /// No grasp candidate had an IK solution free of collisions with contact.
    #[error("pile {seed}: none of {tried} grasp candidates was reachable without collision")]
    NoGrasp { seed: u64, tried: usize },
    /// The perception stack did not find the target in its map of the pile.
    #[error("pile {seed}: the perception stack did not find the target")]
    NotPerceived { seed: u64 },
    /// A motion needed more physics steps than its limit allows.
    #[error("motion timed out: it needs {needed} physics steps, the limit is {limit}")]
    MotionTimeout { needed: usize, limit: usize },
    /// A configuration value is invalid.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// An environment method was called in the wrong phase of an episode.
    #[error("environment misuse: {0}")]
    EpisodeState(&'static str),
    /// An action index outside the action set.
    #[error("action {index} out of range: the action set has {len} actions")]
    ActionOutOfRange { index: usize, len: usize },
}

impl SimError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        SimError::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn model(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        SimError::BadModel {
            path: path.into(),
            msg: msg.into(),
        }
    }

    pub(crate) fn pile_file(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        SimError::BadPileFile {
            path: path.into(),
            msg: msg.into(),
        }
    }
}

/// Result alias of the crate.
pub type Result<T, E = SimError> = std::result::Result<T, E>;
