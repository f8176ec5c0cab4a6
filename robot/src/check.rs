//! The checks every plan passes before anything moves: each waypoint, and
//! the joint-interpolated motion between waypoints sampled every 0.02 rad,
//! inside the configured arm's joint limits and with the tool inside the
//! workspace box; the arm clear of the estimated scene's objects and of
//! the table until the grasp, and clear of the table after it (the
//! extraction itself may push other objects: that is the disturbance the
//! policy minimises, not a collision to refuse).

use serde::{Deserialize, Serialize};
use sim::objects::ObjectSet;
use sim::panda::{Joints, Panda};
use sim::rrt::EstimatedScene;

use crate::error::{Result, RobotError};
use crate::model::ArmModel;
use crate::scene::Scene;

/// Joint-space sampling step of the motion checks (rad).
pub const SAMPLE_STEP: f64 = 0.02;
/// How far inside the arm's joint limits every sample must stay (rad):
/// `franka-rs` refuses targets closer than this.
pub const LIMIT_MARGIN: f64 = franka::robot::target_control::JOINT_LIMIT_INSET;

/// An axis-aligned box in the robot base frame (m) the tool tip must stay in.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Workspace {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl Default for Workspace {
    /// The bin's surroundings (the bin is centred at (0.5, 0, 0)) and the
    /// space up to the home pose and above it.
    fn default() -> Self {
        Self {
            min: [0.1, -0.5, 0.0],
            max: [0.9, 0.5, 0.9],
        }
    }
}

/// What a check covers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Clearance {
    /// Objects (all of them, or all but the target) and the table.
    Scene { with_target: bool },
    /// The table only.
    Table,
}

/// One motion to check: from the previous configuration to `to`.
#[derive(Clone, Debug)]
pub struct Segment<'a> {
    pub name: &'a str,
    pub to: Joints,
    pub clearance: Clearance,
}

/// The checks' summary, for the record.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct CheckReport {
    pub segments: usize,
    pub samples: usize,
    /// The lowest the tool tip came (m).
    pub min_tool_z: f64,
    /// The least distance of any sample to a joint limit (rad).
    pub min_limit_margin: f64,
}

/// Checks the motion from `start` through `segments`; the first violation
/// is a [`RobotError::Refused`] naming the segment, the sample and why.
pub fn check_motion(
    model: &ArmModel,
    workspace: &Workspace,
    scene: &Scene,
    set: &ObjectSet,
    start: &Joints,
    segments: &[Segment<'_>],
) -> Result<CheckReport> {
    // The arm's own limits: the IK's shrunk ones are the planner's business.
    let panda: Panda = model.kinematics_within(1.0);
    let objects = scene.pile_objects();
    let shapes = |with_target: bool| EstimatedScene {
        obstacles: objects
            .iter()
            .enumerate()
            .filter(|(i, _)| with_target || *i != scene.target)
            .filter_map(|(_, o)| {
                let cls = set.classes().get(o.class as usize)?;
                Some((o.isometry(), cls.shape.clone()))
            })
            .collect(),
        attached: None,
    };
    let full = shapes(true);
    let others = shapes(false);
    let table = EstimatedScene {
        obstacles: Vec::new(),
        attached: None,
    };
    let mut report = CheckReport {
        min_tool_z: f64::INFINITY,
        min_limit_margin: f64::INFINITY,
        ..Default::default()
    };
    let mut from = *start;
    for seg in segments {
        let refuse = |k: usize, n: usize, why: String| {
            RobotError::Refused(format!(
                "{} (sample {k} of {n}, towards {:?}): {why}",
                seg.name,
                seg.to.map(|v| (v * 1e4).round() / 1e4)
            ))
        };
        let d = crate::arm::max_joint_distance(&from, &seg.to);
        let n = ((d / SAMPLE_STEP).ceil() as usize).max(1);
        for k in 1..=n {
            let f = k as f64 / n as f64;
            let q: Joints = std::array::from_fn(|i| from[i] + (seg.to[i] - from[i]) * f);
            for (i, v) in q.iter().enumerate() {
                let m = (v - model.lower[i]).min(model.upper[i] - v);
                report.min_limit_margin = report.min_limit_margin.min(m);
                if m < LIMIT_MARGIN {
                    return Err(refuse(
                        k,
                        n,
                        format!(
                            "joint {} at {:.4} rad is within {LIMIT_MARGIN} rad of its limits [{}, {}] ({})",
                            i + 1,
                            v,
                            model.lower[i],
                            model.upper[i],
                            model.kind
                        ),
                    ));
                }
            }
            let tip = panda.tool_pose(&q).translation.vector;
            report.min_tool_z = report.min_tool_z.min(tip.z);
            for a in 0..3 {
                if tip[a] < workspace.min[a] || tip[a] > workspace.max[a] {
                    return Err(refuse(
                        k,
                        n,
                        format!(
                            "the tool tip ({:.3}, {:.3}, {:.3}) leaves the workspace box {:?}..{:?}",
                            tip.x, tip.y, tip.z, workspace.min, workspace.max
                        ),
                    ));
                }
            }
            let scene_check = match seg.clearance {
                Clearance::Scene { with_target: true } => &full,
                Clearance::Scene { with_target: false } => &others,
                Clearance::Table => &table,
            };
            if !scene_check.is_free(&panda, &q, 0.0) {
                let what = match seg.clearance {
                    Clearance::Table => "the arm goes below the table",
                    _ => "the arm hits an object of the estimated scene or the table",
                };
                return Err(refuse(k, n, what.into()));
            }
            report.samples += 1;
        }
        report.segments += 1;
        from = seg.to;
    }
    Ok(report)
}
