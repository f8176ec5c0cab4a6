//! The arm model: which Franka arm, its joint limits, its velocity,
//! acceleration and jerk limits and the flange-to-tool transform. Both the
//! planner's IK ([`ArmModel::kinematics`]) and the controller read it.

use franka::rate_limiting;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};
use sim::panda::{Panda, DOF};

use crate::error::{Result, RobotError};

/// The two arms FCI drives.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ArmKind {
    /// The Franka Emika Robot (Panda), FCI v5.
    Panda,
    /// The Franka Research 3, FCI v10.
    Fr3,
}

impl std::str::FromStr for ArmKind {
    type Err = RobotError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "panda" | "fer" => Ok(Self::Panda),
            "fr3" => Ok(Self::Fr3),
            _ => Err(RobotError::Config(format!(
                "arm {s:?}: expected panda or fr3"
            ))),
        }
    }
}

impl std::fmt::Display for ArmKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Panda => "panda",
            Self::Fr3 => "fr3",
        })
    }
}

/// An arm's limits and tool. [`ArmModel::panda`] and [`ArmModel::fr3`] are
/// libfranka's numbers (through `franka-rs`); a configuration file may
/// narrow them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmModel {
    pub kind: ArmKind,
    /// Joint position limits, lower and upper (rad).
    pub lower: [f64; DOF],
    pub upper: [f64; DOF],
    /// Joint velocity (rad/s), acceleration (rad/s^2) and jerk (rad/s^3)
    /// limits; motions are planned at a fraction of them.
    pub max_velocity: [f64; DOF],
    pub max_acceleration: [f64; DOF],
    pub max_jerk: [f64; DOF],
    /// Flange to the suction cup's tip: x, y, z (m), then a quaternion
    /// x, y, z, w. The tip's z axis is the suction axis.
    pub flange_to_tool: [f64; 7],
    /// The planner's IK keeps to the joint ranges shrunk about their
    /// centres to this fraction (0.96 in the paper).
    pub ik_range_fraction: f64,
}

impl ArmModel {
    /// The Panda (FER): libfranka's `kMaxJoint*` and the FER URDF's limits.
    pub fn panda() -> Self {
        let (lower, upper) = rate_limiting::fer::JOINT_POSITION_LIMITS;
        Self {
            kind: ArmKind::Panda,
            lower,
            upper,
            max_velocity: rate_limiting::fer::MAX_JOINT_VELOCITY,
            max_acceleration: rate_limiting::fer::MAX_JOINT_ACCELERATION,
            max_jerk: rate_limiting::fer::MAX_JOINT_JERK,
            flange_to_tool: [0.0, 0.0, sim::panda::TOOL_LENGTH, 0.0, 0.0, 0.0, 1.0],
            ik_range_fraction: 0.96,
        }
    }

    /// The FR3: its URDF's limits and velocity caps, libfranka's v10
    /// acceleration and jerk limits.
    pub fn fr3() -> Self {
        let (lower, upper) = rate_limiting::JOINT_POSITION_LIMITS;
        Self {
            kind: ArmKind::Fr3,
            lower,
            upper,
            max_velocity: franka::robot::target_control::max_joint_velocity(
                franka::FciVersion::V10,
            ),
            max_acceleration: rate_limiting::MAX_JOINT_ACCELERATION,
            max_jerk: rate_limiting::MAX_JOINT_JERK,
            ..Self::panda()
        }
    }

    /// The built-in model of `kind`.
    pub fn of(kind: ArmKind) -> Self {
        match kind {
            ArmKind::Panda => Self::panda(),
            ArmKind::Fr3 => Self::fr3(),
        }
    }

