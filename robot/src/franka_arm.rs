//! [`Arm`] on a real Franka arm (or a simulator that speaks FCI) through
//! `franka-rs`: the Panda over FCI v5, the FR3 over v10. A motion is one
//! joint-position stream into the robot's own joint impedance controller,
//! each command from `franka-rs`'s jerk-limited generator (`MultiOtg`, all
//! joints synchronised, at rest at every waypoint), its speed also kept
//! under 80 % of the arm's position-dependent velocity envelope.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use franka::{ControllerMode, JointPositions, MultiOtg, RealtimeConfig, Robot};
use serde::{Deserialize, Serialize};
use sim::panda::{Joints, DOF};

use crate::arm::{max_joint_distance, Arm, ArmState, Executed, MotionLimits};
use crate::error::{Result, RobotError};
use crate::model::ArmModel;

/// The contact thresholds set on connect (`setCollisionBehavior`): torques
/// (Nm) per joint and forces (N, Nm) per Cartesian axis above which the
/// robot stops with a reflex. The defaults are libfranka's examples' 20 Nm
/// / 20 N, low enough that a stuck extraction stops the arm.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CollisionThresholds {
    pub torque: [f64; DOF],
    pub force: [f64; 6],
}

impl Default for CollisionThresholds {
    fn default() -> Self {
        Self {
            torque: [20.0; DOF],
            force: [20.0; 6],
        }
    }
}

/// How close (rad) the measured joints must come to a waypoint, at rest,
/// before the next one is commanded; and how long that may take after the
/// generator landed on it (then the measured position is recorded as is).
const REACHED_TOLERANCE: f64 = 2e-3;
const SETTLE_TIMEOUT: Duration = Duration::from_secs(3);
/// Measured samples are recorded at most this often.
const SAMPLE: Duration = Duration::from_millis(10);
/// How long one waypoint may take at all.
const WAYPOINT_TIMEOUT: Duration = Duration::from_secs(120);

/// A connected Franka arm. Not `Sync`; owns the connection. Each
/// [`Arm::follow`] is one FCI motion (`control_joint_positions` with the
/// robot's joint impedance controller), its commands from the
/// `franka-rs` jerk-limited generator stepped on the control thread.
pub struct FrankaArm {
    robot: Robot,
    model: ArmModel,
    rate_limiter: bool,
}

impl FrankaArm {
    /// Connects to the arm at `address`, checks that it speaks `model`'s FCI
    /// version and sets the contact thresholds. `realtime`: whether the
    /// control thread must get realtime scheduling (a real arm: yes).
    /// Errors: no connection, another FCI version, a refused command.
    pub fn connect(
        address: &str,
        model: ArmModel,
        realtime: bool,
        thresholds: &CollisionThresholds,
    ) -> Result<Self> {
        let rt = if realtime {
            RealtimeConfig::Enforce
        } else {
            RealtimeConfig::Ignore
        };
        let robot = Robot::new(address, rt)
            .map_err(|e| RobotError::Robot(format!("connecting to {address}: {e}")))?;
        let v = robot.fci_version();
        if v != model.fci_version() {
            return Err(RobotError::Config(format!(
                "{address} speaks FCI {v:?}, the configured arm ({}) needs {:?}",
                model.kind,
                model.fci_version()
            )));
        }
        let (t, f) = (thresholds.torque, thresholds.force);
        robot.set_collision_behavior(t, t, t, t, f, f, f, f)?;
        Ok(Self {
            robot,
            model,
            rate_limiter: false,
        })
    }

    /// Whether libfranka's client-side rate limiter runs behind the
    /// generator; off by default, as in libfranka 0.21: the generator
    /// already keeps every command within the scaled limits, and the limiter
    /// works against the robot's echo of the desired velocity, which
    /// franka-sim 1.1.7 fills with the *measured* one (behind it the command
    /// chased the arm's own sag: joints that should stay still moved 0.6 rad
    /// in a 5 s motion).
    pub fn with_rate_limiter(mut self, on: bool) -> Self {
        self.rate_limiter = on;
        self
    }

    /// The arm's current error flags, empty when none.
    fn errors(&self) -> Result<String> {
        let s = self.robot.read_once()?;
        Ok(if s.current_errors.any() {
            s.current_errors.to_string()
        } else {
            String::new()
        })
    }
}

