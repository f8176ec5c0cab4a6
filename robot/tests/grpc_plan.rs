//! Planning through a policy server's Plan gives the plan the same policy
//! makes in process, and a whole dry run works on it.

mod common;

use std::sync::atomic::AtomicBool;

use policy::model::Worker;
use policy::server::{serve, PolicyConfig, PolicyService};
use robot::kinematic::KinematicArm;
use robot::plan::{GrpcPlanner, Planner};
use robot::suction::FakeSuction;
use robot::{ArmModel, AttemptConfig, Outcome, Speeds};
use testkit::grpc::InProcess;

fn start_server() -> InProcess {
    let dir = common::root().join("policies/fusion-lite");
    let (net, version) = policy::model::load_checkpoint(&dir, tch::Device::Cpu).unwrap();
    let worker = Worker::start(
        Some(net),
        version,
        dir.display().to_string(),
        8,
        tch::Device::Cpu,
    );
    let cfg = PolicyConfig {
        token: None,
        tls: None,
        max_message_bytes: 1 << 20,
        objects: common::set(),
        env: sim::EnvConfig::default(),
        plan_time_limit: policy::server::DEFAULT_PLAN_TIME_LIMIT,
    };
    let service = PolicyService::new(worker, cfg);
    InProcess::start(false, |listener, shutdown| {
        serve(service, listener, shutdown)
    })
}

#[test]
fn a_policy_servers_plan_is_the_in_process_plan() {
    let server = start_server();
    let set = common::set();
    let scene = common::first_scene(&set);
    let arm = ArmModel::panda().kinematics();
    let mut remote = GrpcPlanner::connect(&server.addr, None, &set).unwrap();
    let mut local = common::planner();
    let a = remote.plan(&scene, &set, &arm).unwrap();
    let b = local.plan(&scene, &set, &arm).unwrap();
    let actions =
        |p: &robot::plan::PolicyPlan| p.steps.iter().map(|s| s.action).collect::<Vec<_>>();
    assert_eq!(actions(&a), actions(&b));
    assert_eq!(a.version, b.version);
    for (x, y) in a.steps.iter().zip(&b.steps) {
        assert!(
            (x.q_value - y.q_value).abs() < 1e-4,
            "{} vs {}",
            x.q_value,
            y.q_value
        );
    }
    assert!(a.model.starts_with("fusion-lite"), "{}", a.model);

    // A dry run on the server's plan: joint path, checks, record.
    let rec = robot::run_attempt(
        &AttemptConfig {
            arm: ArmModel::panda(),
            workspace: Default::default(),
            speeds: Speeds::default(),
            execute: false,
            recover: false,
            release_at_home: true,
        },
        &scene,
        &set,
        &mut remote,
        &mut KinematicArm::new(ArmModel::panda(), sim::panda::HOME),
        &mut FakeSuction::default(),
        &AtomicBool::new(false),
    );
    assert_eq!(rec.outcome, Outcome::Planned, "{:?}", rec.errors);
    assert_eq!(rec.plan.unwrap().source, server.addr);
}

#[test]
fn a_server_with_other_classes_is_refused_at_connect() {
    let server = start_server();
    let other = sim::objects::ObjectSet::new(
        "other",
        vec![sim::objects::ObjectClass::uniform(
            "box",
            rapier3d::prelude::SharedShape::cuboid(0.05, 0.05, 0.05),
            0.2,
            0.5,
        )],
    )
    .unwrap();
    let e = match GrpcPlanner::connect(&server.addr, None, &other) {
        Err(e) => e,
        Ok(_) => panic!("connected to a server with other classes"),
    };
    assert!(e.to_string().contains("classes"), "{e}");
}
