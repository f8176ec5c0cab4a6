//! The policy service end to end on 127.0.0.1:0: answers equal the network's
//! own, a followed learner's new version is picked up, Plan rolls the policy
//! in the simulator, malformed requests are refused and counted.

use std::time::{Duration, Instant};

use learner::dqn::{Dqn, DqnConfig};
use policy::client::{observation_to_proto, PolicyClient};
use policy::model::Worker;
use policy::server::{serve, PolicyConfig, PolicyService};
use policy::PolicyError;
use testkit::grpc::InProcess;

use proto::policy as pb;
use qnet::{ModelKind, NetConfig, QNet};
use rand::SeedableRng;
use sim::actions::ActionSetKind;
use tch::Device;

fn config(token: Option<&str>) -> PolicyConfig {
    PolicyConfig {
        token: token.map(String::from),
        tls: None,
        max_message_bytes: 1 << 20,
        objects: sim::objects::ObjectSetSpec::Ycb7.load().unwrap(),
        env: sim::EnvConfig::default(),
        plan_time_limit: policy::server::DEFAULT_PLAN_TIME_LIMIT,
    }
}

fn start(worker: Worker, cfg: PolicyConfig) -> InProcess {
    let service = PolicyService::new(worker, cfg);
    InProcess::start(false, |listener, shutdown| {
        serve(service, listener, shutdown)
    })
}

fn net_config() -> NetConfig {
    NetConfig {
        dropout: 0.0,
        ..NetConfig::new(ModelKind::FusionLite, ActionSetKind::Paper)
    }
}

fn observation(seed: u64) -> sim::Observation {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    qnet::batch::synthetic_observation(&mut rng, 8, 7)
}

fn argmax(q: &[f32]) -> usize {
    policy::server::best_action(q, &[])
}

