//! deploy/: the Prometheus config and rules (promtool), the Grafana
//! dashboard, the Kubernetes manifests (validated offline), and a real
//! docker-compose fleet: 2 actors train, Prometheus scrapes every service, a
//! crashed actor comes back, `down` / `up` resumes from checkpoints, and the
//! iceoryx2 overlay carries both actors' steps through shared memory.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn run(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn promtool() -> Command {
    let found = Command::new("promtool")
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        found,
        "promtool is missing: `make deploy-tools` installs Debian's prometheus package"
    );
    Command::new("promtool")
}

#[test]
fn the_prometheus_config_and_rules_pass_promtool_and_their_unit_tests() {
    let dir = root().join("deploy/prometheus");
    let out = run(promtool()
        .args(["check", "config", "prometheus.yml"])
        .current_dir(&dir));
    let text = String::from_utf8_lossy(&out.stdout);
    testkit::assert_contains(&text, &["1 rule files found"]);
    run(promtool()
        .args(["check", "rules", "rules.yml"])
        .current_dir(&dir));
    // The alerts fire on a stalled learner and a starving replay, and only then.
    let out = run(promtool()
        .args(["test", "rules", "rules_test.yml"])
        .current_dir(&dir));
    assert!(String::from_utf8_lossy(&out.stdout).contains("SUCCESS"));
}

/// Metric names in a PromQL expression (`safepicking_*` and recorded `safepicking:*`).
fn metric_names(expr: &str) -> Vec<String> {
    let mut names = Vec::new();
    let mut rest = expr;
    while let Some(i) = rest.find("safepicking") {
        let tail = &rest[i..];
        let end = tail
            .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_' || c == ':'))
            .unwrap_or(tail.len());
        names.push(tail[..end].to_string());
        rest = &tail[end..];
    }
    names
}

fn dashboard_exprs() -> Vec<String> {
    let text = std::fs::read_to_string(root().join("deploy/grafana/safepicking-fleet.json"))
        .expect("dashboard JSON");
    let d: serde_json::Value = serde_json::from_str(&text).expect("dashboard is JSON");
    let panels = d["panels"].as_array().expect("panels");
    let mut exprs = Vec::new();
    for p in panels {
        let targets = p["targets"].as_array().expect("targets");
        assert!(!targets.is_empty(), "panel {} has no query", p["title"]);
        for t in targets {
            exprs.push(t["expr"].as_str().expect("expr").to_string());
        }
    }
    exprs
}

/// Names recorded by rules.yml.
fn recorded_names() -> Vec<String> {
    let text = std::fs::read_to_string(root().join("deploy/prometheus/rules.yml")).unwrap();
    text.lines()
        .filter_map(|l| l.trim().strip_prefix("- record: "))
        .map(str::to_string)
        .collect()
}

#[test]
fn the_dashboard_covers_the_fleet_with_metrics_that_exist() {
    let exprs = dashboard_exprs();
    let all = exprs.join("\n");
    // What the dashboard must show.
    for needed in [
        "safepicking:env_steps:rate1m",
        "safepicking_replay_size_items",
        "safepicking_replay_samples_per_insert_ratio",
        "safepicking_learner_loss",
        "safepicking:learner_updates:rate1m",
        "safepicking_actor_policy_lag_versions",
        "safepicking_eval_translation_meters",
        "safepicking_eval_velocity_meters_per_second",
        "safepicking_policy_act_latency_seconds_bucket",
    ] {
        assert!(all.contains(needed), "the dashboard does not show {needed}");
    }
    // Every name is exported by some crate or recorded by a rule (the live
    // compose test checks them against a real scrape too).
    let mut sources = String::new();
    for dir in ["actor", "learner", "replay", "policy", "fleet"] {
        for e in walk(&root().join(dir).join("src")) {
            sources.push_str(&std::fs::read_to_string(e).unwrap());
        }
    }
    let recorded = recorded_names();
    for e in &exprs {
        for n in metric_names(e) {
            let base = n
                .strip_suffix("_bucket")
                .or_else(|| n.strip_suffix("_count"))
                .unwrap_or(&n);
            assert!(
                recorded.contains(&n) || sources.contains(&format!("\"{base}")),
                "dashboard metric {n} is neither exported nor recorded"
            );
        }
    }
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
    out
}