impl Arm for FrankaArm {
    fn state(&mut self) -> Result<ArmState> {
        let s = self.robot.read_once()?;
        Ok(ArmState { q: s.q, dq: s.dq })
    }

    fn follow(
        &mut self,
        waypoints: &[Joints],
        limits: &MotionLimits,
        stop: &AtomicBool,
        out: &mut Executed,
    ) -> Result<()> {
        if waypoints.is_empty() {
            return Ok(());
        }
        for (i, v) in limits.velocity.iter().enumerate() {
            if *v > self.model.max_velocity[i]
                || limits.acceleration[i] > self.model.max_acceleration[i]
                || limits.jerk[i] > self.model.max_jerk[i]
            {
                return Err(RobotError::Config(format!(
                    "joint {} motion limits exceed the arm model's",
                    i + 1
                )));
            }
        }
        for (k, w) in waypoints.iter().enumerate() {
            if !self.model.within(w, crate::check::LIMIT_MARGIN) {
                return Err(RobotError::Refused(format!(
                    "waypoint {k} {w:?} is within {} rad of the joint limits",
                    crate::check::LIMIT_MARGIN
                )));
            }
        }
        let start = self.robot.read_once()?.q_d;
        let otg_limits = limits.generator(&self.model, &start, waypoints);
        let mut otg = MultiOtg::with_limits(start, otg_limits, true)?;
        otg.set_target(waypoints[0])?;
        let mut k = 0;
        let mut t = 0.0;
        let mut since_target = 0.0;
        let mut last_sample = f64::NEG_INFINITY;
        let mut landed: Option<f64> = None;
        let mut stopping = false;
        let mut failure: Option<RobotError> = None;
        // The generator steps by the time since the last state (a lost
        // packet is 2 ms), as libfranka's examples do, so that every command
        // sits on the planned trajectory in time.
        let result = self.robot.control_joint_positions(
            |state, period| {
                let dt = period.as_secs_f64();
                t += dt;
                since_target += dt;
                if t - last_sample >= SAMPLE.as_secs_f64() {
                    out.samples.push((t, state.q, state.q_d));
                    last_sample = t;
                }
                if !stopping && stop.load(Ordering::Relaxed) {
                    // Brake: the generator plans to rest where it soonest can.
                    stopping = true;
                    failure = Some(RobotError::Stopped);
                    let _ = otg.set_target(otg.position());
                }
                if !stopping && since_target > WAYPOINT_TIMEOUT.as_secs_f64() {
                    stopping = true;
                    failure = Some(RobotError::Robot(format!(
                        "waypoint {k} not reached in {} s",
                        WAYPOINT_TIMEOUT.as_secs()
                    )));
                    let _ = otg.set_target(otg.position());
                }
                let q = if dt > 0.0 {
                    otg.step(dt)
                } else {
                    otg.position()
                };
                let axes = otg.axes();
                let at_rest = axes.iter().all(|a| {
                    a.velocity() == 0.0 && a.acceleration() == 0.0 && a.position() == a.target()
                });
                let mut finished = false;
                if at_rest && stopping {
                    finished = true;
                } else if at_rest {
                    let at = *landed.get_or_insert(t);
                    let still = state.dq.iter().all(|v| v.abs() < 1e-2);
                    let close = max_joint_distance(&state.q, &waypoints[k]) < REACHED_TOLERANCE;
                    if (close && still) || t - at > SETTLE_TIMEOUT.as_secs_f64() {
                        out.reached.push(state.q);
                        landed = None;
                        k += 1;
                        if k == waypoints.len() {
                            finished = true;
                        } else if let Err(e) = otg.set_target(waypoints[k]) {
                            failure = Some(RobotError::Robot(format!("waypoint {k}: {e}")));
                            finished = true;
                        } else {
                            since_target = 0.0;
                        }
                    }
                }
                let mut output = JointPositions::new(q);
                output.motion_finished = finished;
                output
            },
            ControllerMode::JointImpedance,
            self.rate_limiter,
            franka::MAX_CUTOFF_FREQUENCY,
        );
        result?;
        match failure {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    fn stop(&mut self) -> Result<()> {
        Ok(self.robot.stop()?)
    }

    fn recover(&mut self) -> Result<()> {
        self.robot.automatic_error_recovery()?;
        let left = self.errors()?;
        if left.is_empty() {
            Ok(())
        } else {
            Err(RobotError::Robot(format!(
                "errors left after recovery: {left}"
            )))
        }
    }
}
