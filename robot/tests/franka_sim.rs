//! Whole attempts against franka-sim, a MuJoCo simulator that serves the
//! real FCI v10 protocol of an FR3 on 127.0.0.1:1337, started here with
//! `--enforce-motion-limits` (it aborts a motion that breaks the FCI's
//! position, velocity, acceleration or jerk limits, as the real arm does).
//! Installed by `scripts/setup-franka-sim.sh` (`make test` runs it); the
//! port is fixed, so nextest runs these one at a time (.config/nextest.toml).

mod common;

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};

use robot::arm::{max_joint_distance, Arm};
use robot::check::Workspace;
use robot::franka_arm::{CollisionThresholds, FrankaArm};
use robot::kinematic::KinematicArm;
use robot::suction::{FakeSuction, SuctionState};
use robot::{ArmModel, AttemptConfig, Outcome, Speeds};

/// The simulator process; killed on drop. Its log is kept for the checks.
struct Server {
    child: Child,
    log: PathBuf,
    _dir: tempfile::TempDir,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Server {
    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

/// Starts the simulator, or `None` (with the reason printed) when it is not
/// installed; with SAFEPICKING_REQUIRE_FRANKA_SIM=1 (make test) that fails.
fn start() -> Option<Server> {
    let root = common::root();
    let bin = root.join(".venv-franka/bin");
    let mjcf = root.join(".cache/fr3-mjcf/fr3.xml");
    if !bin.join("run-franka-sim-server").is_file() || !mjcf.is_file() {
        let why = "franka-sim is not installed (run scripts/setup-franka-sim.sh)";
        if std::env::var("SAFEPICKING_REQUIRE_FRANKA_SIM").is_ok_and(|v| v == "1") {
            panic!("{why}");
        }
        eprintln!("skipped: {why}");
        return None;
    }
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("franka-sim.log");
    let out = std::fs::File::create(&log).unwrap();
    let child = Command::new(bin.join("run-franka-sim-server"))
        .args(["--enforce-motion-limits", "--no-gripper"])
        .env("FR3_MJCF", &mjcf)
        .stdout(out.try_clone().unwrap())
        .stderr(out)
        .stdin(Stdio::null())
        .spawn()
        .expect("starting franka-sim");
    let server = Server {
        child,
        log,
        _dir: dir,
    };
    let ready = Command::new(bin.join("franka-sim-check"))
        .args(["--host", "127.0.0.1", "--port", "1337", "--timeout", "90"])
        .output()
        .expect("running franka-sim-check");
    assert!(
        ready.status.success(),
        "franka-sim did not come up: {}\n{}",
        String::from_utf8_lossy(&ready.stdout),
        server.log()
    );
    Some(server)
}

fn connect() -> FrankaArm {
    FrankaArm::connect(
        "127.0.0.1",
        ArmModel::fr3(),
        false,
        &CollisionThresholds::default(),
    )
    .expect("connecting to franka-sim")
}

fn config(execute: bool) -> AttemptConfig {
    AttemptConfig {
        arm: ArmModel::fr3(),
        workspace: Workspace::default(),
        speeds: Speeds::default(),
        execute,
        recover: false,
        release_at_home: true,
    }
}

/// The first pile from 9000 whose plan passes for the FR3 from `start`
/// (dry runs on the kinematic arm), with its scene.
fn plannable_scene(start: [f64; 7]) -> robot::scene::Scene {
    let set = common::set();
    let mut planner = common::planner();
    for seed in 9000..9020 {
        let Some(scene) = common::pile_scene(&set, seed) else {
            continue;
        };
        let mut arm = KinematicArm::new(ArmModel::fr3(), start);
        let rec = common::attempt(
            &config(false),
            &scene,
            &mut planner,
            &mut arm,
            &mut FakeSuction::default(),
        );
        if rec.outcome == Outcome::Planned {
            return scene;
        }
        eprintln!("pile {seed}: {:?}", rec.errors);
    }
    panic!("no pile from 9000 to 9019 plans for the FR3");
}

#[test]
fn an_attempt_on_the_simulated_fr3_follows_the_plan_within_the_motion_limits() {
    let Some(server) = start() else { return };
    let mut arm = connect();
    let start_q = arm.state().unwrap().q;
    let scene = plannable_scene(start_q);
    let mut planner = common::planner();
    let mut suction = FakeSuction::default();
    let rec = common::attempt(&config(true), &scene, &mut planner, &mut arm, &mut suction);
    let log = server.log();
    assert_eq!(
        rec.outcome,
        Outcome::Completed,
        "{:?}\nsimulator log:\n{log}",
        rec.errors
    );
    assert!(
        !log.contains("motion limit violated"),
        "the simulator saw a motion-limit violation:\n{log}"
    );
    let mut worst = 0.0f64;
    for s in &rec.stages {
        let e = s.executed.as_ref().expect("every stage ran");
        assert_eq!(e.reached.len(), s.planned.len(), "{}", s.stage);
        for (a, b) in e.reached.iter().zip(&s.planned) {
            worst = worst.max(max_joint_distance(a, b));
        }
        assert!(!e.samples.is_empty(), "{}", s.stage);
    }
    eprintln!(
        "worst waypoint error {worst:.5} rad over {} stages",
        rec.stages.len()
    );
    assert!(worst < 0.01, "a waypoint was missed by {worst} rad");
    assert_eq!(
        suction.commands,
        [SuctionState::Off, SuctionState::On, SuctionState::Off]
    );
    let end = arm.state().unwrap().q;
    assert!(
        max_joint_distance(&end, &sim::panda::HOME) < 0.01,
        "home: {end:?}"
    );
}

#[test]
fn a_dry_run_and_a_refused_plan_send_no_motion_to_the_simulated_fr3() {
    let Some(server) = start() else { return };
    let mut arm = connect();
    let before = arm.state().unwrap().q;
    let scene = plannable_scene(before);
    let mut planner = common::planner();
    let mut suction = FakeSuction::default();
    let rec = common::attempt(&config(false), &scene, &mut planner, &mut arm, &mut suction);
    assert_eq!(rec.outcome, Outcome::Planned, "{:?}", rec.errors);
    assert!(suction.commands.is_empty());

    let mut cfg = config(true);
    // A workspace box below the home pose's tool.
    cfg.workspace = Workspace {
        min: [0.1, -0.5, 0.0],
        max: [0.9, 0.5, 0.2],
    };
    let rec = common::attempt(&cfg, &scene, &mut planner, &mut arm, &mut suction);
    assert_eq!(rec.outcome, Outcome::Refused, "{:?}", rec.errors);
    assert!(rec.errors[0].contains("workspace box"), "{:?}", rec.errors);
    assert!(suction.commands.is_empty());
    let after = arm.state().unwrap().q;
    assert!(max_joint_distance(&before, &after) < 1e-4);
    let log = server.log();
    assert!(
        !log.contains("kMotionStarted"),
        "a motion was started:\n{log}"
    );
}
