//! The crate's error type.

/// What can go wrong in an attempt. Every variant says what and why in its
/// message; [`RobotError::Robot`] carries the controller's own reason.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    #[error("configuration: {0}")]
    Config(String),
    #[error("scene: {0}")]
    Scene(String),
    #[error("planning: {0}")]
    Plan(String),
    /// A check refused the plan before anything moved.
    #[error("plan refused before any motion: {0}")]
    Refused(String),
    /// The arm reported an error (connection, reflex, limit violation).
    #[error("robot: {0}")]
    Robot(String),
    #[error("suction: {0}")]
    Suction(String),
    /// The operator stopped the attempt (Ctrl-C).
    #[error("stopped by the operator")]
    Stopped,
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
}

impl From<franka::FrankaError> for RobotError {
    fn from(e: franka::FrankaError) -> Self {
        RobotError::Robot(e.to_string())
    }
}

impl From<sim::SimError> for RobotError {
    fn from(e: sim::SimError) -> Self {
        RobotError::Plan(e.to_string())
    }
}

pub type Result<T, E = RobotError> = std::result::Result<T, E>;
