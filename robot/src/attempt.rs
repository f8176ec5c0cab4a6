//! One extraction attempt, start to end: plan on the estimated scene, check
//! the plan, then (only with `execute`) run it: home, pre-grasp, approach,
//! suction on, the extraction steps, lift, home, suction off. Every attempt
//! leaves an [`AttemptRecord`], whatever happened.

use std::sync::atomic::AtomicBool;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};
use sim::env::Phase;
use sim::objects::ObjectSet;
use sim::panda::{Joints, HOME};

use crate::arm::{Arm, Executed, MotionLimits};
use crate::check::{check_motion, CheckReport, Clearance, Segment, Workspace};
use crate::error::{Result, RobotError};
use crate::model::ArmModel;
use crate::plan::{joint_path, JointPlan, Planner, PolicyPlan};
use crate::scene::Scene;
use crate::suction::{Suction, SuctionState};

/// Speed of each stage as a fraction of the arm model's limits. The
/// defaults are the paper's slowdown factors (5 pre-grasp, 15 grasp, 20
/// extraction, 10 reset): 1/5, 1/15, 1/20 and 1/10.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Speeds {
    /// From the current configuration to home, and from the lift to home.
    pub reset: f64,
    /// From home to the pre-grasp configuration.
    pub pre_grasp: f64,
    /// The approach to the grasp.
    pub grasp: f64,
    /// The extraction steps and the lift.
    pub extraction: f64,
}

impl Default for Speeds {
    fn default() -> Self {
        Self {
            reset: 1.0 / 10.0,
            pre_grasp: 1.0 / 5.0,
            grasp: 1.0 / 15.0,
            extraction: 1.0 / 20.0,
        }
    }
}

impl Speeds {
    /// Every fraction times `scale`, each kept within (0, 1].
    pub fn scaled(&self, scale: f64) -> Self {
        let f = |v: f64| (v * scale).clamp(1e-3, 1.0);
        Self {
            reset: f(self.reset),
            pre_grasp: f(self.pre_grasp),
            grasp: f(self.grasp),
            extraction: f(self.extraction),
        }
    }
}

/// How an attempt runs.
#[derive(Clone, Debug, Serialize)]
pub struct AttemptConfig {
    pub arm: ArmModel,
    pub workspace: Workspace,
    pub speeds: Speeds,
    /// Move the arm; otherwise plan, check and report only (a dry run).
    pub execute: bool,
    /// Run the robot's error recovery (it moves nothing) before each stage,
    /// as the reference does before each move, and after a robot error
    /// that ended the attempt. Off: an arm in an error state refuses the
    /// first motion, with the reason in the record.
    pub recover: bool,
    /// Switch the suction off at home (release the target there).
    pub release_at_home: bool,
}

/// One stage of the executed attempt.
#[derive(Clone, Debug, Serialize)]
pub struct StageRecord {
    pub stage: &'static str,
    /// Planned joint waypoints (rad).
    pub planned: Vec<Joints>,
    /// Speed fraction of the arm model's limits.
    pub speed: f64,
    /// What the arm measured; `None` when the stage did not run.
    pub executed: Option<Executed>,
}

/// How the attempt ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Outcome {
    /// Dry run: planned and checked, nothing moved.
    Planned,
    /// A check or the planner refused the plan; nothing moved.
    Refused,
    /// Every stage ran.
    Completed,
    /// The robot reported an error mid-attempt.
    RobotError,
    /// The operator stopped it.
    Stopped,
}

/// The record every attempt leaves (written as JSON by the caller).
#[derive(Clone, Debug, Serialize)]
pub struct AttemptRecord {
    /// Seconds since the Unix epoch at the start.
    pub started_unix_s: f64,
    pub wall_s: f64,
    pub outcome: Outcome,
    pub scene: Scene,
    pub config: AttemptConfig,
    /// The planner's steps (actions, motions, Q-values), its parameter version.
    pub plan: Option<PolicyPlan>,
    /// The joint waypoints and the simulator's prediction on the scene.
    pub joint_plan: Option<JointPlan>,
    pub checks: Option<CheckReport>,
    /// The configuration the arm was at before anything moved.
    pub start: Option<Joints>,
    pub stages: Vec<StageRecord>,
    /// Errors from the robot, the planner or a check, in order.
    pub errors: Vec<String>,
    /// Whether the robot's error recovery ran and succeeded.
    pub recovered: Option<bool>,
    /// The suction at the end, as the controller knows it.
    pub suction: SuctionState,
    pub heightmap_difference: HeightmapDifference,
}

/// The paper's real-world score: the heightmap change between a scan
/// before and after, outside the target's region, above 1 cm.
#[derive(Clone, Debug, Serialize)]
pub struct HeightmapDifference {
    /// On the estimated scene in the simulator (m^2, m^3).
    pub predicted_area: Option<f32>,
    pub predicted_volume: Option<f32>,
    /// From scans of the real pile; `None` without a camera source.
    pub measured_area: Option<f32>,
    pub measured_volume: Option<f32>,
    pub note: String,
}

