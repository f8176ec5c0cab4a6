//! Fixtures that the test suites of several crates share (a dev-dependency
//! of the libraries; the binary's benchmarks use its workloads too).
//! Everything panics on failure, as tests want.

use std::io::{BufRead, BufReader};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

pub mod grpc;

use types::{Observation, EE_HISTORY, HEIGHTMAP_SIZE, MAX_OBJECTS, POSE_DIM};

/// An observation of the SafePicking shapes with 7 classes: heights `h`
/// everywhere, a target mask with one pixel set, and one object (the
/// target, class 0) whose x position holds `tag`, so that tests can tell
/// observations apart after a round trip.
pub fn observation(h: f32, tag: f32) -> Observation {
    let n = HEIGHTMAP_SIZE * HEIGHTMAP_SIZE;
    let classes = 7;
    let mut heightmap = vec![h; 2 * n];
    heightmap[n..].iter_mut().for_each(|v| *v = 0.0);
    heightmap[n + 7] = 1.0;
    let row = 1 + classes + POSE_DIM;
    let mut objects = vec![0.0; MAX_OBJECTS * row];
    objects[0] = 1.0;
    objects[1] = 1.0;
    objects[1 + classes] = tag;
    let mut object_mask = vec![false; MAX_OBJECTS];
    object_mask[0] = true;
    Observation {
        heightmap: Arc::from(heightmap),
        objects,
        object_mask,
        ee_history: vec![0.0; EE_HISTORY * POSE_DIM],
        num_classes: classes,
        grasp_xy: [0.5, 0.0],
    }
}

/// The tag [`observation`] put in.
pub fn tag_of(o: &Observation) -> f32 {
    o.objects[1 + o.num_classes]
}

/// Full-size observations (the benchmarks' workload and the codecs' test data): a 128 x 128 float heightmap, a
/// 128 x 128 mask, 8 x 15 object values and 35 end-effector values. `k`
/// varies the heightmap so consecutive steps never share it (the worst case
/// for storage; real episodes share one heightmap).
pub fn full_observation(k: u64) -> Observation {
    let n = 128 * 128;
    let mut hm: Vec<f32> = (0..n)
        .map(|i| ((i as u64 * 2654435761 + k * 40503) % 1000) as f32 * 1e-4)
        .collect();
    hm.extend((0..n).map(|i| f32::from((i as u64 + k).is_multiple_of(7))));
    let mut objects = vec![0.0f32; 8 * 15];
    let mut mask = vec![false; 8];
    for r in 0..8 {
        objects[r * 15] = f32::from(r == 0);
        objects[r * 15 + 1 + r % 7] = 1.0;
        objects[r * 15 + 8] = 0.01 * (k % 13) as f32;
        mask[r] = true;
    }
    Observation {
        heightmap: Arc::from(hm),
        objects,
        object_mask: mask,
        ee_history: vec![0.01; 35],
        num_classes: 7,
        grasp_xy: [0.5, 0.0],
    }
}

/// A TCP port on 127.0.0.1 that was free a moment ago.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The body of `GET /metrics` from `addr` (`host:port`, or an `http://`
/// URL, with or without `/metrics`); panics unless it answers 200 within 5 s.
pub fn scrape(addr: &str) -> String {
    let addr = addr
        .trim_start_matches("http://")
        .trim_end_matches("/metrics");
    let (status, body) =
        svc::telemetry::get(&format!("http://{addr}/metrics"), Duration::from_secs(5)).unwrap();
    assert_eq!(status, 200, "{addr}/metrics: {body}");
    body
}

/// The value of one series of a Prometheus text (`name`, or `name{labels}`
/// exactly as the exporter writes the labels); None when absent.
pub fn metric(text: &str, series: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' '))
        .and_then(|v| v.trim().parse().ok())
}

