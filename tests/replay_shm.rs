//! The iceoryx2 same-host path across processes: a writer process killed
//! with SIGKILL mid-stream, and a replay service process killed under a
//! writer, then restarted.

use std::process::{Command, Stdio};
use std::sync::atomic::Ordering::{self, Relaxed};
use std::sync::Arc;
use std::time::{Duration, Instant};

use replay::grpc::client::{BlockingClient, ClientConfig};
use replay::shm::{ShmConfig, ShmIngest, ShmWriter};
use replay::table::{InsertStep, Table, TableConfig};
use replay::{PackedObservation, ReplayError};

/// A service name no other test (or run) uses.
fn service(tag: &str) -> String {
    format!("safepicking/test-{tag}-{}", std::process::id())
}

/// The default shared-memory config on a [`service`] of its own.
fn shm_config(tag: &str) -> ShmConfig {
    ShmConfig {
        service: service(tag),
        ..ShmConfig::default()
    }
}

fn obs(tag: f32) -> PackedObservation {
    let mut o = testkit::full_observation(3);
    o.objects[8] = tag;
    PackedObservation::pack(&o)
}

fn episode(id: u64, len: u32) -> Vec<InsertStep> {
    InsertStep::episode(id, len, -0.1, 3, |t| obs(t as f32))
}

