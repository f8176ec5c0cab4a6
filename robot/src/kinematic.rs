//! The simulator's kinematic arm: an [`Arm`] that tracks its commands
//! exactly, stepping the same jerk-limited generator a real controller
//! would follow at 1 kHz, in simulated time (it does not sleep). For tests
//! of the attempt logic, dry runs that want the timing, and fault drills
//! ([`KinematicArm::inject_fault`]).

use std::sync::atomic::{AtomicBool, Ordering};

use franka::MultiOtg;
use sim::panda::{Joints, DOF};

use crate::arm::{max_joint_distance, Arm, ArmState, Executed, MotionLimits};
use crate::error::{Result, RobotError};
use crate::model::ArmModel;

/// Control period (s).
const DT: f64 = 1e-3;
/// Measured samples are kept every this many cycles.
const SAMPLE_EVERY: usize = 10;
/// Cycles a single waypoint may take before the motion is an error (60 s).
const MAX_CYCLES: usize = 60_000;

/// A fault to raise during a motion, for drills.
#[derive(Clone, Debug)]
struct Fault {
    waypoint: usize,
    reason: String,
}

/// A kinematic arm at `q`; see the module documentation. Not `Sync`.
pub struct KinematicArm {
    model: ArmModel,
    q: Joints,
    dq: Joints,
    error: Option<String>,
    fault: Option<Fault>,
    /// The most any joint's velocity, acceleration or jerk came to its
    /// limit over every motion so far, as a fraction (1 = at the limit).
    peak_fraction: f64,
}

impl KinematicArm {
    /// An arm of `model` at rest at `q`.
    pub fn new(model: ArmModel, q: Joints) -> Self {
        Self {
            model,
            q,
            dq: [0.0; DOF],
            error: None,
            fault: None,
            peak_fraction: 0.0,
        }
    }

    /// Makes the motion towards waypoint `waypoint` (0-based, within the
    /// next [`Arm::follow`]) fail halfway with `reason`, as a robot reflex
    /// would: the arm brakes, the call returns [`RobotError::Robot`].
    pub fn inject_fault(&mut self, waypoint: usize, reason: &str) {
        self.fault = Some(Fault {
            waypoint,
            reason: reason.to_string(),
        });
    }

    /// The highest share of a velocity, acceleration or jerk limit of the
    /// arm model that any motion reached (finite differences over 1 ms).
    pub fn peak_limit_fraction(&self) -> f64 {
        self.peak_fraction
    }

    fn note_limits(&mut self, v: &Joints, a: &Joints, j: &Joints) {
        for i in 0..DOF {
            let f = (v[i].abs() / self.model.max_velocity[i])
                .max(a[i].abs() / self.model.max_acceleration[i])
                .max(j[i].abs() / self.model.max_jerk[i]);
            self.peak_fraction = self.peak_fraction.max(f);
        }
    }
}

impl Arm for KinematicArm {
    fn state(&mut self) -> Result<ArmState> {
        Ok(ArmState {
            q: self.q,
            dq: self.dq,
        })
    }

