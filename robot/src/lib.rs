//! The robot-side actor: one extraction attempt on a real Franka arm (the
//! paper's section V-C), planned by the same policy the fleet trains.
//!
//! - [`scene`]: the estimated scene (a scene file, or the mapping pipeline).
//! - [`plan`]: the policy's steps, in process or from a policy server, and
//!   their joint waypoints from the simulator on that scene.
//! - [`check`]: workspace box, joint limits and collision checks before any
//!   motion.
//! - [`arm`] / [`suction`]: the hardware behind small traits;
//!   [`franka_arm::FrankaArm`] (FCI through `franka-rs`),
//!   [`kinematic::KinematicArm`], [`suction::SerialSuction`],
//!   [`suction::FakeSuction`].
//! - [`attempt`]: the attempt itself (dry run unless asked to execute) and
//!   its record; [`telemetry`]: `safepicking_robot_*` metrics.
//!
//! All of it is blocking and single-threaded: a motion's 1 kHz FCI loop
//! runs on the calling thread inside [`arm::Arm::follow`].

pub mod arm;
pub mod attempt;
pub mod check;
pub mod error;
pub mod franka_arm;
pub mod kinematic;
pub mod model;
pub mod plan;
pub mod scene;
pub mod suction;
pub mod telemetry;

pub use arm::{Arm, ArmState, Executed, MotionLimits};
pub use attempt::{run_attempt, AttemptConfig, AttemptRecord, Outcome, Speeds};
pub use error::{Result, RobotError};
pub use model::{ArmKind, ArmModel};
