//! Whole attempts on the simulator's kinematic arm: a dry run moves
//! nothing, a plan that leaves the workspace box or a joint limit is refused
//! before any command, an executed attempt follows its plan, and a robot
//! error mid-motion stops it with the suction state known.

mod common;

use std::sync::atomic::AtomicBool;

use robot::arm::{max_joint_distance, Arm, ArmState, Executed, MotionLimits};
use robot::check::Workspace;
use robot::kinematic::KinematicArm;
use robot::suction::{FakeSuction, SuctionState};
use robot::{ArmModel, AttemptConfig, Outcome, RobotError, Speeds};
use sim::panda::{Joints, HOME};

fn config(execute: bool) -> AttemptConfig {
    AttemptConfig {
        arm: ArmModel::panda(),
        workspace: Workspace::default(),
        speeds: Speeds::default(),
        execute,
        recover: false,
        release_at_home: true,
    }
}

/// The kinematic arm, counting the motions it was asked for; with
/// `fault_at`, motion number `.0` (0-based) fails at its waypoint `.1`.
struct Counting {
    inner: KinematicArm,
    follows: usize,
    fault_at: Option<(usize, usize)>,
}

impl Arm for Counting {
    fn state(&mut self) -> robot::Result<ArmState> {
        self.inner.state()
    }
    fn follow(
        &mut self,
        w: &[Joints],
        l: &MotionLimits,
        stop: &AtomicBool,
        out: &mut Executed,
    ) -> robot::Result<()> {
        if let Some((motion, waypoint)) = self.fault_at {
            if motion == self.follows {
                self.inner
                    .inject_fault(waypoint, "joint_position_limits_violation (drill)");
            }
        }
        self.follows += 1;
        self.inner.follow(w, l, stop, out)
    }
    fn stop(&mut self) -> robot::Result<()> {
        self.inner.stop()
    }
    fn recover(&mut self) -> robot::Result<()> {
        self.inner.recover()
    }
}

fn arm() -> Counting {
    Counting {
        inner: KinematicArm::new(ArmModel::panda(), HOME),
        follows: 0,
        fault_at: None,
    }
}

#[test]
fn a_dry_run_plans_and_checks_but_sends_nothing() {
    let telemetry = svc::telemetry::install().unwrap();
    robot::telemetry::describe();
    let set = common::set();
    let scene = common::first_scene(&set);
    let mut planner = common::planner();
    let mut arm = arm();
    let mut suction = FakeSuction::default();
    let rec = common::attempt(&config(false), &scene, &mut planner, &mut arm, &mut suction);
    assert_eq!(rec.outcome, Outcome::Planned, "{:?}", rec.errors);
    assert_eq!(arm.follows, 0, "a dry run commands no motion");
    assert!(suction.commands.is_empty(), "nor the suction");
    let plan = rec.plan.as_ref().unwrap();
    assert!(!plan.steps.is_empty());
    assert!(plan.steps.iter().all(|s| s.q_value.is_finite()));
    assert!(rec.checks.as_ref().unwrap().samples > 10);
    let jp = rec.joint_plan.as_ref().unwrap();
    // Pre-grasp, grasp, one per step, and home at least.
    assert!(jp.waypoints.len() > 2 + plan.steps.len());
    assert!(rec.heightmap_difference.predicted_area.is_some());
    // The record is JSON.
    let v = serde_json::to_value(&rec).unwrap();
    assert_eq!(v["outcome"], "planned");
    let text = telemetry.render(svc::telemetry::Scope::Process);
    assert!(
        text.contains("safepicking_robot_attempts_total{outcome=\"planned\"} 1"),
        "{text}"
    );
    assert!(
        text.contains("safepicking_robot_parameter_version"),
        "{text}"
    );
}

#[test]
fn an_executed_attempt_follows_its_plan_and_switches_the_suction() {
    let set = common::set();
    let scene = common::first_scene(&set);
    let mut planner = common::planner();
    let mut arm = arm();
    let mut suction = FakeSuction::default();
    let rec = common::attempt(&config(true), &scene, &mut planner, &mut arm, &mut suction);
    assert_eq!(rec.outcome, Outcome::Completed, "{:?}", rec.errors);
    assert_eq!(
        suction.commands,
        [SuctionState::Off, SuctionState::On, SuctionState::Off],
        "off before, on at the grasp, off at home"
    );
    for s in &rec.stages {
        let e = s.executed.as_ref().expect("every stage ran");
        assert_eq!(e.reached.len(), s.planned.len(), "{}", s.stage);
        for (a, b) in e.reached.iter().zip(&s.planned) {
            assert!(
                max_joint_distance(a, b) < 0.01,
                "{}: {a:?} vs {b:?}",
                s.stage
            );
        }
    }
    // The extraction ran at a twentieth of the limits: the peak is below it.
    assert!(arm.inner.peak_limit_fraction() <= 0.2 + 1e-6);
    assert!(max_joint_distance(&arm.state().unwrap().q, &HOME) < 1e-9);
}

