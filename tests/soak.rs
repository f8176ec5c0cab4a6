//! `safepicking soak` on a small fleet for 72 s: faults
//! are injected (the seed's schedule kills the replay service, an actor and
//! the launcher), the fleet comes back each time, training goes on, and no
//! acknowledged step that a checkpoint covered is lost.

use std::path::Path;
use std::process::Command;

fn config(dir: &Path, port: u16) -> std::path::PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(root.join("config/soak.toml"))
        .unwrap()
        .replace(
            "run_dir = \"runs/soak\"",
            &format!("run_dir = \"{}\"", dir.join("run").display()),
        )
        .replace("127.0.0.1:50461", &format!("127.0.0.1:{port}"))
        .replace(
            "pile_dir = \".cache/train-piles\"",
            &format!("pile_dir = \"{}\"", dir.join("piles").display()),
        )
        .replace("piles = 100", "piles = 20");
    let p = dir.join("soak.toml");
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn a_soak_with_faults_loses_no_covered_step_and_training_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let port = testkit::free_port();
    let cfg = config(dir.path(), port);
    let out = Command::new(env!("CARGO_BIN_EXE_safepicking"))
        .args(["soak", "--config", cfg.to_str().unwrap()])
        .args(["--minutes", "1.2", "--mean-fault-interval-s", "8"])
        .args([
            "--weights",
            "1,1,1",
            "--probe-checkpoint-s",
            "5",
            "--seed",
            "3",
        ])
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stdout}\n{stderr}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("run/soak.json")).unwrap())
            .unwrap();
    let r = &report[1];
    let faults = r["faults"].as_array().unwrap();
    let killed = |v: &str| faults.iter().filter(|f| f["victim"] == v).count();
    assert!(
        killed("replay") >= 1 && killed("launcher") >= 1 && killed("actor") >= 1,
        "{stderr}"
    );
    // Every restart of the service was seen by the probe and checked.
    let checks = r["checks"].as_array().unwrap();
    assert!(checks.len() >= killed("replay"), "{stderr}");
    assert!(r["covered_checked"].as_u64().unwrap() > 0, "{stderr}");
    assert_eq!(r["covered_lost"], 0, "{stderr}");
    // A killed launcher's replay service stops cleanly, with a final
    // checkpoint: nothing acknowledged is lost then.
    assert_eq!(r["lost_after_clean_stops"], 0, "{stderr}");
    assert!(r["probe_acked"].as_u64().unwrap() > 30, "{stderr}");
    assert_eq!(r["keys_reused"], 0, "{stderr}");
    assert!(r["launcher_starts"].as_u64().unwrap() >= 2);
    assert!(
        r["last_iteration"].as_u64().unwrap() > r["first_iteration"].as_u64().unwrap(),
        "{stderr}"
    );
    testkit::assert_contains(&stdout, &["checked, 0 lost;"]);
}