#[test]
fn the_kubernetes_manifests_validate_offline() {
    let python = root().join(".venv-py/bin/python");
    assert!(
        python.is_file(),
        "{} is missing: `make python-setup` makes it",
        python.display()
    );
    promtool(); // the check runs promtool on the embedded Prometheus config
    let out = run(Command::new(python)
        .arg(root().join("deploy/tests/check_k8s.py"))
        .arg(root()));
    let text = String::from_utf8_lossy(&out.stdout);
    testkit::assert_contains(&text, &["resources valid against Kubernetes"]);
    testkit::assert_contains(&text, &["5 workloads annotated"]);
}

// ---------------------------------------------------------------------------
// The compose fleet.

fn docker_available() -> Result<(), String> {
    let ok = |c: &mut Command| {
        c.stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    };
    if !ok(Command::new("docker").arg("info")) {
        return Err("no Docker engine answers `docker info`".into());
    }
    if !ok(Command::new("docker-compose").arg("version")) {
        return Err("docker-compose is not installed".into());
    }
    Ok(())
}

/// `docker-compose` for one project; torn down (containers, network,
/// volumes) when dropped.
struct Fleet {
    project: String,
    env: Vec<(String, String)>,
    /// Compose files after docker-compose.yml (overlays).
    overlays: Vec<&'static str>,
}

impl Fleet {
    fn compose(&self) -> Command {
        let mut c = Command::new("docker-compose");
        c.args(["-f"]).arg(root().join("deploy/docker-compose.yml"));
        for o in &self.overlays {
            c.arg("-f").arg(root().join("deploy").join(o));
        }
        c.args(["-p", &self.project])
            .current_dir(root().join("deploy"));
        for (k, v) in &self.env {
            c.env(k, v);
        }
        c
    }

    fn containers(&self, service: &str) -> Vec<String> {
        let out = run(self.compose().args(["ps", "-q", service]));
        String::from_utf8_lossy(&out.stdout)
            .split_whitespace()
            .map(String::from)
            .collect()
    }

