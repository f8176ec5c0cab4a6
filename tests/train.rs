//! The reduced training run: `safepicking train` with the replay service and
//! the learner in one process and one actor process, a tiny config, a few
//! hundred iterations; then a restart from the checkpoints.

use std::io::{BufRead, BufReader, Read};
use std::path::Path;
use std::process::{Child, ChildStderr, Command, Stdio};
use std::time::Duration;

fn config(dir: &Path, iterations: u64) -> std::path::PathBuf {
    config_with(dir, iterations, "")
}

/// The tiny config with `top` added at the top level.
fn config_with(dir: &Path, iterations: u64, top: &str) -> std::path::PathBuf {
    let p = dir.join("tiny.toml");
    std::fs::write(
        &p,
        format!(
            r#"{top}
run_dir = "{run}"
actors = 1
params_listen = "127.0.0.1:0"
metrics_every_s = 1.0
metrics_listen = "127.0.0.1:0"

[replay]
listen = "127.0.0.1:0"
metrics_listen = "127.0.0.1:0"
{table}[replay.shm]
service = "safepicking/test-train-{pid}"

[learner]
model = "fusion-lite"
batch = 16
iterations = {iterations}
checkpoint_every = 100

[actor]
envs = 2
piles = 40
pile_dir = "{piles}"

[eval]
every = 100
piles = 3
pile_dir = "{eval_piles}"
"#,
            run = dir.join("run").display(),
            piles = dir.join("piles").display(),
            eval_piles = dir.join("eval-piles").display(),
            pid = std::process::id(),
            table = testkit::tiny_table("replay."),
        ),
    )
    .unwrap();
    p
}

/// `safepicking train --config cfg ARGS` with standard error piped (the
/// progress lines the tests react to, returned) and standard output as given.
fn spawn_train(
    cfg: &Path,
    args: &[&str],
    stdout: Stdio,
) -> (Child, std::io::Lines<BufReader<ChildStderr>>) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_safepicking"))
        .args(["train", "--config", cfg.to_str().unwrap()])
        .args(args)
        .stdout(stdout)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let err = BufReader::new(child.stderr.take().unwrap()).lines();
    (child, err)
}

/// The pid announced by a line `"{prefix}PID)"`.
fn announced_pid(line: &str, prefix: &str) -> Option<i32> {
    line.strip_prefix(prefix)
        .map(|rest| rest.trim_end_matches(')').parse().unwrap())
}

/// The iteration of a learner progress line (`it N ...`).
fn iteration(line: &str) -> Option<u64> {
    let it = line.strip_prefix("it ")?.split(' ').next()?;
    it.parse().ok()
}

fn sigkill(pid: i32) {
    // SAFETY: kill(2) on a pid this test read from the launcher's output.
    unsafe {
        libc::kill(pid, libc::SIGKILL);
    }
}

/// Runs `train`; scrapes every metrics endpoint it announces once the
/// learner is running. Returns (stdout, each endpoint's announcement and
/// scrape).
fn train(cfg: &Path, iterations: u64) -> (String, Vec<(String, String)>) {
    let iterations = iterations.to_string();
    let (mut child, err) = spawn_train(cfg, &["--iterations", &iterations], Stdio::piped());
    let mut urls = Vec::new();
    let mut scraped = Vec::new();
    let mut log = Vec::new();
    for line in err {
        let line = line.unwrap();
        if let Some((what, u)) = line.split_once(" metrics on ") {
            urls.push((what.to_string(), u.trim().to_string()));
        }
        // Every process's endpoint, once the learner is training.
        if scraped.is_empty() && iteration(&line).is_some_and(|i| i > 0) && urls.len() >= 3 {
            for (what, u) in &urls {
                scraped.push((what.clone(), testkit::scrape(u)));
            }
        }
        log.push(line);
    }
    let out = finish(&mut child, &log);
    (out, scraped)
}

/// The rest of `child`'s standard output, once it exited successfully
/// (panics with `log`, its standard error, otherwise).
fn finish(child: &mut std::process::Child, log: &[String]) -> String {
    let mut out = String::new();
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    let status = child.wait().unwrap();
    assert!(
        status.success(),
        "train failed ({status}):\n{}",
        log.join("\n")
    );
    out
}

fn column(rows: &[fleet::runlog::MetricsRow], name: &str) -> Vec<f64> {
    rows.iter()
        .map(|r| serde_json::to_value(r).unwrap()[name].as_f64().unwrap())
        .collect()
}