#[test]
fn answers_equal_the_network_loaded_from_a_checkpoint() {
    tch::manual_seed(1);
    let dqn = Dqn::new(net_config(), DqnConfig::default(), Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let ckpt = learner::checkpoint::save(dir.path(), &dqn, 2).unwrap();
    // The checkpoint root works as well as the checkpoint itself.
    let (net, version) = policy::model::load_checkpoint(dir.path(), Device::Cpu).unwrap();
    assert_eq!(version, dqn.iteration);
    let worker = Worker::start(
        Some(net),
        version,
        ckpt.display().to_string(),
        8,
        Device::Cpu,
    );
    let server = start(worker, config(None));
    let mut c = PolicyClient::connect(&server.addr, None, None).unwrap();
    for seed in 0..3 {
        let obs = observation(seed);
        let want = dqn.online.q_values_one(&obs).unwrap();
        let got = c.act(&obs, &[], true).unwrap();
        assert_eq!(got.q_values.len(), 729);
        for (a, b) in got.q_values.iter().zip(&want) {
            assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
        }
        assert_eq!(got.action as usize, argmax(&want));
        let m = got.motion.unwrap();
        let steps = sim::actions::ActionSet::new(ActionSetKind::Paper)
            .decode(got.action as usize)
            .unwrap();
        assert_eq!([m.x, m.y, m.z], steps.translation());
        assert!(!got.terminate);
        // Restricted to a set of valid actions, the best of those.
        let valid = [3u32, 100, 700];
        let r = c.act(&obs, &valid, false).unwrap();
        let best = valid
            .iter()
            .copied()
            .max_by(|a, b| want[*a as usize].total_cmp(&want[*b as usize]))
            .unwrap();
        assert_eq!(r.action, best);
        assert!(r.q_values.is_empty());
    }
    let info = c.info().unwrap();
    assert_eq!(
        (
            info.model.as_str(),
            info.action_set.as_str(),
            info.num_actions,
            info.num_classes
        ),
        ("fusion-lite", "paper", 729, 7)
    );
    assert_eq!(info.classes.len(), 7);
}

#[test]
fn a_followed_learner_s_new_version_is_picked_up() {
    let source = params::ParamSource::new();
    let learner = InProcess::start(false, |listener, shutdown| {
        source.clone().serve(listener, shutdown)
    });
    tch::manual_seed(2);
    let a = QNet::new(net_config(), Device::Cpu);
    tch::manual_seed(3);
    let b = QNet::new(net_config(), Device::Cpu);
    source.publish(100, qnet::blob::encode(&a, 100));

    let opts = policy::run::ServeOptions {
        source: policy::run::Source::Follow(learner.addr.clone()),
        device: Device::Cpu,
        max_batch: 8,
        service: config(None),
    };
    let worker = learner
        .rt
        .block_on(policy::run::start_worker(&opts))
        .unwrap();
    let server = start(worker, config(None));
    let mut c = PolicyClient::connect(&server.addr, None, None).unwrap();
    let obs = observation(5);
    let wait_version = |c: &mut PolicyClient, v: u64| {
        let t = Instant::now();
        while c.info().unwrap().version != v {
            assert!(
                t.elapsed() < Duration::from_secs(20),
                "version {v} never arrived"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    wait_version(&mut c, 100);
    let r = c.act(&obs, &[], true).unwrap();
    assert_eq!(r.version, 100);
    assert_eq!(r.q_values, a.q_values_one(&obs).unwrap());
    source.publish(200, qnet::blob::encode(&b, 200));
    wait_version(&mut c, 200);
    let r = c.act(&obs, &[], true).unwrap();
    assert_eq!(r.version, 200);
    assert_eq!(r.q_values, b.q_values_one(&obs).unwrap());
    assert_eq!(metric("safepicking_policy_parameter_version"), 200.0);
}

/// The value of one series (`name` or `name{labels}`) in this process's
/// metrics (the servers of a test share the process's recorder).
fn metric(series: &str) -> f64 {
    let text = svc::telemetry::install()
        .unwrap()
        .render(svc::telemetry::Scope::Process);
    testkit::metric(&text, series).unwrap_or_else(|| panic!("no {series} in\n{text}"))
}

/// Plans stopped (at the time limit, cancelled by their client) so far.
fn plans_stopped() -> (u64, u64) {
    let n = |r: &str| {
        metric(&format!(
            "safepicking_policy_plans_stopped_total{{reason=\"{r}\"}}"
        )) as u64
    };
    (n("time_limit"), n("cancelled"))
}

fn plans_running() -> u64 {
    metric("safepicking_policy_plans_running") as u64
}

fn code(e: PolicyError) -> (tonic::Code, String) {
    match e {
        PolicyError::Rpc { code, message } => (code, message),
        other => panic!("{other}"),
    }
}

#[test]
fn malformed_requests_are_refused_counted_and_serving_goes_on() {
    tch::manual_seed(4);
    let net = QNet::new(net_config(), Device::Cpu);
    let worker = Worker::start(Some(net), 1, "test".into(), 8, Device::Cpu);
    let server = start(worker, config(Some("tok")));
    // Without the token: refused.
    let mut anon = PolicyClient::connect(&server.addr, None, None).unwrap();
    assert_eq!(
        code(anon.info().unwrap_err()).0,
        tonic::Code::Unauthenticated
    );
    let mut c = PolicyClient::connect(&server.addr, Some("tok".into()), None).unwrap();
    let good = observation_to_proto(&observation(1));
    let req = |o: proto::replay::Observation, valid: Vec<u32>| pb::ActRequest {
        observation: Some(o),
        valid_actions: valid,
        return_q_values: false,
    };
    let mut short = good.clone();
    short.heights = short.heights.slice(8..);
    let mut nan = good.clone();
    let mut h = nan.heights.to_vec();
    h[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
    nan.heights = h.into();
    let mut classes = good.clone();
    classes.num_classes = 6;
    // Finite but no pile's: heights of 3e38, a pose at 1e30, no object at all.
    let mut huge = good.clone();
    let mut h = huge.heights.to_vec();
    h[0..4].copy_from_slice(&3e38f32.to_le_bytes());
    huge.heights = h.into();
    let mut far = good.clone();
    far.objects[8] = 1e30;
    let mut empty = good.clone();
    empty.object_mask = vec![0u8; 8].into();
    let cases = [
        (req(short, vec![]), "heights"),
        (req(nan, vec![]), "non-finite"),
        (req(classes, vec![]), "classes"),
        (req(huge, vec![]), "heights must be within"),
        (req(far, vec![]), "row 0: position"),
        (req(empty, vec![]), "no object"),
        (req(good.clone(), vec![5, 729]), "valid_actions"),
        (
            pb::ActRequest {
                observation: None,
                ..req(good.clone(), vec![])
            },
            "missing",
        ),
    ];
    let n = cases.len() as u64;
    for (r, want) in cases {
        let (code, msg) = code(c.act_raw(r).unwrap_err());
        assert_eq!(code, tonic::Code::InvalidArgument, "{msg}");
        assert!(msg.contains(want), "{want}: {msg}");
    }
    let rejected = metric("safepicking_policy_rejected_total");
    assert_eq!(rejected, n as f64);
    // Oversized: refused by the transport limit, with its own status.
    let mut big = good.clone();
    big.ee_history = vec![0.0; 400_000];
    let (code2, msg) = code(c.act_raw(req(big, vec![])).unwrap_err());
    testkit::grpc::assert_too_large(code2, &msg);
    // Still serving.
    assert!(c.act_raw(req(good, vec![])).is_ok());
    assert_eq!(metric("safepicking_policy_rejected_total"), rejected);
}

/// A scene the robot would see: the first evaluation pile with a reachable
/// grasp, its target and grasp point as the simulator chose them; and the
/// target object.
fn plan_request() -> (pb::PlanRequest, sim::pile::PileObject) {
    let set = sim::objects::ObjectSetSpec::Ycb7.load().unwrap();
    let pcfg = sim::pile::PileConfig::default();
    let mut env = sim::PickingEnv::new(
        sim::PileSource::Generate(set.clone(), pcfg.clone()),
        sim::EnvConfig::default(),
    )
    .unwrap();
    let seed = (9000..9020)
        .find(|s| sim::Environment::reset(&mut env, *s).is_ok())
        .unwrap();
    let target = sim::Environment::episode_info(&env).unwrap().target;
    let grasp = env.tool_pose().unwrap().translation;
    let pile = sim::pile::generate_pile(&set, seed, &pcfg).unwrap();
    let objects: Vec<pb::PlanObject> = pile
        .objects
        .iter()
        .map(|o| pb::PlanObject {
            class_index: o.class as u32,
            pose: Some(pb::Pose {
                x: o.position[0] as f64,
                y: o.position[1] as f64,
                z: o.position[2] as f64,
                qx: o.rotation[0] as f64,
                qy: o.rotation[1] as f64,
                qz: o.rotation[2] as f64,
                qw: o.rotation[3] as f64,
            }),
        })
        .collect();
    let req = pb::PlanRequest {
        objects,
        target: target as u32,
        grasp_x: grasp.x,
        grasp_y: grasp.y,
        grasp_z: grasp.z,
        max_steps: 3,
    };
    (req, pile.objects[target])
}

#[test]
fn plan_rolls_the_policy_in_the_simulator_from_given_poses() {
    let (req, t) = plan_request();
    let grasp = [req.grasp_x, req.grasp_y, req.grasp_z];
    tch::manual_seed(5);
    let net = QNet::new(net_config(), Device::Cpu);
    let worker = Worker::start(Some(net), 7, "test".into(), 8, Device::Cpu);
    let server = start(worker, config(None));
    let mut c = PolicyClient::connect(&server.addr, None, None).unwrap();
    let plan = c.plan(req.clone()).unwrap();
    assert_eq!(plan.version, 7);
    let start = plan.start.unwrap();
    // The tool starts at the target, above it.
    assert!(
        ((start.x - t.position[0] as f64).powi(2) + (start.y - t.position[1] as f64).powi(2))
            .sqrt()
            < 0.1
    );
    assert!(!plan.steps.is_empty() && plan.steps.len() <= 3);
    let mut prev = start;
    for s in &plan.steps {
        let m = s.motion.unwrap();
        let tool = s.tool.unwrap();
        // Each step moves the tool by its motion (IK tolerance).
        let moved = [tool.x - prev.x, tool.y - prev.y, tool.z - prev.z];
        for (d, want) in moved.iter().zip([m.x, m.y, m.z]) {
            assert!((d - want).abs() < 0.01, "{moved:?} vs {m:?}");
        }
        prev = tool;
    }
    assert!(plan.translation.is_finite() && plan.translation >= 0.0);
    // A bad scene is INVALID_ARGUMENT: a target that is not there, a grasp
    // far from the target, an object outside the workspace, too many objects.
    let (code_, msg) = code(
        c.plan(pb::PlanRequest {
            target: 99,
            ..req.clone()
        })
        .unwrap_err(),
    );
    assert_eq!(code_, tonic::Code::InvalidArgument, "{msg}");
    testkit::assert_contains(&msg, &["target"]);
    let far_grasp = pb::PlanRequest {
        grasp_x: grasp[0] + 10.0,
        ..req.clone()
    };
    let (code_, msg) = code(c.plan(far_grasp).unwrap_err());
    assert!(
        code_ == tonic::Code::InvalidArgument && msg.contains("grasp"),
        "{msg}"
    );
    let mut outside = req.clone();
    outside.objects[0].pose.as_mut().unwrap().x = 1e300;
    let (code_, msg) = code(c.plan(outside).unwrap_err());
    assert!(
        code_ == tonic::Code::InvalidArgument && msg.contains("workspace"),
        "{msg}"
    );
    let mut crowd = req.clone();
    let o = crowd.objects[0];
    crowd.objects.extend(std::iter::repeat_n(o, 200));
    let t0 = std::time::Instant::now();
    let (code_, msg) = code(c.plan(crowd).unwrap_err());
    assert!(
        code_ == tonic::Code::InvalidArgument && msg.contains("at most"),
        "{msg}"
    );
    assert!(t0.elapsed() < std::time::Duration::from_secs(5));
}

#[test]
fn tls_and_token_together() {
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let cert = ck.cert.pem().into_bytes();
    tch::manual_seed(6);
    let net = QNet::new(net_config(), Device::Cpu);
    let worker = Worker::start(Some(net), 1, "test".into(), 8, Device::Cpu);
    let cfg = PolicyConfig {
        tls: Some(svc::grpc::TlsIdentity {
            cert_pem: cert.clone(),
            key_pem: ck.signing_key.serialize_pem().into_bytes(),
        }),
        ..config(Some("t0k"))
    };
    let server = start(worker, cfg);
    let https = server.addr.replace("http://", "https://");
    let tls = replay::grpc::client::ClientTls {
        ca_pem: cert,
        domain: Some("localhost".into()),
    };
    let mut c = PolicyClient::connect(&https, Some("t0k".into()), Some(tls.clone())).unwrap();
    assert_eq!(c.act(&observation(2), &[], false).unwrap().version, 1);
    // The right certificate but no token: refused.
    let mut anon = PolicyClient::connect(&https, None, Some(tls)).unwrap();
    assert_eq!(
        code(anon.info().unwrap_err()).0,
        tonic::Code::Unauthenticated
    );
    // Plaintext to the TLS port fails.
    assert!(
        PolicyClient::connect(&server.addr, Some("t0k".into()), None)
            .and_then(|mut c| c.info())
            .is_err()
    );
}

#[test]
fn reflection_lists_the_policy_service_only() {
    tch::manual_seed(1);
    let net = QNet::new(net_config(), Device::Cpu);
    let worker = Worker::start(Some(net), 1, "test".into(), 8, Device::Cpu);
    let server = start(worker, config(None));
    let names = server.rt.block_on(async {
        testkit::grpc::list_services(testkit::grpc::channel(&server.addr).await).await
    });
    // Not the replay service or the learner's parameter source, which share
    // the descriptor set.
    assert_eq!(names, ["safepicking.policy.v1.Policy"]);
}

/// Waits up to 10 s for `done` (polled every 10 ms).
fn eventually(done: impl Fn() -> bool) -> bool {
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(10) {
        if done() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    false
}

#[test]
fn plan_stops_at_its_time_limit_and_when_its_call_goes() {
    let (req, _) = plan_request();
    tch::manual_seed(5);
    let start_server = |limit: Duration| {
        let net = QNet::new(net_config(), Device::Cpu);
        let worker = Worker::start(Some(net), 7, "test".into(), 8, Device::Cpu);
        start(
            worker,
            PolicyConfig {
                plan_time_limit: limit,
                ..config(None)
            },
        )
    };
    // Past the server's limit: DEADLINE_EXCEEDED with the reason, counted.
    let server = start_server(Duration::from_millis(1));
    let mut c = PolicyClient::connect(&server.addr, None, None).unwrap();
    let (code_, msg) = code(c.plan(req.clone()).unwrap_err());
    assert_eq!(code_, tonic::Code::DeadlineExceeded, "{msg}");
    testkit::assert_contains(&msg, &["time limit of 0.00 s"]);
    assert_eq!(plans_stopped(), (1, 0));

    // A call whose own deadline passes, and one its client abandons: the
    // simulation stops (nothing runs after) and is counted as cancelled.
    let server = start_server(policy::server::DEFAULT_PLAN_TIME_LIMIT);
    let rt = &server.rt;
    let mut raw = rt
        .block_on(pb::policy_client::PolicyClient::connect(
            server.addr.clone(),
        ))
        .unwrap();
    let mut short = tonic::Request::new(req.clone());
    short.set_timeout(Duration::from_millis(1));
    let err = rt.block_on(raw.plan(short)).unwrap_err();
    assert!(
        matches!(
            err.code(),
            tonic::Code::DeadlineExceeded | tonic::Code::Cancelled
        ),
        "{err}"
    );
    let plans_before = metric("safepicking_policy_requests_total{rpc=\"plan\"}");
    // Under load the deadline can pass before the handler runs at all; once
    // it has run, its simulation must stop and be counted.
    let first = if eventually(|| plans_stopped() == (1, 1)) {
        1
    } else {
        assert_eq!(
            metric("safepicking_policy_requests_total{rpc=\"plan\"}"),
            plans_before,
            "a Plan ran past its call's deadline: {:?}",
            plans_stopped()
        );
        0
    };
    assert!(eventually(|| plans_running() == 0));
    let call = {
        let (mut raw, req) = (raw.clone(), req.clone());
        rt.spawn(async move { raw.plan(req).await })
    };
    assert!(eventually(|| plans_running() == 1));
    call.abort();
    assert!(
        eventually(|| plans_stopped() == (1, first + 1)),
        "{:?}",
        plans_stopped()
    );
    assert!(eventually(|| plans_running() == 0));
    // The server still plans.
    let plan = rt.block_on(raw.plan(req)).unwrap().into_inner();
    assert!(!plan.steps.is_empty());
    assert_eq!(plans_stopped(), (1, first + 1));
}