    fn follow(
        &mut self,
        waypoints: &[Joints],
        limits: &MotionLimits,
        stop: &AtomicBool,
        out: &mut Executed,
    ) -> Result<()> {
        if let Some(e) = &self.error {
            return Err(RobotError::Robot(format!(
                "the arm is in an error state ({e}); recover first"
            )));
        }
        let otg_limits = limits.generator(&self.model, &self.q, waypoints);
        let mut otg = MultiOtg::with_limits(self.q, otg_limits, true)?;
        let mut t = 0.0;
        let mut cycle = 0usize;
        let (mut v_prev, mut a_prev) = ([0.0; DOF], [0.0; DOF]);
        let fault = self.fault.take();
        for (k, w) in waypoints.iter().enumerate() {
            if !self.model.within(w, 0.0) {
                return Err(RobotError::Robot(format!(
                    "waypoint {k} {w:?} is outside the joint limits"
                )));
            }
            otg.set_target(*w)?;
            let start = self.q;
            let mut failing = None;
            let mut braking = false;
            for n in 0.. {
                if n >= MAX_CYCLES {
                    return Err(RobotError::Robot(format!(
                        "waypoint {k} not reached in {} s",
                        MAX_CYCLES as f64 * DT
                    )));
                }
                if !braking && stop.load(Ordering::Relaxed) {
                    failing = Some(RobotError::Stopped);
                }
                if let Some(f) = &fault {
                    let half = max_joint_distance(&start, w) * 0.5;
                    if !braking && f.waypoint == k && max_joint_distance(&start, &self.q) >= half {
                        failing = Some(RobotError::Robot(f.reason.clone()));
                    }
                }
                if failing.is_some() && !braking {
                    // Brake: the generator's target becomes where it would
                    // come to rest soonest, which it plans within the limits.
                    otg.set_target(self.q)?;
                    braking = true;
                }
                let q = otg.step(DT);
                let v: Joints = std::array::from_fn(|i| (q[i] - self.q[i]) / DT);
                let a: Joints = std::array::from_fn(|i| (v[i] - v_prev[i]) / DT);
                let j: Joints = std::array::from_fn(|i| (a[i] - a_prev[i]) / DT);
                self.note_limits(&v, &a, &j);
                (v_prev, a_prev) = (v, a);
                self.q = q;
                self.dq = v;
                t += DT;
                cycle += 1;
                if cycle.is_multiple_of(SAMPLE_EVERY) {
                    out.samples.push((t, q, q));
                }
                let at_rest = otg
                    .axes()
                    .iter()
                    .all(|x| x.velocity() == 0.0 && x.acceleration() == 0.0);
                if at_rest && otg.position() == otg.axes().map(|x| x.target()) {
                    break;
                }
            }
            self.dq = [0.0; DOF];
            if let Some(e) = failing {
                if let RobotError::Robot(r) = &e {
                    self.error = Some(r.clone());
                }
                return Err(e);
            }
            out.reached.push(self.q);
        }
        Ok(())
    }

    fn stop(&mut self) -> Result<()> {
        self.dq = [0.0; DOF];
        Ok(())
    }

    fn recover(&mut self) -> Result<()> {
        self.error = None;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::panda::HOME;

    #[test]
    fn it_reaches_every_waypoint_under_the_limits() {
        let model = ArmModel::panda();
        let mut arm = KinematicArm::new(model.clone(), HOME);
        let mut w1 = HOME;
        w1[0] += 0.3;
        w1[3] += 0.2;
        let limits = MotionLimits::scaled(&model, 0.2);
        let mut out = Executed::default();
        arm.follow(&[w1, HOME], &limits, &AtomicBool::new(false), &mut out)
            .unwrap();
        assert_eq!(out.reached.len(), 2);
        assert!(max_joint_distance(&out.reached[0], &w1) < 1e-9);
        assert!(max_joint_distance(&out.reached[1], &HOME) < 1e-9);
        assert!(!out.samples.is_empty());
        // 20 % of the velocity limit, 4 % of the acceleration limit.
        let peak = arm.peak_limit_fraction();
        assert!(peak > 0.01 && peak <= 0.2 + 1e-6, "peak {peak}");
    }

    #[test]
    fn a_fault_brakes_mid_motion_and_blocks_until_recovered() {
        let model = ArmModel::panda();
        let mut arm = KinematicArm::new(model.clone(), HOME);
        let mut w = HOME;
        w[0] += 0.4;
        arm.inject_fault(0, "cartesian_reflex");
        let limits = MotionLimits::scaled(&model, 0.2);
        let mut out = Executed::default();
        let e = arm
            .follow(&[w], &limits, &AtomicBool::new(false), &mut out)
            .unwrap_err();
        assert!(!out.samples.is_empty() && out.reached.is_empty());
        assert!(e.to_string().contains("cartesian_reflex"), "{e}");
        let q = arm.state().unwrap().q[0] - HOME[0];
        assert!(q > 0.15 && q < 0.4, "stopped part way: {q}");
        let no = AtomicBool::new(false);
        assert!(arm.follow(&[w], &limits, &no, &mut out).is_err());
        arm.recover().unwrap();
        arm.follow(&[w], &limits, &no, &mut out).unwrap();
    }

    #[test]
    fn a_set_stop_flag_ends_the_motion_at_rest() {
        let model = ArmModel::fr3();
        let mut arm = KinematicArm::new(model.clone(), HOME);
        let mut w = HOME;
        w[1] += 0.3;
        let limits = MotionLimits::scaled(&model, 0.1);
        let e = arm
            .follow(
                &[w],
                &limits,
                &AtomicBool::new(true),
                &mut Executed::default(),
            )
            .unwrap_err();
        assert!(matches!(e, RobotError::Stopped));
        assert!(max_joint_distance(&arm.state().unwrap().q, &HOME) < 1e-3);
    }
}