#[test]
fn a_learner_and_an_actor_process_train_and_resume() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), 200);
    let (out, metrics) = train(&cfg, 200);
    testkit::assert_contains(&out, &["it 200 "]);
    testkit::assert_contains(&out, &["| v200 |"]);
    // Each endpoint's text passes Prometheus's own linter and carries its
    // families (the replay service runs in the launcher's process, behind
    // its own endpoint).
    let mut seen = Vec::new();
    for (what, text) in &metrics {
        testkit::promtool_check(text);
        let (family, present) = match what.as_str() {
            "replay" => ("safepicking_replay_", "safepicking_replay_inserts_total"),
            "learner" => (
                "safepicking_learner_",
                "safepicking_fleet_actor_restarts_total",
            ),
            w if w.starts_with("actor") => {
                ("safepicking_actor_", "safepicking_actor_env_steps_total")
            }
            w => panic!("unexpected endpoint {w}"),
        };
        assert!(
            text.contains(family) && text.contains(present),
            "{what}:\n{text}"
        );
        for other in [
            "safepicking_replay_",
            "safepicking_learner_",
            "safepicking_actor_",
        ] {
            assert!(
                other == family || !text.contains(other),
                "{what} serves {other}:\n{text}"
            );
        }
        seen.push(family);
    }
    seen.sort();
    assert_eq!(
        seen,
        [
            "safepicking_actor_",
            "safepicking_learner_",
            "safepicking_replay_"
        ],
        "{metrics:?}"
    );
    let run = dir.path().join("run");
    assert!(run.join("config.toml").is_file());
    assert!(run.join("checkpoints/ckpt-0000000200/DONE").is_file());
    assert!(run.join("checkpoints/ckpt-0000000100/DONE").is_file());
    let rows = fleet::read_metrics(&run).unwrap();
    let it = column(&rows, "iteration");
    assert!(it.windows(2).all(|w| w[1] >= w[0]), "{it:?}");
    assert_eq!(*it.last().unwrap(), 200.0);
    // Versions step every 100 iterations and reach the actor.
    let version = column(&rows, "version");
    assert!(
        version.iter().all(|v| [0.0, 100.0, 200.0].contains(v)),
        "{version:?}"
    );
    let acting = column(&rows, "min_actor_version");
    assert!(
        acting.contains(&100.0) || acting.contains(&200.0),
        "{acting:?}"
    );
    // The rate limiter held the ratio: never more samples than its band allows.
    let inserts = column(&rows, "replay_inserts");
    let ratio = column(&rows, "replay_ratio");
    for (n, r) in inserts.iter().zip(&ratio) {
        if *n > 0.0 {
            let samples = r * n;
            assert!(
                samples <= 16.0 * n + 320.0 + 16.0,
                "{samples} samples for {n} inserts"
            );
        }
    }
    // The curves are drawn.
    assert!(run.join("plot-loss.png").is_file() && run.join("plot-eval-translation.png").is_file());
    // The evaluation actor measured the greedy policy at versions 100 and 200.
    let eval = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    let iters: Vec<&str> = eval
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap())
        .collect();
    assert!(iters.contains(&"100"), "{eval}");
    // The environment ran and the actor sent what it stepped.
    assert!(*column(&rows, "env_steps").last().unwrap() > 64.0);

    // A restart continues from the checkpoints where it stopped.
    let (out, _) = train(&cfg, 250);
    testkit::assert_contains(&out, &["it 250 "]);
    let rows = fleet::read_metrics(&run).unwrap();
    let started = column(&rows, "started_at");
    assert_eq!(*started.last().unwrap(), 200.0, "{started:?}");
    assert!(run.join("checkpoints/ckpt-0000000250/DONE").is_file());
    // The replay table came back from its checkpoint: the second run's
    // first row already counts the first run's inserts.
    let inserts = column(&rows, "replay_inserts");
    let first_of_second = started.iter().position(|s| *s == 200.0).unwrap();
    let before = inserts[..first_of_second]
        .iter()
        .cloned()
        .fold(0.0, f64::max);
    assert!(inserts[first_of_second] >= before, "{inserts:?}");

    // A new run started from that run's last checkpoint goes on from its
    // iteration with an empty replay buffer.
    let from = run.join("checkpoints/ckpt-0000000250");
    let other = dir.path().join("other");
    let init = |run_dir: &Path, iterations: &str| {
        let (child, err) = spawn_train(
            &cfg,
            &[
                "--init-from",
                from.to_str().unwrap(),
                "--run-dir",
                run_dir.to_str().unwrap(),
                "--iterations",
                iterations,
            ],
            Stdio::piped(),
        );
        let log: Vec<String> = err.map(|l| l.unwrap()).collect();
        (child, log)
    };
    // Refused: nothing left to train, and a run directory with checkpoints.
    let refused = |run_dir: &Path, iterations: &str, want: &[&str]| {
        let (mut child, log) = init(run_dir, iterations);
        assert!(!child.wait().unwrap().success(), "{}", log.join("\n"));
        testkit::assert_contains(&log.join("\n"), want);
    };
    refused(&other, "250", &["iteration 250", "nothing to train"]);
    assert!(!other.join("checkpoints/ckpt-0000000250").exists());
    refused(&run, "300", &["already holds checkpoint", "resumes"]);
    let (mut child, log) = init(&other, "300");
    let out = finish(&mut child, &log);
    testkit::assert_contains(
        &log.join("\n"),
        &["(iteration 250) with an empty replay buffer"],
    );
    testkit::assert_contains(&out, &["it 300 "]);
    let rows = fleet::read_metrics(&other).unwrap();
    let started = column(&rows, "started_at");
    assert_eq!(*started.last().unwrap(), 250.0, "{started:?}");
    // Rows written before the learner first reported carry no iteration yet.
    assert!(
        started.iter().all(|s| [0.0, 250.0].contains(s)),
        "{started:?}"
    );
    assert!(other.join("checkpoints/ckpt-0000000300/DONE").is_file());
    let inserts = column(&rows, "replay_inserts");
    assert!(
        inserts[0] < before,
        "{inserts:?} (the first run had {before})"
    );
}