/// Runs `promtool check metrics` (Prometheus's own parser and linter) on
/// `text`; panics with its complaints, or when promtool is missing (`make
/// deploy-tools` installs it).
pub fn promtool_check(text: &str) {
    use std::io::Write;
    let mut child = Command::new("promtool")
        .args(["check", "metrics"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("promtool is missing: `make deploy-tools` installs Debian's prometheus package");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(text.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "promtool check metrics: {}{}\n{text}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A child process that printed what it serves.
pub struct Announced {
    pub child: Child,
    /// The rest of its standard output.
    pub out: BufReader<ChildStdout>,
    /// For each prefix asked for, what followed it on its line.
    pub values: Vec<String>,
}

/// Spawns `cmd` with its standard output piped and reads lines until a
/// line starting with each of `prefixes` was seen; panics, with the lines
/// read, if it exits first.
pub fn spawn_announcing(mut cmd: Command, prefixes: &[&str]) -> Announced {
    let mut child = cmd.stdout(Stdio::piped()).spawn().unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut values: Vec<Option<String>> = vec![None; prefixes.len()];
    let mut seen = Vec::new();
    while values.iter().any(Option::is_none) {
        let mut line = String::new();
        if out.read_line(&mut line).unwrap() == 0 {
            let status = child.wait().unwrap();
            panic!("the process exited ({status}) before announcing {prefixes:?}: {seen:?}");
        }
        let line = line.trim().to_string();
        for (p, v) in prefixes.iter().zip(values.iter_mut()) {
            if let Some(rest) = line.strip_prefix(p) {
                *v = Some(rest.trim().to_string());
            }
        }
        seen.push(line);
    }
    Announced {
        child,
        out,
        values: values.into_iter().map(Option::unwrap).collect(),
    }
}

/// The replay table of the test suite's small training runs, as TOML:
/// `[{prefix}table]` and `[{prefix}table.limiter]` (prefix `"replay."` in a
/// training config, `""` in a replay service's own config).
pub fn tiny_table(prefix: &str) -> String {
    format!(
        "[{prefix}table]\ncapacity = 5000\nsample_batch = 16\n\
         [{prefix}table.limiter]\nsamples_per_insert = 16.0\nmin_size_to_sample = 64\nerror_buffer = 320.0\n"
    )
}

/// Asserts that `text` contains every one of `needles`; the panic names the
/// first one missing and shows `text`.
#[track_caller]
pub fn assert_contains(text: &str, needles: &[&str]) {
    if let Some(n) = needles.iter().find(|n| !text.contains(**n)) {
        panic!("{n:?} is not in:\n{text}");
    }
}

/// `exe serve --checkpoint CHECKPOINT --listen 127.0.0.1:0 --metrics-listen
/// METRICS` with standard error discarded: the policy server that the
/// binary's tests start (`exe` is their `CARGO_BIN_EXE_safepicking`;
/// `metrics` "" for no metrics endpoint).
pub fn policy_server(exe: &str, checkpoint: &std::path::Path, metrics: &str) -> Command {
    let mut cmd = Command::new(exe);
    cmd.arg("serve")
        .arg("--checkpoint")
        .arg(checkpoint)
        .args(["--listen", "127.0.0.1:0", "--metrics-listen", metrics])
        .stderr(Stdio::null());
    cmd
}

/// A server process started by [`serve_announcing`]; killed (and reaped)
/// when dropped.
pub struct Serving {
    pub child: Child,
    /// For each prefix asked for, what followed it on its line.
    pub values: Vec<String>,
}

impl Drop for Serving {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// [`spawn_announcing`], then a thread keeps reading the rest of the
/// process's standard output (so that it never blocks writing to it).
pub fn serve_announcing(cmd: Command, prefixes: &[&str]) -> Serving {
    let Announced {
        child,
        mut out,
        values,
    } = spawn_announcing(cmd, prefixes);
    std::thread::spawn(move || {
        let mut sink = String::new();
        while out.read_line(&mut sink).map(|n| n > 0).unwrap_or(false) {
            sink.clear();
        }
    });
    Serving { child, values }
}
