//! `safepicking serve` as a process, queried by the Python client
//! (`python/safepicking_client`, environment from scripts/setup-python.sh,
//! which `make test` runs): same Q-values and action as the network itself;
//! the example script plans a pile; a bad checkpoint is a clear error.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use learner::dqn::{Dqn, DqnConfig};
use qnet::{ModelKind, NetConfig};
use rand::SeedableRng;
use sim::actions::ActionSetKind;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn python() -> PathBuf {
    let p = root().join(".venv-py/bin/python");
    assert!(
        p.is_file()
            && root()
                .join("python/safepicking_client/_proto/policy_pb2.py")
                .is_file(),
        "the Python client environment is missing: run scripts/setup-python.sh (make test does)"
    );
    p
}

/// The policy server on `checkpoint`; `.values[0]` is its address.
fn serve(checkpoint: &Path) -> testkit::Serving {
    let cmd = testkit::policy_server(env!("CARGO_BIN_EXE_safepicking"), checkpoint, "");
    testkit::serve_announcing(cmd, &["policy listening on "])
}

fn run_python(args: &[&str]) -> String {
    let out = Command::new(python()).args(args).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{args:?} failed:\n{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

#[test]
fn the_python_client_gets_the_network_s_own_answers_and_plans_a_pile() {
    let dir = tempfile::tempdir().unwrap();
    tch::manual_seed(11);
    let cfg = NetConfig {
        dropout: 0.0,
        ..NetConfig::new(ModelKind::FusionLite, ActionSetKind::Paper)
    };
    let dqn = Dqn::new(cfg, DqnConfig::default(), tch::Device::Cpu).unwrap();
    let ckpt = dir.path().join("ckpt");
    learner::checkpoint::save(&ckpt, &dqn, 1).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let obs = qnet::batch::synthetic_observation(&mut rng, 8, 7);
    let q = dqn.online.q_values_one(&obs).unwrap();
    let action = policy::server::best_action(&q, &[]);
    let case = serde_json::json!({
        "observation": obs.to_json(),
        "q_values": q,
        "action": action,
        "version": dqn.iteration,
        "model": "fusion-lite",
    });
    let case_path = dir.path().join("case.json");
    std::fs::write(&case_path, case.to_string()).unwrap();

    let server = serve(&ckpt);
    let check = root().join("python/tests/check_server.py");
    let out = run_python(&[
        check.to_str().unwrap(),
        &server.values[0],
        case_path.to_str().unwrap(),
    ]);
    testkit::assert_contains(&out, &["python client: ok"]);

    // The example: a pile's scene from the CLI, then Act and Plan.
    let scene = dir.path().join("scene.json");
    let st = Command::new(env!("CARGO_BIN_EXE_safepicking"))
        .args([
            "piles",
            "scene",
            "--seed",
            "9000",
            "--out",
            scene.to_str().unwrap(),
        ])
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    let example = root().join("python/examples/plan_pile.py");
    let out = run_python(&[
        example.to_str().unwrap(),
        &server.values[0],
        scene.to_str().unwrap(),
    ]);
    testkit::assert_contains(&out, &["plan for pile", "step  1"]);
}

#[test]
fn a_checkpoint_that_does_not_load_is_a_clear_error_at_start() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_safepicking"))
        .args(["serve", "--checkpoint", dir.path().to_str().unwrap()])
        .args(["--listen", "127.0.0.1:0", "--metrics-listen", ""])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    testkit::assert_contains(&err, &["no complete checkpoint"]);
    assert!(!err.contains("panicked"), "{err}");
}