#[test]
fn the_documented_configs_parse_and_the_training_one_holds_the_defaults() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let cfg = fleet::TrainConfig::load(&root.join("config/train.toml")).unwrap();
    assert_eq!(cfg, fleet::TrainConfig::default().resolved());
    cfg.validate().unwrap();
    let demo = fleet::TrainConfig::load(&root.join("config/demo.toml")).unwrap();
    demo.validate().unwrap();
    // A bad value is refused at start with the field named.
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    let refused = |text: &str| {
        std::fs::write(&bad, text).unwrap();
        fleet::TrainConfig::load(&bad)
            .unwrap()
            .validate()
            .unwrap_err()
            .to_string()
    };
    let e = refused("[learner]\nbatch = 64\n");
    testkit::assert_contains(&e, &["learner.batch", "sample_batch"]);
    // The evaluation actor's piles (validation piles from 8000 by default)
    // may not be piles the actors train on.
    assert_eq!(cfg.eval.first_pile, 8000);
    let e = refused("[actor]\npiles = 8010\n");
    testkit::assert_contains(&e, &["overlap the actors' training piles 0..8010"]);
    std::fs::write(&bad, "[actor]\npiles = 8000\n").unwrap();
    fleet::TrainConfig::load(&bad).unwrap().validate().unwrap();
    std::fs::write(&bad, "[actor]\npiles = 8010\n[eval]\nfirst_pile = 9000\n").unwrap();
    fleet::TrainConfig::load(&bad).unwrap().validate().unwrap();
    // Every shipped policy (its `-seed1` twin too) has the config that
    // reproduces it, and every policy config is valid, evaluates on the
    // validation piles and names the arm-speed law its policy was trained
    // with: the old one for those shipped before the reference's became the
    // default, the default for the `-l2` ones.
    for entry in std::fs::read_dir(root.join("policies")).unwrap() {
        let name = entry.unwrap().file_name().to_string_lossy().into_owned();
        let base = name.strip_suffix("-seed1").unwrap_or(&name);
        let config = root.join(format!("config/policy-{base}.toml"));
        assert!(
            config.is_file(),
            "policies/{name} has no {}",
            config.display()
        );
    }
    let mut policies = 0;
    for entry in std::fs::read_dir(root.join("config")).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_stem().unwrap().to_string_lossy().into_owned();
        if !name.starts_with("policy-") {
            continue;
        }
        policies += 1;
        let c = fleet::TrainConfig::load(&path).unwrap();
        c.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(c.eval.first_pile, 8000, "{name}");
        let want = if name.ends_with("-l2") {
            sim::JointSpeedNorm::L2
        } else {
            sim::JointSpeedNorm::Max
        };
        assert_eq!(c.actor.env.joint_speed_norm, want, "{name}");
        let stiffness = if name.contains("-contact") {
            sim::SuctionStiffness::Contact
        } else {
            sim::SuctionStiffness::Rigid
        };
        assert_eq!(c.actor.env.suction_stiffness, stiffness, "{name}");
    }
    assert!(policies >= 17, "{policies} policy configs");
    let documented = fleet::TrainConfig::load(&root.join("config/train.toml")).unwrap();
    assert_eq!(
        documented.actor.env.joint_speed_norm,
        sim::JointSpeedNorm::L2
    );
    assert_eq!(
        documented.actor.env.suction_stiffness,
        sim::SuctionStiffness::Rigid
    );
}

