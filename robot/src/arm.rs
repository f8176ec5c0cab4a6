//! The arm behind one small trait, and the motion limits it moves under.

use std::sync::atomic::AtomicBool;

use serde::Serialize;
use sim::panda::{Joints, DOF};

use crate::error::Result;
use crate::model::ArmModel;

/// The share of the position-dependent velocity envelope a motion may use
/// (the robot's own limiter clamps at the envelope, and the controller
/// refuses what is even slightly past it).
pub const ENVELOPE_SHARE: f64 = 0.8;

/// Per-joint velocity, acceleration and jerk limits of one motion
/// (rad/s, rad/s^2, rad/s^3).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct MotionLimits {
    pub velocity: [f64; DOF],
    pub acceleration: [f64; DOF],
    pub jerk: [f64; DOF],
}

impl MotionLimits {
    /// `fraction` (0, 1] of the model's limits. Velocity scales by it,
    /// acceleration by its square and jerk by its cube, which is what
    /// slowing a trajectory down in time by `1 / fraction` does.
    pub fn scaled(model: &ArmModel, fraction: f64) -> Self {
        let f = fraction.clamp(1e-3, 1.0);
        Self {
            velocity: model.max_velocity.map(|v| v * f),
            acceleration: model.max_acceleration.map(|v| v * f * f),
            jerk: model.max_jerk.map(|v| v * f * f * f),
        }
    }
}

impl MotionLimits {
    /// The per-joint limits of the jerk-limited generator for the motion
    /// from `from` through `waypoints` on `model`: these limits, each
    /// velocity also under [`ENVELOPE_SHARE`] of the model's velocity
    /// envelope along the path (and at least 1 mrad/s).
    pub fn generator(
        &self,
        model: &ArmModel,
        from: &Joints,
        waypoints: &[Joints],
    ) -> [franka::OtgLimits; DOF] {
        let cap = model.velocity_cap(from, waypoints);
        std::array::from_fn(|i| franka::OtgLimits {
            max_velocity: self.velocity[i].min(ENVELOPE_SHARE * cap[i]).max(1e-3),
            max_acceleration: self.acceleration[i],
            max_jerk: self.jerk[i],
        })
    }
}

/// The arm's measured state.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ArmState {
    /// Measured joint positions (rad).
    pub q: Joints,
    /// Measured joint velocities (rad/s).
    pub dq: Joints,
}

/// What one motion did: the measured joint positions when each waypoint
/// was reached (one per waypoint, in order), and samples on the way every
/// 10 ms: `(seconds since the motion started, measured q, commanded q)`.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Executed {
    pub reached: Vec<Joints>,
    pub samples: Vec<(f64, Joints, Joints)>,
}

/// A robot arm under joint-position control.
///
/// Every call blocks until done. Implementations stop the arm (braking
/// within the limits) and return an error on any robot error, after which
/// the arm is at rest and may refuse motions until [`Arm::recover`]; and
/// they brake to rest and return [`crate::RobotError::Stopped`] once `stop`
/// is set.
pub trait Arm {
    /// The measured state.
    fn state(&mut self) -> Result<ArmState>;
    /// Moves through `waypoints` in order, coming to rest at each (a
    /// jerk-limited profile under `limits`), appending what was measured to
    /// `out` as it goes (so that a motion that fails keeps its samples).
    fn follow(
        &mut self,
        waypoints: &[Joints],
        limits: &MotionLimits,
        stop: &AtomicBool,
        out: &mut Executed,
    ) -> Result<()>;
    /// Brings the arm to rest now and ends any motion.
    fn stop(&mut self) -> Result<()>;
    /// Clears a robot error so that the arm takes commands again.
    fn recover(&mut self) -> Result<()>;
}

/// The largest per-joint distance between two configurations (rad).
pub fn max_joint_distance(a: &Joints, b: &Joints) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}
