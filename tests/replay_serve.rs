//! `safepicking replay serve` as a process: token, metrics, SIGTERM
//! checkpoint, restore on restart, bad configuration.

use std::io::{BufReader, Read};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use replay::grpc::client::{BlockingClient, ClientConfig};
use replay::table::InsertStep;
use replay::PackedObservation;
use replay::ReplayError;

fn obs() -> PackedObservation {
    PackedObservation::pack(&testkit::observation(0.02, 0.0))
}

fn steps(episode: u64) -> Vec<InsertStep> {
    InsertStep::episode(episode, 3, -0.1, 1, |_| obs())
}

struct Proc {
    child: Child,
    grpc: String,
    metrics: String,
    out: BufReader<std::process::ChildStdout>,
}

fn spawn(config: &std::path::Path) -> Proc {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_safepicking"));
    cmd.args(["replay", "serve", "--config", config.to_str().unwrap()])
        .stderr(Stdio::null());
    let a = testkit::spawn_announcing(cmd, &["replay listening on ", "metrics on "]);
    Proc {
        child: a.child,
        grpc: format!("http://{}", a.values[0]),
        metrics: a.values[1].clone(),
        out: a.out,
    }
}

fn sigterm_and_wait(mut p: Proc) -> String {
    unsafe {
        libc::kill(p.child.id() as i32, libc::SIGTERM);
    }
    let status = p.child.wait().unwrap();
    assert!(status.success(), "exit {status:?}");
    let mut rest = String::new();
    p.out.read_to_string(&mut rest).unwrap();
    rest
}

#[test]
fn serve_with_token_metrics_and_checkpoint_on_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let token = dir.path().join("token");
    std::fs::write(&token, "s3cret\n").unwrap();
    let ckpt = dir.path().join("ckpt");
    let config = dir.path().join("replay.toml");
    std::fs::write(
        &config,
        format!(
            "listen = \"127.0.0.1:0\"\nmetrics_listen = \"127.0.0.1:0\"\ncheckpoint_dir = \"{}\"\ntoken_file = \"{}\"\n\
             [table]\ncapacity = 100\nsample_batch = 8\n[table.limiter]\nsamples_per_insert = 2.0\nmin_size_to_sample = 2\nerror_buffer = 16.0\n",
            ckpt.display(),
            token.display()
        ),
    )
    .unwrap();
    let p = spawn(&config);
    // Without the token: refused.
    let mut anon = BlockingClient::connect(&p.grpc, ClientConfig::default()).unwrap();
    match anon.info() {
        Err(ReplayError::Rpc {
            code: tonic::Code::Unauthenticated,
            ..
        }) => {}
        other => panic!("{other:?}"),
    }
    let cfg = ClientConfig {
        token: Some("s3cret".into()),
        ..ClientConfig::default()
    };
    let mut c = BlockingClient::connect(&p.grpc, cfg.clone()).unwrap();
    assert!(c.insert(&steps(1)).unwrap().iter().all(|r| r.is_ok()));
    assert_eq!(c.sample(4, Duration::from_secs(5)).unwrap().len(), 4);
    drop(anon);
    let m = testkit::scrape(&p.metrics);
    testkit::promtool_check(&m);
    testkit::assert_contains(&m, &["safepicking_replay_inserts_total 3"]);
    let ready = format!("{}/ready", p.metrics.trim_end_matches("/metrics"));
    let (code, _) = svc::telemetry::get(&ready, Duration::from_secs(5)).unwrap();
    assert_eq!(code, 200, "{ready}");
    // The client's open sample stream draws ahead (a few batches this small).
    let samples: u64 = m
        .lines()
        .find_map(|l| l.strip_prefix("safepicking_replay_samples_total "))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("{m}"));
    assert!(
        samples.is_multiple_of(4) && (4..=40).contains(&samples),
        "{m}"
    );
    drop(c);
    let rest = sigterm_and_wait(p);
    testkit::assert_contains(&rest, &["final checkpoint"]);

    // A restart restores the data and the counters.
    let p = spawn(&config);
    let mut c = BlockingClient::connect(&p.grpc, cfg.clone()).unwrap();
    let info = c.info().unwrap();
    assert_eq!((info.size, info.inserts, info.samples), (3, 3, samples));
    // A client that keeps its connection open cannot hold the shutdown up for long.
    let t = std::time::Instant::now();
    sigterm_and_wait(p);
    assert!(t.elapsed() < Duration::from_secs(15));
    drop(c);

    // The newest checkpoint is corrupt and a SIGKILLed writer left its
    // temporary directory: the service restores the older checkpoint, says
    // so, and the next checkpoint removes the leftover.
    let done = replay::checkpoint::list(&ckpt).unwrap();
    let (_, newest) = done.last().unwrap();
    let table = newest.join("table.bin");
    let mut bytes = std::fs::read(&table).unwrap();
    bytes[60] ^= 0xff;
    std::fs::write(&table, bytes).unwrap();
    let stale = ckpt.join(".tmp-ckpt-000000000009-4294967");
    std::fs::create_dir(&stale).unwrap();
    std::fs::write(stale.join("table.bin"), vec![0u8; 4096]).unwrap();
    let p = spawn(&config);
    let mut c = BlockingClient::connect(&p.grpc, cfg).unwrap();
    assert_eq!(
        c.info().unwrap().size,
        3,
        "restored from the older checkpoint"
    );
    drop(c);
    sigterm_and_wait(p);
    assert!(!stale.exists(), "the dead writer's temporary is removed");
    let numbers: Vec<u64> = replay::checkpoint::list(&ckpt)
        .unwrap()
        .iter()
        .map(|(n, _)| *n)
        .collect();
    assert!(
        numbers.windows(2).all(|w| w[0] < w[1]) && numbers.len() >= 2,
        "{numbers:?}"
    );
}

#[test]
fn a_bad_configuration_is_refused_at_start() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("bad.toml");
    std::fs::write(
        &config,
        "listen = \"127.0.0.1:0\"\n[table]\ncapasity = 10\n",
    )
    .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_safepicking"))
        .args(["replay", "serve", "--config", config.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    testkit::assert_contains(&err, &["capasity", "bad.toml"]);
    std::fs::write(&config, "[table.limiter]\nerror_buffer = 1.0\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_safepicking"))
        .args(["replay", "serve", "--config", config.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("deadlock"), "{err}");
    // Values that could never work are refused at start, by name, without a panic.
    for (body, name) in [
        ("sample_timeout_s = 1e300\n", "sample_timeout_s"),
        ("insert_timeout_s = -1.0\n", "insert_timeout_s"),
        ("shutdown_grace_s = nan\n", "shutdown_grace_s"),
        ("keep_checkpoints = 0\n", "keep_checkpoints"),
        ("[table]\nnum_actions = 0\n", "num_actions"),
        ("[table]\nnum_classes = 0\n", "num_classes"),
        ("[table]\nnum_classes = 300\n", "num_classes"),
    ] {
        std::fs::write(&config, format!("listen = \"127.0.0.1:0\"\n{body}")).unwrap();
        let out = Command::new(env!("CARGO_BIN_EXE_safepicking"))
            .args(["replay", "serve", "--config", config.to_str().unwrap()])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(name) && !err.contains("panicked"),
            "{body}: {err}"
        );
    }
}

#[test]
fn the_documented_config_holds_the_defaults() {
    use replay::grpc::runner::ServeConfig;
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/config/replay.toml");
    let cfg: ServeConfig = toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    assert_eq!(
        cfg,
        ServeConfig {
            shm: Some(replay::shm::ShmConfig::default()),
            ..ServeConfig::default()
        }
    );
}