/// Runs one attempt on `scene`; never panics on robot or planner errors:
/// they end up in the record. `stop` (Ctrl-C) is looked at every cycle of
/// every motion. In a dry run `arm` is only asked for its state.
pub fn run_attempt(
    cfg: &AttemptConfig,
    scene: &Scene,
    set: &ObjectSet,
    planner: &mut dyn Planner,
    arm: &mut dyn Arm,
    suction: &mut dyn Suction,
    stop: &AtomicBool,
) -> AttemptRecord {
    let t0 = Instant::now();
    let started_unix_s = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64());
    let mut rec = AttemptRecord {
        started_unix_s,
        wall_s: 0.0,
        outcome: Outcome::Refused,
        scene: scene.clone(),
        config: cfg.clone(),
        plan: None,
        joint_plan: None,
        checks: None,
        start: None,
        stages: Vec::new(),
        errors: Vec::new(),
        recovered: None,
        suction: suction.state(),
        heightmap_difference: HeightmapDifference {
            predicted_area: None,
            predicted_volume: None,
            measured_area: None,
            measured_volume: None,
            note: "measured needs scans of the pile before and after; no camera source \
                   is connected, so only the simulator's prediction on the estimated \
                   scene is given"
                .into(),
        },
    };
    let result = attempt(cfg, scene, set, planner, arm, suction, stop, &mut rec);
    rec.outcome = match &result {
        Ok(()) if cfg.execute => Outcome::Completed,
        Ok(()) => Outcome::Planned,
        Err(RobotError::Stopped) => Outcome::Stopped,
        Err(RobotError::Robot(_)) => Outcome::RobotError,
        Err(_) if rec.stages.iter().any(|s| s.executed.is_some()) => Outcome::RobotError,
        Err(_) => Outcome::Refused,
    };
    if let Err(e) = result {
        rec.errors.push(e.to_string());
        if matches!(rec.outcome, Outcome::RobotError | Outcome::Stopped) {
            let _ = arm.stop();
            if cfg.recover {
                rec.recovered = Some(match arm.recover() {
                    Ok(()) => true,
                    Err(e) => {
                        rec.errors.push(format!("recovery: {e}"));
                        false
                    }
                });
            }
        }
    }
    rec.suction = suction.state();
    rec.wall_s = t0.elapsed().as_secs_f64();
    crate::telemetry::record_attempt(&rec);
    rec
}

#[allow(clippy::too_many_arguments)]
fn attempt(
    cfg: &AttemptConfig,
    scene: &Scene,
    set: &ObjectSet,
    planner: &mut dyn Planner,
    arm: &mut dyn Arm,
    suction: &mut dyn Suction,
    stop: &AtomicBool,
    rec: &mut AttemptRecord,
) -> Result<()> {
    cfg.arm.validate()?;
    let kin = cfg.arm.kinematics();
    let plan = planner.plan(scene, set, &kin)?;
    rec.plan = Some(plan.clone());
    let jp = joint_path(scene, set, &kin, planner.env_config(), &plan)?;
    rec.heightmap_difference.predicted_area = Some(jp.predicted.heightmap_change_area);
    rec.heightmap_difference.predicted_volume = Some(jp.predicted.heightmap_change_volume);
    rec.joint_plan = Some(jp.clone());
    let start = arm.state()?.q;
    rec.start = Some(start);

    // The stages, in order, with what each must stay clear of.
    let of = |p: Phase| -> Vec<Joints> {
        jp.waypoints
            .iter()
            .filter(|w| w.phase == p)
            .map(|w| w.q)
            .collect()
    };
    let s = &cfg.speeds;
    let mut lift = of(Phase::Extraction);
    lift.extend(of(Phase::Lift));
    let stages: Vec<(&'static str, Vec<Joints>, f64, Clearance)> = vec![
        (
            "reset",
            vec![HOME],
            s.reset,
            Clearance::Scene { with_target: true },
        ),
        (
            "pre-grasp",
            of(Phase::PreGrasp),
            s.pre_grasp,
            Clearance::Scene { with_target: true },
        ),
        (
            "grasp",
            of(Phase::Grasp),
            s.grasp,
            Clearance::Scene { with_target: false },
        ),
        ("extraction", lift, s.extraction, Clearance::Table),
        ("home", of(Phase::Home), s.reset, Clearance::Table),
    ];
    let segments: Vec<Segment<'_>> = stages
        .iter()
        .flat_map(|(name, qs, _, c)| {
            qs.iter().map(move |q| Segment {
                name,
                to: *q,
                clearance: *c,
            })
        })
        .collect();
    for (name, qs, speed, _) in &stages {
        rec.stages.push(StageRecord {
            stage: name,
            planned: qs.clone(),
            speed: *speed,
            executed: None,
        });
    }
    rec.checks = Some(check_motion(
        &cfg.arm,
        &cfg.workspace,
        scene,
        set,
        &start,
        &segments,
    )?);
    if !cfg.execute {
        return Ok(());
    }

    suction.off()?;
    for (k, (name, qs, speed, _)) in stages.iter().enumerate() {
        if qs.is_empty() {
            continue;
        }
        let limits = MotionLimits::scaled(&cfg.arm, *speed);
        if cfg.recover {
            arm.recover()?;
        }
        tracing::info!(stage = name, waypoints = qs.len(), speed, "moving");
        let done = rec.stages[k].executed.insert(Executed::default());
        arm.follow(qs, &limits, stop, done)?;
        match *name {
            "grasp" => suction.on()?,
            "home" if cfg.release_at_home => suction.off()?,
            _ => {}
        }
    }
    Ok(())
}