#[test]
fn a_plan_outside_the_workspace_box_or_a_joint_limit_is_refused_before_any_motion() {
    let set = common::set();
    let scene = common::first_scene(&set);
    let mut planner = common::planner();

    // A box that ends below the home pose's tool.
    let mut cfg = config(true);
    cfg.workspace = Workspace {
        min: [0.1, -0.5, 0.0],
        max: [0.9, 0.5, 0.3],
    };
    let mut arm = arm();
    let mut suction = FakeSuction::default();
    let rec = common::attempt(&cfg, &scene, &mut planner, &mut arm, &mut suction);
    assert_eq!(rec.outcome, Outcome::Refused);
    assert!(rec.errors[0].contains("workspace box"), "{:?}", rec.errors);
    assert_eq!(arm.follows, 0);
    assert!(suction.commands.is_empty());

    // The same plan checked against an arm whose joint 1 turns less than
    // the plan needs: refused, naming the joint.
    let jp = rec.joint_plan.as_ref().unwrap();
    let q1 = jp
        .waypoints
        .iter()
        .map(|w| w.q[0].abs())
        .fold(0.0f64, f64::max);
    assert!(q1 > 0.05, "the plan turns joint 1");
    let mut narrow = ArmModel::panda();
    narrow.lower[0] = -0.5 * q1;
    narrow.upper[0] = 0.5 * q1;
    let segments: Vec<_> = jp
        .waypoints
        .iter()
        .map(|w| robot::check::Segment {
            name: "replayed",
            to: w.q,
            clearance: robot::check::Clearance::Table,
        })
        .collect();
    let e = robot::check::check_motion(
        &narrow,
        &Workspace::default(),
        &scene,
        &set,
        &HOME,
        &segments,
    )
    .unwrap_err();
    assert!(matches!(e, RobotError::Refused(_)));
    assert!(e.to_string().contains("joint 1"), "{e}");
}

#[test]
fn a_robot_error_mid_motion_stops_the_attempt_and_is_recorded() {
    let set = common::set();
    let scene = common::first_scene(&set);
    let mut planner = common::planner();
    let mut suction = FakeSuction::default();
    // Stages: reset, pre-grasp, grasp, extraction, home. Fail during the
    // extraction's second waypoint, with the target held.
    let mut failing = Counting {
        fault_at: Some((3, 1)),
        ..arm()
    };
    let mut cfg = config(true);
    cfg.recover = true;
    let rec = common::attempt(&cfg, &scene, &mut planner, &mut failing, &mut suction);
    assert_eq!(rec.outcome, Outcome::RobotError);
    assert!(
        rec.errors.iter().any(|e| e.contains("drill")),
        "{:?}",
        rec.errors
    );
    assert_eq!(failing.follows, 4, "nothing moved after the error");
    let extraction = rec.stages[3]
        .executed
        .as_ref()
        .expect("the extraction started");
    assert_eq!(
        extraction.reached.len(),
        1,
        "its first waypoint was reached"
    );
    assert!(!extraction.samples.is_empty(), "and its samples kept");
    assert!(rec.stages[4].executed.is_none());
    // The target is still held: the suction stays on, and says so.
    assert_eq!(rec.suction, SuctionState::On);
    assert_eq!(suction.commands, [SuctionState::Off, SuctionState::On]);
    assert_eq!(rec.recovered, Some(true));
    let v = serde_json::to_value(&rec).unwrap();
    assert_eq!(v["outcome"], "robot-error");
    assert_eq!(v["suction"], "on");
}

#[test]
fn the_operator_stop_ends_the_attempt() {
    let set = common::set();
    let scene = common::first_scene(&set);
    let mut planner = common::planner();
    let mut arm = arm();
    let mut suction = FakeSuction::default();
    let rec = robot::run_attempt(
        &config(true),
        &scene,
        &set,
        &mut planner,
        &mut arm,
        &mut suction,
        &AtomicBool::new(true),
    );
    assert_eq!(rec.outcome, Outcome::Stopped);
    assert_eq!(
        rec.suction,
        SuctionState::Off,
        "switched off before the first motion"
    );
    let reset = rec.stages[0].executed.as_ref().expect("the reset started");
    assert!(reset.reached.is_empty());
}

#[test]
fn error_recovery_runs_only_when_asked() {
    let set = common::set();
    let scene = common::first_scene(&set);
    let mut planner = common::planner();
    // An arm left in an error state by an earlier motion.
    let faulted = || {
        let mut inner = KinematicArm::new(ArmModel::panda(), HOME);
        inner.inject_fault(0, "cartesian_reflex (earlier)");
        let mut w = HOME;
        w[0] += 0.2;
        let limits = MotionLimits::scaled(&ArmModel::panda(), 0.2);
        let stop = AtomicBool::new(false);
        assert!(inner
            .follow(&[w], &limits, &stop, &mut Executed::default())
            .is_err());
        Counting {
            inner,
            follows: 0,
            fault_at: None,
        }
    };
    let mut arm = faulted();
    let rec = common::attempt(
        &config(true),
        &scene,
        &mut planner,
        &mut arm,
        &mut FakeSuction::default(),
    );
    assert_eq!(rec.outcome, Outcome::RobotError);
    assert!(rec.errors[0].contains("recover first"), "{:?}", rec.errors);
    assert_eq!(rec.recovered, None);

    let mut cfg = config(true);
    cfg.recover = true;
    let mut arm = faulted();
    let rec = common::attempt(
        &cfg,
        &scene,
        &mut planner,
        &mut arm,
        &mut FakeSuction::default(),
    );
    assert_eq!(rec.outcome, Outcome::Completed, "{:?}", rec.errors);
}