fn wait_until(what: &str, limit: Duration, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn limiter(
    samples_per_insert: f64,
    min_size_to_sample: u64,
    error_buffer: f64,
) -> replay::limiter::RateLimiterConfig {
    replay::limiter::RateLimiterConfig {
        samples_per_insert,
        min_size_to_sample,
        error_buffer,
    }
}

/// A table whose rate limiter never blocks.
fn no_limit_table() -> TableConfig {
    TableConfig {
        capacity: 50_000,
        limiter: limiter(16.0, 1, 1e15),
        ..TableConfig::default()
    }
}

#[test]
fn a_writer_killed_mid_stream_leaves_whole_transitions_and_is_cleaned_up() {
    let mut cfg = shm_config("kill-writer");
    cfg.cleanup_interval_s = 0.1;
    let table = Arc::new(Table::new(no_limit_table()).unwrap());
    let ingest = ShmIngest::start(table.clone(), cfg.clone()).unwrap();
    let stats = ingest.stats();
    let mut child = Command::new(env!("CARGO_BIN_EXE_safepicking"))
        .args([
            "bench",
            "replay-writer",
            "--id",
            "1",
            "--episodes",
            "1000000",
        ])
        .args(["--shm-service", &cfg.service])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    wait_until("the writer's first steps", Duration::from_secs(60), || {
        stats.stored.load(Relaxed) >= 203
    });
    wait_until("the writer to be seen", Duration::from_secs(10), || {
        stats.publishers.load(Relaxed) == 1
    });
    child.kill().unwrap(); // SIGKILL, mid-stream
    child.wait().unwrap();
    // The ingest goes on, and the dead writer's node is removed (by the
    // ingest, or by any other process that creates a node meanwhile).
    wait_until("dead-node cleanup", Duration::from_secs(10), || {
        stats.publishers.load(Relaxed) == 0
    });
    let before = stats.stored.load(Relaxed);
    assert_eq!(stats.rejected.load(Relaxed), 0);
    assert_eq!(table.info().size as u64, before);
    // Every stored transition is whole: a non-terminal one has its next observation.
    for s in table.sample(256, Duration::from_secs(1)).unwrap() {
        assert_eq!(s.observation.heights.len(), 4 * 128 * 128);
        assert!(s.next_observation.is_some() || s.action == 4);
    }
    // A new writer on the same service is served.
    let mut w = ShmWriter::connect(&cfg).unwrap();
    for s in episode(7, 4) {
        w.insert(&s).unwrap();
    }
    wait_until("the new writer's steps", Duration::from_secs(10), || {
        stats.stored.load(Relaxed) == before + 4
    });
    // A step the table refuses is counted, not stored.
    let mut bad = episode(8, 2).remove(0);
    bad.reward = f32::NAN;
    w.insert(&bad).unwrap();
    wait_until("the refusal", Duration::from_secs(10), || {
        stats.rejected.load(Relaxed) == 1
    });
    assert_eq!(stats.stored.load(Relaxed), before + 4);
    assert_eq!(table.info().rejected, 1);
    ingest.stop();
}

/// The replay service on `config`; `.values[0]` is its gRPC address.
fn serve(config: &std::path::Path) -> testkit::Serving {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_safepicking"));
    cmd.args(["replay", "serve", "--config", config.to_str().unwrap()])
        .stderr(Stdio::null());
    testkit::serve_announcing(
        cmd,
        &["replay listening on ", "shm ingest on iceoryx2 service"],
    )
}

/// A gRPC client of a service started by [`serve`].
fn client(server: &testkit::Serving) -> BlockingClient {
    let addr = format!("http://{}", server.values[0]);
    BlockingClient::connect(&addr, ClientConfig::default()).unwrap()
}

#[test]
fn a_killed_service_never_blocks_its_writer_and_a_restarted_one_is_found() {
    let dir = tempfile::tempdir().unwrap();
    let name = service("kill-service");
    let config = dir.path().join("replay.toml");
    std::fs::write(
        &config,
        format!(
            "listen = \"127.0.0.1:0\"\nmetrics_listen = \"\"\n[table.limiter]\nmin_size_to_sample = 1\n\
             samples_per_insert = 1.0\nerror_buffer = 1e12\n[shm]\nservice = \"{name}\"\ncleanup_interval_s = 0.1\n"
        ),
    )
    .unwrap();
    let cfg = ShmConfig {
        service: name,
        send_timeout_s: 1.0,
        ..ShmConfig::default()
    };
    let mut w = ShmWriter::connect(&cfg).unwrap();
    let server = serve(&config);
    for s in episode(1, 3) {
        w.insert(&s).unwrap();
    }
    let mut c = client(&server);
    wait_until("the first episode", Duration::from_secs(10), || {
        c.info().unwrap().size == 3
    });
    // SIGKILL: the subscriber dies with its queue. The writer fills the
    // dead queue, then fails within its timeout each time; it never hangs.
    drop(server);
    let t = Instant::now();
    let mut failed = false;
    for (e, steps) in (10..200).map(|e| (e, episode(e, 3))) {
        let one = Instant::now();
        match w.insert(&steps[0]) {
            Ok(()) => {}
            Err(ReplayError::ShmUndelivered(_)) => {
                assert!(one.elapsed() < Duration::from_secs(5), "episode {e}");
                failed = true;
                break;
            }
            Err(other) => panic!("{other}"),
        }
    }
    assert!(failed, "the writer never noticed the dead service");
    assert!(t.elapsed() < Duration::from_secs(15));
    // A restarted service is found; steps before it are not replayed into it.
    let server = serve(&config);
    for s in episode(100, 4) {
        w.insert(&s).unwrap();
    }
    let mut c = client(&server);
    wait_until(
        "the episode after the restart",
        Duration::from_secs(10),
        || c.info().unwrap().size == 4,
    );
}

/// While the rate limiter holds the ingest back, every writer gets its turn:
/// iceoryx2 hands out the first connected writer's steps first, which used
/// to starve a second writer completely (its sends timed out).
#[test]
fn a_rate_limited_ingest_serves_every_writer_in_turn() {
    let mut cfg = shm_config("fair");
    cfg.send_timeout_s = 10.0;
    let table = Arc::new(
        Table::new(TableConfig {
            capacity: 5000,
            sample_batch: 16,
            limiter: limiter(16.0, 32, 320.0),
            ..TableConfig::default()
        })
        .unwrap(),
    );
    let ingest = ShmIngest::start(table.clone(), cfg.clone()).unwrap();
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    // Two writers as fast as they can, each counting the steps it delivered.
    let writers: Vec<_> = (0..2u64)
        .map(|w| {
            let (cfg, stop) = (cfg.clone(), stop.clone());
            std::thread::spawn(move || -> Result<u64, ReplayError> {
                let mut writer = ShmWriter::connect(&cfg)?;
                let mut sent = 0u64;
                for e in 0.. {
                    for s in episode(w * 1_000_000 + e, 5) {
                        if stop.load(Ordering::Relaxed) {
                            return Ok(sent);
                        }
                        writer.insert(&s)?;
                        sent += 1;
                    }
                }
                Ok(sent)
            })
        })
        .collect();
    // A slow learner: one batch of 16 every 50 ms admits 20 inserts a second.
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(8) {
        let _ = table.try_sample(16);
        std::thread::sleep(Duration::from_millis(50));
    }
    stop.store(true, Ordering::Relaxed);
    // Let blocked sends finish: the learner keeps sampling until they do.
    while !writers.iter().all(|w| w.is_finished()) {
        let _ = table.try_sample(16);
        std::thread::sleep(Duration::from_millis(5));
    }
    let sent: Vec<u64> = writers
        .into_iter()
        .map(|w| w.join().unwrap().expect("a writer's send failed"))
        .collect();
    let stored = ingest.stats().stored.load(Relaxed);
    ingest.stop();
    // 8 s at about 20 a second, plus what fits in the queues and the band.
    assert!(stored >= 120, "stored {stored}");
    for (w, n) in sent.iter().enumerate() {
        assert!(
            *n as f64 >= 0.3 * stored as f64,
            "writer {w} delivered {n} of {stored} stored steps ({sent:?})"
        );
    }
}