    fn logs(&self) -> String {
        let out = self.compose().args(["logs", "--tail", "40"]).output();
        out.map(|o| String::from_utf8_lossy(&o.stdout).into_owned())
            .unwrap_or_default()
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        let _ = self
            .compose()
            .args(["down", "-v", "--remove-orphans", "-t", "5"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
    }
}

fn inspect(container: &str, format: &str) -> String {
    let out = run(Command::new("docker").args(["inspect", "-f", format, container]));
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

/// The body of `GET path` on 127.0.0.1:`port` when it answers 200.
fn http_get(port: u16, path: &str) -> Option<String> {
    let url = format!("http://127.0.0.1:{port}{path}");
    match svc::telemetry::get(&url, Duration::from_secs(5)) {
        Ok((200, body)) => Some(body),
        _ => None,
    }
}

fn encode(q: &str) -> String {
    q.bytes()
        .map(|b| match b {
            b'a'..=b'z' | b'A'..=b'Z' | b'0'..=b'9' | b'_' | b'-' | b'.' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// The values of an instant query (one per series).
fn query(port: u16, q: &str) -> Vec<f64> {
    let Some(body) = http_get(port, &format!("/api/v1/query?query={}", encode(q))) else {
        return vec![];
    };
    let v: serde_json::Value = serde_json::from_str(&body).unwrap_or_default();
    v["data"]["result"]
        .as_array()
        .map(|r| {
            r.iter()
                .filter_map(|s| s["value"][1].as_str()?.parse().ok())
                .collect()
        })
        .unwrap_or_default()
}

/// Waits (up to `secs`) for `cond`; panics with the fleet's logs otherwise.
fn wait_for(fleet: &Fleet, what: &str, secs: u64, mut cond: impl FnMut() -> bool) {
    let t = Instant::now();
    while !cond() {
        if t.elapsed() > Duration::from_secs(secs) {
            panic!("timed out waiting for {what}\n{}", fleet.logs());
        }
        std::thread::sleep(Duration::from_secs(1));
    }
    eprintln!("{what}: {:.0} s", t.elapsed().as_secs_f64());
}

/// A tiny experiment: fusion-lite, batch 16, parameters every 10 iterations,
/// checkpoints every 20, evaluation of 4 piles (9000 and 9001 have no
/// reachable grasp) every 20.
fn tiny_experiment(dir: &Path) -> PathBuf {
    let p = dir.join("experiment.toml");
    std::fs::write(
        &p,
        format!(
            r#"transport = "grpc"
metrics_every_s = 1.0

[replay]
checkpoint_every_s = 5
{table}
[learner]
model = "fusion-lite"
batch = 16
publish_every = 10
checkpoint_every = 20

[actor]
envs = 1
piles = 20

[eval]
every = 20
piles = 4
"#,
            table = testkit::tiny_table("replay.")
        ),
    )
    .unwrap();
    p
}

#[test]
fn a_compose_fleet_trains_is_scraped_survives_an_actor_crash_and_resumes() {
    if let Err(why) = docker_available() {
        eprintln!("skipping the docker-compose fleet test: {why}");
        return;
    }
    // The images, from this build's binary (idempotent; the base once).
    let t = Instant::now();
    run(Command::new(root().join("deploy/scripts/images.sh"))
        .arg(env!("CARGO_BIN_EXE_safepicking"))
        .current_dir(root()));
    eprintln!("images: {:.0} s", t.elapsed().as_secs_f64());

    let dir = tempfile::tempdir().unwrap();
    let exp = tiny_experiment(dir.path());
    let prom = testkit::free_port();
    let fleet = Fleet {
        project: format!("sptest{}", std::process::id()),
        env: vec![
            ("SAFEPICKING_EXPERIMENT".into(), exp.display().to_string()),
            ("SAFEPICKING_PROMETHEUS_PORT".into(), prom.to_string()),
            (
                "SAFEPICKING_POLICY_PORT".into(),
                testkit::free_port().to_string(),
            ),
        ],
        overlays: vec![],
    };
    run(fleet.compose().args(["up", "-d", "--scale", "actor=2"]));

    // Training advances and parameters travel, seen through Prometheus.
    wait_for(&fleet, "learner iteration 40 in Prometheus", 300, || {
        query(prom, "safepicking_learner_iterations_total")
            .first()
            .is_some_and(|&v| v >= 40.0)
    });
    wait_for(&fleet, "both actors acting with version >= 20", 60, || {
        let v = query(prom, "safepicking_actor_parameter_version");
        v.len() == 2 && v.iter().all(|&x| x >= 20.0)
    });
    wait_for(
        &fleet,
        "the policy server following the learner",
        120,
        || {
            query(prom, "safepicking_policy_parameter_version")
                .first()
                .is_some_and(|&v| v >= 10.0)
        },
    );
    wait_for(&fleet, "an evaluation point with episodes", 240, || {
        query(prom, "safepicking_eval_iteration")
            .first()
            .is_some_and(|&v| v >= 20.0)
            && query(prom, "safepicking_eval_episodes")
                .first()
                .is_some_and(|&v| v >= 1.0)
    });
    // Every target is scraped: replay, learner, evaluator, policy, 2 actors.
    wait_for(&fleet, "all 6 targets up", 60, || {
        let up = query(prom, "up == 1");
        up.len() == 6
    });
    // The limiter holds samples to 16 per insert past the first 64, within
    // its error buffer (320) and one batch (16), whoever is the slower side.
    let samples = query(prom, "safepicking_replay_samples_total");
    let inserts = query(prom, "safepicking_replay_inserts_total");
    let ratio = query(prom, "safepicking_replay_samples_per_insert_ratio");
    let (s, n) = (samples[0], inserts[0]);
    assert!(
        (s - 16.0 * (n - 64.0)).abs() <= 320.0 + 16.0,
        "{s} samples for {n} inserts (ratio {ratio:?})"
    );
    assert!((ratio[0] - s / n).abs() < 0.5, "ratio {ratio:?}");
    // Every series the dashboard reads exists (the recorded rates once
    // Prometheus has two scrapes of their inputs in the window).
    let mut wanted: Vec<String> = dashboard_exprs()
        .iter()
        .flat_map(|e| metric_names(e))
        .collect();
    wanted.sort();
    wanted.dedup();
    let mut missing = wanted.clone();
    wait_for(&fleet, "every dashboard series in Prometheus", 120, || {
        let Some(body) = http_get(prom, "/api/v1/label/__name__/values") else {
            return false;
        };
        let names: serde_json::Value = serde_json::from_str(&body).unwrap_or_default();
        let names: Vec<&str> = names["data"]
            .as_array()
            .map(|a| a.iter().filter_map(|v| v.as_str()).collect())
            .unwrap_or_default();
        missing = wanted
            .iter()
            .filter(|n| !names.contains(&n.as_str()))
            .cloned()
            .collect();
        if !missing.is_empty() {
            eprintln!("not yet in Prometheus: {missing:?}");
        }
        missing.is_empty()
    });

    // A crashed actor (its process SIGKILLed, as the OOM killer would)
    // comes back through the restart policy, and training goes on.
    let actors = fleet.containers("actor");
    assert_eq!(actors.len(), 2, "{actors:?}");
    let victim = &actors[0];
    let pid = inspect(victim, "{{.State.Pid}}");
    run(Command::new("kill").args(["-KILL", &pid]));
    let before = query(prom, "safepicking_learner_iterations_total")[0];
    wait_for(&fleet, "the crashed actor restarted", 60, || {
        inspect(victim, "{{.RestartCount}} {{.State.Running}}") == "1 true"
    });
    // `docker kill` is a deliberate stop to the engine (no restart policy
    // applies); `up` brings the actor back.
    run(Command::new("docker").args(["kill", &actors[1]]));
    run(fleet
        .compose()
        .args(["up", "-d", "--no-recreate", "--scale", "actor=2"]));
    wait_for(&fleet, "the killed actor started again", 60, || {
        inspect(&actors[1], "{{.State.Running}}") == "true"
    });
    wait_for(
        &fleet,
        "training going on after the actors' deaths",
        120,
        || {
            query(prom, "safepicking_learner_iterations_total")
                .first()
                .is_some_and(|&v| v >= before + 20.0)
        },
    );

    // `down` (volumes kept) and `up`: the learner resumes from its checkpoint
    // (one every 20 iterations, and a last one at SIGTERM) and the replay
    // service from its own.
    let reached = query(prom, "safepicking_learner_iterations_total")[0];
    run(fleet.compose().args(["down", "-t", "30"]));
    run(fleet.compose().args(["up", "-d", "--scale", "actor=2"]));
    wait_for(&fleet, "the learner resumed from a checkpoint", 180, || {
        query(prom, "safepicking_learner_started_at_iteration")
            .first()
            .is_some_and(|&v| v >= 20.0 && v >= reached - 20.0)
    });
    let restored = query(prom, "safepicking_replay_size_items");
    assert!(
        restored.first().is_some_and(|&n| n >= 64.0),
        "replay restored {restored:?} transitions"
    );
    wait_for(&fleet, "training after the resume", 120, || {
        let started = query(prom, "safepicking_learner_started_at_iteration");
        let now = query(prom, "safepicking_learner_iterations_total");
        matches!((started.first(), now.first()), (Some(s), Some(n)) if n > s)
    });
    drop(fleet);
}