#[test]
fn an_actor_killed_with_sigkill_is_restarted_and_training_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), 150);
    let (mut child, err) = spawn_train(&cfg, &[], Stdio::piped());
    let (mut first_pid, mut killed, mut restarted) = (None, false, false);
    let mut log = Vec::new();
    for line in err {
        let line = line.unwrap();
        if let Some(pid) = announced_pid(&line, "actor 0 started (pid ") {
            restarted |= killed;
            first_pid = first_pid.or(Some(pid));
        }
        // Once the learner is training, kill the actor mid-run.
        if !killed && iteration(&line).is_some_and(|i| i > 0) {
            if let Some(pid) = first_pid {
                sigkill(pid);
                killed = true;
            }
        }
        log.push(line);
    }
    let out = finish(&mut child, &log);
    assert!(killed && restarted, "{}", log.join("\n"));
    testkit::assert_contains(&out, &["it 150 ", "restarts 1"]);
    // The restarted actor counts from 0; the run's env_steps does not go back.
    let rows = fleet::read_metrics(&dir.path().join("run")).unwrap();
    let steps = column(&rows, "env_steps");
    assert!(steps.windows(2).all(|w| w[0] <= w[1]), "{steps:?}");
}

#[test]
fn a_launcher_killed_with_sigkill_takes_its_actors_along_and_resumes_from_checkpoints() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), 400);
    let (mut child, err) = spawn_train(&cfg, &[], Stdio::null());
    let mut actor_pid = None;
    for line in err {
        let line = line.unwrap();
        actor_pid = actor_pid.or(announced_pid(&line, "actor 0 started (pid "));
        // Past the first learner checkpoint (iteration 100): kill everything.
        if iteration(&line).is_some_and(|i| i >= 110) {
            child.kill().unwrap();
            break;
        }
    }
    child.wait().unwrap();
    let pid = actor_pid.expect("an actor started");
    // The orphaned actor exits (parent-death signal), within a few seconds.
    let t = std::time::Instant::now();
    while unsafe { libc::kill(pid, 0) } == 0 {
        assert!(
            t.elapsed() < Duration::from_secs(15),
            "actor {pid} outlived its launcher"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    // The next run resumes from the last learner checkpoint.
    let (out, _) = train(&cfg, 150);
    testkit::assert_contains(&out, &["it 150 "]);
    let rows = fleet::read_metrics(&dir.path().join("run")).unwrap();
    assert_eq!(*column(&rows, "started_at").last().unwrap(), 100.0);
    // The resumed launch counts its actors' steps on from the first's.
    let steps = column(&rows, "env_steps");
    assert!(steps.windows(2).all(|w| w[0] <= w[1]), "{steps:?}");
}

#[test]
fn a_replay_service_killed_with_sigkill_comes_back_from_its_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config_with(dir.path(), 250, "replay_process = true");
    // Checkpoint the replay table every second.
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("[replay]\n", "[replay]\ncheckpoint_every_s = 1\n");
    std::fs::write(&cfg, text).unwrap();
    let (mut child, err) = spawn_train(&cfg, &[], Stdio::piped());
    let (mut pid, mut killed, mut back) = (None, false, false);
    let mut log = Vec::new();
    for line in err {
        let line = line.unwrap();
        pid = pid.or(announced_pid(&line, "replay service started (pid "));
        back |= line.starts_with("replay service restarted");
        if !killed && iteration(&line).is_some_and(|i| i >= 120) {
            sigkill(pid.unwrap());
            killed = true;
        }
        log.push(line);
    }
    let out = finish(&mut child, &log);
    assert!(killed && back, "{}", log.join("\n"));
    testkit::assert_contains(&out, &["it 250 ", "replay restarts 1"]);
}

