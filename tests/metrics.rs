//! The admin endpoints of the policy server and the evaluator processes:
//! Prometheus's own linter accepts their text, each carries its families,
//! and `safepicking probe` reads their health answers. (The replay service,
//! the learner and the actors are checked the same way in `tests/train.rs`
//! and `tests/replay_serve.rs`.)

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_safepicking"))
}

/// `safepicking probe URL`: (exit success, standard error).
fn probe(url: &str) -> (bool, String) {
    let out = bin().args(["probe", url]).output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn the_policy_server_serves_linted_metrics_and_health_answers() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let cmd = testkit::policy_server(
        env!("CARGO_BIN_EXE_safepicking"),
        &root.join("policies/fusion-lite"),
        "127.0.0.1:0",
    );
    let mut a = testkit::spawn_announcing(cmd, &["policy listening on ", "metrics on "]);
    let url = a.values[1].trim().to_string();
    let text = testkit::scrape(&url);
    testkit::promtool_check(&text);
    for family in [
        "safepicking_policy_requests_total{rpc=\"act\"} 0",
        "safepicking_policy_plans_stopped_total{reason=\"cancelled\"} 0",
        "safepicking_policy_parameter_version ",
        "safepicking_policy_act_latency_seconds_count 0",
    ] {
        assert!(text.contains(family), "{family}:\n{text}");
    }
    let base = url.trim_end_matches("/metrics");
    // Loaded from a checkpoint: ready at once.
    assert!(probe(&format!("{base}/ready")).0);
    assert!(probe(&format!("{base}/live")).0);
    let (ok, err) = probe(&format!("{base}/nothing"));
    assert!(!ok && err.contains("answered 404"), "{err}");
    let _ = a.child.kill();
    let _ = a.child.wait();
}

#[test]
fn the_evaluator_serves_linted_metrics_before_any_parameters() {
    let dir = tempfile::tempdir().unwrap();
    // A parameter source that never answers: the evaluator waits for it and
    // serves its metrics meanwhile.
    let mut child = bin()
        .args(["evaluator", "--params", "http://127.0.0.1:9"])
        .args(["--metrics-listen", "127.0.0.1:0", "--run-dir"])
        .arg(dir.path())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    let url = loop {
        line.clear();
        assert!(err.read_line(&mut line).unwrap() > 0, "exited early");
        if let Some((_, u)) = line.split_once("evaluator metrics on ") {
            break u.trim().to_string();
        }
    };
    let text = testkit::scrape(&url);
    testkit::promtool_check(&text);
    testkit::assert_contains(&text, &["safepicking_eval_up 1"]);
    assert!(probe(&url.replace("/metrics", "/ready")).0);
    let _ = child.kill();
    let _ = child.wait();
}