    /// Errors: a limit that is not finite and positive, a range that is
    /// empty, a tool quaternion of zero length, a fraction outside (0, 1].
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(RobotError::Config(format!("arm model: {m}")));
        for i in 0..DOF {
            if !(self.lower[i].is_finite() && self.upper[i].is_finite())
                || self.lower[i] >= self.upper[i]
            {
                return bad(format!(
                    "joint {} range [{}, {}] is empty",
                    i + 1,
                    self.lower[i],
                    self.upper[i]
                ));
            }
            for (name, v) in [
                ("max_velocity", self.max_velocity[i]),
                ("max_acceleration", self.max_acceleration[i]),
                ("max_jerk", self.max_jerk[i]),
            ] {
                if !(v.is_finite() && v > 0.0) {
                    return bad(format!("{name} of joint {} is {v}", i + 1));
                }
            }
        }
        let q = &self.flange_to_tool;
        if q.iter().any(|v| !v.is_finite()) || q[3..].iter().map(|v| v * v).sum::<f64>() < 1e-12 {
            return bad(format!("flange_to_tool {q:?} is not a pose"));
        }
        if !(self.ik_range_fraction > 0.0 && self.ik_range_fraction <= 1.0) {
            return bad(format!(
                "ik_range_fraction {} is outside (0, 1]",
                self.ik_range_fraction
            ));
        }
        Ok(())
    }

    /// The flange-to-tip transform.
    pub fn tool(&self) -> Isometry3<f64> {
        isometry7(&self.flange_to_tool)
    }

    /// The planner's kinematic model of this arm: the shared link geometry
    /// with these limits (shrunk by [`ArmModel::ik_range_fraction`]) and tool.
    pub fn kinematics(&self) -> Panda {
        self.kinematics_within(self.ik_range_fraction)
    }

    /// The same model with the joint ranges shrunk to `fraction` (1: the
    /// arm's own limits, as the checks use them).
    pub fn kinematics_within(&self, fraction: f64) -> Panda {
        let limits = std::array::from_fn(|i| (self.lower[i], self.upper[i]));
        Panda::with_limits(&limits, fraction, self.tool())
    }

    /// The FCI version this arm speaks.
    pub fn fci_version(&self) -> franka::FciVersion {
        match self.kind {
            ArmKind::Panda => franka::FciVersion::V5,
            ArmKind::Fr3 => franka::FciVersion::V10,
        }
    }

    /// The joint velocity bounds (lower, upper; rad/s) at `q`: the FR3's
    /// narrow towards its position limits (libfranka's envelope, through
    /// `franka-rs`), the Panda's are flat; both within `max_velocity`.
    pub fn velocity_bounds(&self, q: &[f64; DOF]) -> ([f64; DOF], [f64; DOF]) {
        let (lo, hi) = match self.kind {
            ArmKind::Panda => (self.max_velocity.map(|v| -v), self.max_velocity),
            ArmKind::Fr3 => (
                franka::compute_lower_limits_joint_velocity(q),
                franka::compute_upper_limits_joint_velocity(q),
            ),
        };
        (
            std::array::from_fn(|i| lo[i].max(-self.max_velocity[i])),
            std::array::from_fn(|i| hi[i].min(self.max_velocity[i])),
        )
    }

    /// Per joint, the least velocity bound in the direction of motion met
    /// anywhere on the joint-interpolated path from `from` through
    /// `waypoints` (sampled every 0.01 rad): a speed under which the whole
    /// motion stays inside the position-dependent envelope.
    pub fn velocity_cap(&self, from: &[f64; DOF], waypoints: &[[f64; DOF]]) -> [f64; DOF] {
        let mut cap = self.max_velocity;
        let mut a = *from;
        for b in waypoints {
            let d = (0..DOF).map(|i| (b[i] - a[i]).abs()).fold(0.0, f64::max);
            let n = ((d / 0.01).ceil() as usize).max(1);
            for k in 0..=n {
                let f = k as f64 / n as f64;
                let q: [f64; DOF] = std::array::from_fn(|i| a[i] + (b[i] - a[i]) * f);
                let (lo, hi) = self.velocity_bounds(&q);
                for i in 0..DOF {
                    if b[i] > a[i] {
                        cap[i] = cap[i].min(hi[i].max(0.0));
                    } else if b[i] < a[i] {
                        cap[i] = cap[i].min((-lo[i]).max(0.0));
                    }
                }
            }
            a = *b;
        }
        cap
    }

    /// Whether `q` is inside the limits, `margin` rad in from each end.
    pub fn within(&self, q: &[f64; DOF], margin: f64) -> bool {
        (0..DOF).all(|i| q[i] >= self.lower[i] + margin && q[i] <= self.upper[i] - margin)
    }
}