#[test]
fn replay_learner_and_actor_as_three_processes_over_grpc() {
    let dir = tempfile::tempdir().unwrap();
    // A fixed parameter port, so that a restarted learner is found again.
    let port = testkit::free_port();
    let cfg = config_with(dir.path(), 30, "transport = \"grpc\"");
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace(
            "params_listen = \"127.0.0.1:0\"",
            &format!("params_listen = \"127.0.0.1:{port}\""),
        )
        .replace("checkpoint_every = 100", "checkpoint_every = 10");
    std::fs::write(&cfg, text).unwrap();
    let replay_cfg = dir.path().join("replay.toml");
    std::fs::write(
        &replay_cfg,
        format!(
            "listen = \"127.0.0.1:0\"\nmetrics_listen = \"\"\n{}",
            testkit::tiny_table("")
        ),
    )
    .unwrap();
    let exe = env!("CARGO_BIN_EXE_safepicking");
    let first_line = |child: &mut std::process::Child, prefix: &str| -> String {
        let mut out = BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        loop {
            line.clear();
            assert!(
                out.read_line(&mut line).unwrap() > 0,
                "exited before {prefix:?}"
            );
            if let Some(rest) = line.trim().strip_prefix(prefix) {
                let rest = rest.to_string();
                std::thread::spawn(move || {
                    let mut sink = String::new();
                    while out.read_line(&mut sink).map(|n| n > 0).unwrap_or(false) {
                        sink.clear();
                    }
                });
                return rest;
            }
        }
    };
    let mut replay = Command::new(exe)
        .args(["replay", "serve", "--config", replay_cfg.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let replay_addr = format!("http://{}", first_line(&mut replay, "replay listening on "));
    let spawn_learner = || {
        Command::new(exe)
            .args([
                "learner",
                "--config",
                cfg.to_str().unwrap(),
                "--replay",
                &replay_addr,
            ])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    // The first learner is killed with SIGKILL after its checkpoint at 10.
    let mut learner = spawn_learner();
    let params = first_line(&mut learner, "parameters on ");
    // Its metrics endpoint is announced on standard error (drained here).
    let learner_err = BufReader::new(learner.stderr.take().unwrap());
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in learner_err.lines().map_while(Result::ok) {
            if let Some((_, u)) = line.split_once("learner metrics on ") {
                let _ = tx.send(u.trim().to_string());
            }
        }
    });
    let learner_metrics = rx
        .recv_timeout(Duration::from_secs(60))
        .expect("the learner announces its metrics endpoint");
    let mut actor = Command::new(exe)
        .args(["actor", "--config", cfg.to_str().unwrap(), "--id", "0"])
        .args(["--replay", &replay_addr, "--params", &params])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let ckpt10 = dir.path().join("run/checkpoints/ckpt-0000000010/DONE");
    let t = std::time::Instant::now();
    while !ckpt10.is_file() {
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "no checkpoint at 10"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // The learner process's own endpoint, past 10 iterations: Prometheus's
    // linter accepts it and it carries the learner's families only.
    let text = testkit::scrape(&learner_metrics);
    testkit::promtool_check(&text);
    assert!(
        text.contains("safepicking_learner_iterations_total")
            && text.contains("safepicking_learner_loss")
            && !text.contains("safepicking_replay_"),
        "{text}"
    );
    learner.kill().unwrap();
    learner.wait().unwrap();
    // A new learner resumes from the checkpoint and finishes; the actor
    // follows it on the same parameter address.
    let mut learner = spawn_learner();
    let _ = first_line(&mut learner, "parameters on ");
    let mut err = String::new();
    learner
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    let status = learner.wait().unwrap();
    let _ = actor.kill();
    let _ = replay.kill();
    let _ = actor.wait();
    let _ = replay.wait();
    assert!(status.success(), "{err}");
    testkit::assert_contains(
        &err,
        &["learner resumed", "learner stopped at iteration 30"],
    );
    assert!(dir
        .path()
        .join("run/checkpoints/ckpt-0000000030/DONE")
        .is_file());
}