/// The pose `[x, y, z, qx, qy, qz, qw]` (m; the quaternion normalised).
pub fn isometry7(p: &[f64; 7]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(p[0], p[1], p[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(p[6], p[3], p[4], p[5])),
    )
}

/// [`isometry7`]'s inverse.
pub fn pose7(p: &Isometry3<f64>) -> [f64; 7] {
    let t = p.translation.vector;
    let q = p.rotation.coords;
    [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_panda_model_is_the_simulators() {
        let m = ArmModel::panda();
        m.validate().unwrap();
        let k = m.kinematics();
        let sim = Panda::default();
        assert_eq!(k.limits, sim.limits);
        let q = sim::panda::HOME;
        assert!(
            (k.tool_pose(&q).translation.vector - sim.tool_pose(&q).translation.vector).norm()
                < 1e-12
        );
    }

    #[test]
    fn the_fr3_model_has_its_own_limits_and_the_home_pose_is_inside() {
        let m = ArmModel::fr3();
        m.validate().unwrap();
        assert!(m.lower[5] > 0.5, "FR3 joint 6 starts above 0.5 rad");
        assert!(m.within(&sim::panda::HOME, 0.02));
        assert!(m.kinematics().within_limits(&sim::panda::HOME));
    }

    #[test]
    fn the_fr3_envelope_narrows_towards_a_position_limit() {
        let m = ArmModel::fr3();
        let far = m.velocity_cap(
            &sim::panda::HOME,
            &[{
                let mut q = sim::panda::HOME;
                q[5] = 2.5;
                q
            }],
        );
        let near = m.velocity_cap(
            &sim::panda::HOME,
            &[{
                let mut q = sim::panda::HOME;
                q[5] = m.lower[5] + 0.05;
                q
            }],
        );
        assert!(near[5] < 0.5 * far[5], "near {} far {}", near[5], far[5]);
        let p = ArmModel::panda();
        assert_eq!(
            p.velocity_cap(&sim::panda::HOME, &[sim::panda::HOME]),
            p.max_velocity
        );
    }

    #[test]
    fn bad_models_are_refused() {
        let mut m = ArmModel::panda();
        m.max_jerk[2] = 0.0;
        assert!(m
            .validate()
            .unwrap_err()
            .to_string()
            .contains("max_jerk of joint 3"));
        let mut m = ArmModel::fr3();
        m.lower[0] = m.upper[0];
        assert!(m.validate().is_err());
        let mut m = ArmModel::panda();
        m.flange_to_tool[3..].copy_from_slice(&[0.0; 4]);
        assert!(m.validate().is_err());
    }
}

#[cfg(test)]
mod config_file {
    use super::*;

    #[test]
    fn the_shipped_arm_config_is_the_built_in_fr3() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/arm-fr3.toml");
        let text = std::fs::read_to_string(path).unwrap();
        let m: ArmModel = toml::from_str(&text).unwrap();
        m.validate().unwrap();
        let fr3 = ArmModel::fr3();
        assert_eq!(m.kind, fr3.kind);
        for i in 0..DOF {
            assert!((m.lower[i] - fr3.lower[i]).abs() < 1e-9);
            assert!((m.upper[i] - fr3.upper[i]).abs() < 1e-9);
            assert!((m.max_velocity[i] - fr3.max_velocity[i]).abs() < 1e-9);
            assert!((m.max_acceleration[i] - fr3.max_acceleration[i]).abs() < 1e-9);
            assert!((m.max_jerk[i] - fr3.max_jerk[i]).abs() < 1e-9);
        }
        assert_eq!(m.flange_to_tool, fr3.flange_to_tool);
        // A misspelt field is an error, not a silent default.
        assert!(toml::from_str::<ArmModel>(&text.replace("max_jerk", "max_jerks")).is_err());
    }
}
