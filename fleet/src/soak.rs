//! A fault-injection soak of a training fleet (`safepicking soak`): runs
//! `safepicking train` with the replay service as its own process, SIGKILLs
//! the replay service, an actor or the launcher (which holds the learner) at
//! random times, restarts the launcher when it was the one killed, and
//! counts what was lost against what was acknowledged.
//!
//! Counting uses a probe writer beside the actors: it inserts its own
//! episodes (about one step a second), keeps every acknowledged key, and
//! asks for a checkpoint every `probe_checkpoint_s`; every key acknowledged
//! before such a call returns is covered by a checkpoint. After each
//! reconnection (the service came back) it looks its keys up with one
//! priority update each (`updated` = still stored): the covered keys of the
//! last `window_s` before the last covering checkpoint must all be there
//! (older ones may have been evicted by capacity), and the ones acknowledged
//! after it are either there (a later periodic checkpoint covered them) or
//! lost since the last checkpoint. It also reads the service's insert
//! counter every second, so that the loss of all writers since the last
//! checkpoint is known too (a lower bound: inserts in the last second before
//! a kill are not seen).

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use replay::grpc::client::{BlockingClient, ClientConfig};
use replay::table::{InsertStep, KEY_INCARNATION_SHIFT};

use crate::{io, FleetError, Result, TrainConfig, Transport};

/// Settings of a soak (the fleet's own come from its experiment config).
#[derive(Clone, Debug, serde::Serialize)]
pub struct SoakConfig {
    pub duration: Duration,
    /// Seeds the fault schedule.
    pub seed: u64,
    /// Mean time between faults (exponentially distributed).
    pub mean_fault_interval: Duration,
    /// Relative weights of the victims: replay service, an actor, the launcher.
    pub weights: [f64; 3],
    /// Probe steps a second.
    pub probe_per_s: f64,
    /// Seconds between the probe's checkpoint requests.
    pub probe_checkpoint_s: f64,
    /// Covered keys younger than this (before their checkpoint) are
    /// checked after each restart; capacity must hold this much data.
    pub window_s: f64,
}

impl Default for SoakConfig {
    fn default() -> Self {
        Self {
            duration: Duration::from_secs(20 * 60),
            seed: 0,
            mean_fault_interval: Duration::from_secs(60),
            weights: [2.0, 2.0, 1.0],
            probe_per_s: 1.0,
            probe_checkpoint_s: 20.0,
            window_s: 60.0,
        }
    }
}

/// What is killed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Victim {
    Replay,
    Actor,
    /// The launcher, with the learner thread (its actors and replay service
    /// stop with it; the replay service checkpoints as it goes).
    Launcher,
}

/// One injected fault.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Fault {
    pub at_s: f64,
    pub victim: Victim,
    pub pid: u32,
    /// Learner iteration last printed before the fault.
    pub iteration_before: u64,
}

/// The probe's look at its keys after one reconnection.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct RestartCheck {
    pub at_s: f64,
    /// Key incarnation before and after.
    pub incarnation_before: u64,
    pub incarnation_after: u64,
    /// Covered keys (acknowledged before a checkpoint call returned, in its
    /// last `window_s`) looked up, and how many were missing.
    pub covered_checked: u64,
    pub covered_lost: u64,
    /// Keys acknowledged after the last covering checkpoint: still stored
    /// (a periodic checkpoint took them), or lost.
    pub uncovered_kept: u64,
    pub uncovered_lost: u64,
    /// The service's insert counter last seen before and first seen after
    /// (the difference: inserts of every writer lost, at least).
    pub inserts_before: u64,
    pub inserts_after: u64,
}

/// The soak's result (written to `RUN/soak.json`).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct SoakReport {
    pub seconds: f64,
    pub faults: Vec<Fault>,
    pub checks: Vec<RestartCheck>,
    pub probe_acked: u64,
    pub probe_checkpoints: u64,
    pub probe_errors: u64,
    pub covered_checked: u64,
    pub covered_lost: u64,
    pub uncovered_kept: u64,
    pub uncovered_lost: u64,
    /// Inserts of all writers lost at restarts (sum of the lower bounds).
    pub inserts_lost_at_least: u64,
    /// Launcher starts (1 + restarts after a fault or an exit).
    pub launcher_starts: u64,
    /// Launcher exits that were not a fault of ours (with their status).
    pub launcher_exits: Vec<String>,
    pub first_iteration: u64,
    pub last_iteration: u64,
    /// Iterations the learner lost to launcher kills (it resumes from its
    /// last checkpoint).
    pub iterations_redone: u64,
    /// The last progress line of the launcher.
    pub last_progress: String,
}

impl SoakReport {
    /// A short human-readable summary.
    pub fn summary(&self) -> String {
        let count = |v: Victim| self.faults.iter().filter(|f| f.victim == v).count();
        format!(
            "soak: {:.0} s, {} faults (replay {}, actor {}, launcher {}), {} launcher starts, learner iterations {} -> {} ({} redone)\n\
             probe: {} steps acknowledged, {} checkpoints, {} errors; at {} reconnections: covered keys {} checked, {} lost; \
             after the last checkpoint {} kept, {} lost; all writers lost at least {} inserts",
            self.seconds,
            self.faults.len(),
            count(Victim::Replay),
            count(Victim::Actor),
            count(Victim::Launcher),
            self.launcher_starts,
            self.first_iteration,
            self.last_iteration,
            self.iterations_redone,
            self.probe_acked,
            self.probe_checkpoints,
            self.probe_errors,
            self.checks.len(),
            self.covered_checked,
            self.covered_lost,
            self.uncovered_kept,
            self.uncovered_lost,
            self.inserts_lost_at_least,
        )
    }
}

/// Checks that `cfg` is a fleet the soak can fault: its own replay process
/// on a fixed gRPC port, actors over gRPC.
pub fn check_fleet(cfg: &TrainConfig) -> Result<String> {
    let bad = |m: &str| Err(FleetError::Config(format!("soak: {m}")));
    if !cfg.replay_process {
        return bad("needs replay_process = true (the replay service is one of the victims)");
    }
    if cfg.transport != Transport::Grpc {
        return bad("needs transport = \"grpc\" (the probe writes over gRPC beside the actors)");
    }
    let port = cfg
        .replay
        .listen
        .rsplit_once(':')
        .and_then(|(_, p)| p.parse::<u16>().ok());
    if !matches!(port, Some(p) if p != 0) {
        return bad(
            "needs a fixed replay.listen port (the probe finds the restarted service there)",
        );
    }
    if cfg.replay.checkpoint_dir.is_empty() && cfg.run_dir.as_os_str().is_empty() {
        return bad("needs a run_dir or replay.checkpoint_dir");
    }
    Ok(format!("http://{}", cfg.replay.listen))
}

/// What the launcher's output told us.
#[derive(Default)]
struct Seen {
    replay_pid: Option<u32>,
    actor_pids: Vec<u32>,
    iteration: Option<u64>,
    progress: String,
}

/// Starts `exe train --config config` and follows its output.
fn launch(exe: &Path, config: &Path, log: &Path, seen: &Arc<Mutex<Seen>>) -> Result<Child> {
    let mut child = Command::new(exe)
        .args(["train", "--config"])
        .arg(config)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(io("starting safepicking train"))?;
    let out = child.stdout.take().expect("piped");
    let err = child.stderr.take().expect("piped");
    let open_log = || {
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
    };
    for (stream, name) in [
        (Box::new(out) as Box<dyn std::io::Read + Send>, "out"),
        (Box::new(err), "err"),
    ] {
        let seen = seen.clone();
        let mut log = open_log().map_err(io(format!("opening {}", log.display())))?;
        std::thread::spawn(move || {
            for line in BufReader::new(stream).lines() {
                let Ok(line) = line else { break };
                let _ = writeln!(log, "[{name}] {line}");
                let mut s = seen.lock().unwrap_or_else(|e| e.into_inner());
                let pid = |rest: &str| {
                    rest.split_once("(pid ")
                        .and_then(|(_, p)| p.trim_end_matches(')').parse::<u32>().ok())
                };
                if line.starts_with("replay service started") {
                    s.replay_pid = pid(&line);
                } else if line.starts_with("actor ") && line.contains(" started (pid ") {
                    if let Some(p) = pid(&line) {
                        s.actor_pids.push(p);
                    }
                } else if let Some(it) = line
                    .strip_prefix("it ")
                    .and_then(|l| l.split(' ').next())
                    .and_then(|n| n.parse::<u64>().ok())
                {
                    s.iteration = Some(it);
                    s.progress = line.clone();
                }
            }
        });
    }
    Ok(child)
}

fn alive(pid: u32) -> bool {
    // A zombie still has a /proc entry; its state is Z.
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| {
            s.rsplit_once(") ")
                .is_some_and(|(_, rest)| !rest.starts_with('Z'))
        })
        .unwrap_or(false)
}

fn kill(pid: u32, signal: i32) {
    // SAFETY: sending a signal to a process id; no memory is touched.
    unsafe {
        libc::kill(pid as i32, signal);
    }
}

/// The probe's state, shared with the main loop.
#[derive(Default)]
struct Probe {
    /// (key, seconds since start) of every acknowledged step.
    acks: Vec<(u64, f64)>,
    /// Acks before this index are covered; the time the covering call began.
    covered: usize,
    covered_at: f64,
    /// Acks before this index were looked up at an earlier reconnection.
    checked: usize,
    checkpoints: u64,
    errors: u64,
    checks: Vec<RestartCheck>,
    last_inserts: u64,
}

/// A probe step: a synthetic observation of the table's shape.
fn probe_step(
    rng: &mut rand_chacha::ChaCha8Rng,
    episode: u64,
    step: u32,
    num_classes: usize,
) -> InsertStep {
    let mut obs = || {
        replay::PackedObservation::pack(&qnet::batch::synthetic_observation(rng, 8, num_classes))
    };
    let first = (step == 0).then(&mut obs);
    InsertStep {
        episode,
        step,
        observation: first,
        action: 0,
        reward: 0.0,
        terminal: false,
        next_observation: Some(obs()),
        policy_version: 0,
    }
}

/// Looks up the probe's unchecked keys after a reconnection; `None` when
/// the service went away again meanwhile (nothing is marked checked).
fn check_keys(
    c: &mut BlockingClient,
    p: &mut Probe,
    now: f64,
    window_s: f64,
) -> Option<RestartCheck> {
    let mut r = RestartCheck {
        at_s: now,
        inserts_before: p.last_inserts,
        ..RestartCheck::default()
    };
    r.incarnation_before = p.acks.last().map_or(0, |(k, _)| k >> KEY_INCARNATION_SHIFT);
    let mut stored = |key: u64| -> Option<bool> {
        c.update_priorities(&[(key, 1.0)])
            .ok()
            .map(|o| o.updated == 1)
    };
    for i in p.checked..p.acks.len() {
        let (key, t) = p.acks[i];
        if i < p.covered {
            if t + window_s < p.covered_at {
                continue;
            }
            let there = stored(key)?;
            r.covered_checked += 1;
            r.covered_lost += u64::from(!there);
        } else {
            if stored(key)? {
                r.uncovered_kept += 1;
            } else {
                r.uncovered_lost += 1;
            }
        }
    }
    let i = c.info().ok()?;
    r.inserts_after = i.inserts;
    p.last_inserts = i.inserts;
    p.checked = p.acks.len();
    Some(r)
}

/// The probe writer, until `stop`.
fn probe_loop(
    addr: &str,
    cfg: &SoakConfig,
    num_classes: usize,
    started: Instant,
    probe: &Mutex<Probe>,
    stop: &AtomicBool,
) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5eed);
    let mut client: Option<BlockingClient> = None;
    // Probe episodes are numbered far from any actor's.
    let mut episode = (1u64 << 62) + cfg.seed * (1 << 32);
    let mut step: Option<u32> = None;
    let mut reconnected = false;
    let mut last_checkpoint = Instant::now();
    let mut last_info = Instant::now();
    let pause = Duration::from_secs_f64(1.0 / cfg.probe_per_s.max(0.01));
    while !stop.load(Ordering::Relaxed) {
        let now = || started.elapsed().as_secs_f64();
        let lock = || probe.lock().unwrap_or_else(|e| e.into_inner());
        let Some(c) = client.as_mut() else {
            client = BlockingClient::connect(
                addr,
                ClientConfig {
                    max_retries: 0,
                    ..ClientConfig::default()
                },
            )
            .ok();
            if client.is_none() {
                std::thread::sleep(Duration::from_millis(200));
            }
            continue;
        };
        if reconnected {
            // Only once the service answers: it restores before it listens.
            if c.info().is_err() {
                client = None;
                std::thread::sleep(Duration::from_millis(200));
                continue;
            }
            let mut p = lock();
            match check_keys(c, &mut p, now(), cfg.window_s) {
                Some(r) => {
                    p.checks.push(r);
                    reconnected = false;
                }
                None => {
                    drop(p);
                    client = None;
                    continue;
                }
            }
        }
        let s = step.map_or(0, |s| s + 1);
        if s == 0 {
            episode += 1;
        }
        let st = probe_step(&mut rng, episode, s, num_classes);
        match c.insert(&[st]) {
            Ok(acks) => match acks.first() {
                Some(Ok(key)) => {
                    let mut p = lock();
                    p.acks.push((*key, now()));
                    if let Some(c) = p.checks.last_mut().filter(|c| c.incarnation_after == 0) {
                        c.incarnation_after = key >> KEY_INCARNATION_SHIFT;
                    }
                    drop(p);
                    // Episodes of 20 steps (the table keeps open episodes cheaply).
                    step = (s < 19).then_some(s);
                }
                _ => {
                    lock().errors += 1;
                    step = None;
                }
            },
            Err(_) => {
                lock().errors += 1;
                step = None;
                client = None;
                reconnected = true;
                continue;
            }
        }
        if last_info.elapsed() >= Duration::from_secs(1) {
            last_info = Instant::now();
            if let Ok(i) = c.info() {
                lock().last_inserts = i.inserts;
            }
        }
        if last_checkpoint.elapsed().as_secs_f64() >= cfg.probe_checkpoint_s {
            last_checkpoint = Instant::now();
            let (n, at) = (lock().acks.len(), now());
            if c.checkpoint().is_ok() {
                let mut p = lock();
                p.covered = p.covered.max(n);
                p.covered_at = at;
                p.checkpoints += 1;
            }
        }
        std::thread::sleep(pause);
    }
}

/// Runs the soak on the fleet of experiment config `config` (see
/// [`check_fleet`]) with the `safepicking` binary `exe`, until the duration
/// passes or `stop` is set; then stops the fleet with SIGTERM and writes
/// `RUN/soak.json`. `on_event` gets a line for every fault and check.
pub fn soak(
    config: &Path,
    exe: &Path,
    cfg: &SoakConfig,
    stop: &AtomicBool,
    mut on_event: impl FnMut(&str),
) -> Result<SoakReport> {
    let train = TrainConfig::load(config)?.resolved();
    train.validate()?;
    let addr = check_fleet(&train)?;
    if !(cfg.probe_per_s > 0.0 && cfg.window_s > 0.0 && cfg.probe_checkpoint_s > 0.0) {
        return Err(FleetError::Config(
            "soak: probe rate, window and checkpoint interval must be positive".into(),
        ));
    }
    let run = train.run_dir.clone();
    std::fs::create_dir_all(&run).map_err(io(format!("creating {}", run.display())))?;
    let log = run.join("soak-launcher.log");
    let started = Instant::now();
    let seen = Arc::new(Mutex::new(Seen::default()));
    let probe = Arc::new(Mutex::new(Probe::default()));
    let probe_stop = Arc::new(AtomicBool::new(false));
    let mut report = SoakReport::default();

    let mut launcher = launch(exe, config, &log, &seen)?;
    report.launcher_starts = 1;
    let probe_thread = {
        let (addr, cfg, probe, ps) = (addr.clone(), cfg.clone(), probe.clone(), probe_stop.clone());
        let classes = train.replay.table.num_classes;
        std::thread::spawn(move || probe_loop(&addr, &cfg, classes, started, &probe, &ps))
    };

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed);
    let next_fault = |rng: &mut rand_chacha::ChaCha8Rng| {
        let u: f64 = rng.gen_range(1e-9..1.0);
        Duration::from_secs_f64(-u.ln() * cfg.mean_fault_interval.as_secs_f64())
    };
    let mut fault_at = started + next_fault(&mut rng);
    let mut reported_checks = 0;
    let total: f64 = cfg.weights.iter().sum();
    while started.elapsed() < cfg.duration && !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(100));
        {
            let mut s = seen.lock().unwrap_or_else(|e| e.into_inner());
            if let Some(it) = s.iteration {
                if report.first_iteration == 0 {
                    report.first_iteration = it;
                }
                report.last_iteration = report.last_iteration.max(it);
            }
            s.actor_pids.retain(|p| alive(*p));
        }
        {
            let p = probe.lock().unwrap_or_else(|e| e.into_inner());
            for c in &p.checks[reported_checks..] {
                on_event(&format!(
                    "{:7.1} s  reconnected: covered keys {} checked / {} lost, after the last checkpoint {} kept / {} lost, service inserts {} -> {}",
                    c.at_s,
                    c.covered_checked,
                    c.covered_lost,
                    c.uncovered_kept,
                    c.uncovered_lost,
                    c.inserts_before,
                    c.inserts_after
                ));
            }
            reported_checks = p.checks.len();
        }
        if let Ok(Some(status)) = launcher.try_wait() {
            let why = format!("{:.1} s: {status}", started.elapsed().as_secs_f64());
            on_event(&format!(
                "launcher exited by itself ({why}); starting it again"
            ));
            report.launcher_exits.push(why);
            launcher = relaunch(exe, config, &log, &seen, &mut report)?;
        }
        if Instant::now() < fault_at {
            continue;
        }
        fault_at = Instant::now() + next_fault(&mut rng);
        let mut pick = rng.gen_range(0.0..total);
        let mut victim = Victim::Launcher;
        for (v, w) in [Victim::Replay, Victim::Actor, Victim::Launcher]
            .into_iter()
            .zip(cfg.weights)
        {
            if pick < w {
                victim = v;
                break;
            }
            pick -= w;
        }
        let (pid, iteration) = {
            let s = seen.lock().unwrap_or_else(|e| e.into_inner());
            let pid = match victim {
                Victim::Replay => s.replay_pid.filter(|p| alive(*p)),
                Victim::Actor => (!s.actor_pids.is_empty())
                    .then(|| s.actor_pids[rng.gen_range(0..s.actor_pids.len())]),
                Victim::Launcher => Some(launcher.id()),
            };
            (pid, s.iteration.unwrap_or(0))
        };
        let Some(pid) = pid else {
            on_event(&format!("no {victim:?} process to kill now; skipped"));
            continue;
        };
        kill(pid, libc::SIGKILL);
        let at = started.elapsed().as_secs_f64();
        on_event(&format!(
            "{at:7.1} s  SIGKILL {victim:?} (pid {pid}) at learner iteration {iteration}"
        ));
        report.faults.push(Fault {
            at_s: at,
            victim,
            pid,
            iteration_before: iteration,
        });
        if victim == Victim::Launcher {
            let _ = launcher.wait();
            // Its replay service checkpoints and exits on its own (it dies
            // with its parent); the next one needs the port.
            let replay = seen.lock().unwrap_or_else(|e| e.into_inner()).replay_pid;
            let t = Instant::now();
            while replay.is_some_and(alive) && t.elapsed() < Duration::from_secs(120) {
                std::thread::sleep(Duration::from_millis(100));
            }
            seen.lock().unwrap_or_else(|e| e.into_inner()).iteration = None;
            launcher = relaunch(exe, config, &log, &seen, &mut report)?;
            // The learner resumes from its checkpoint: count what it redoes.
            let t = Instant::now();
            loop {
                if let Some(it) = seen.lock().unwrap_or_else(|e| e.into_inner()).iteration {
                    report.iterations_redone += iteration.saturating_sub(it);
                    break;
                }
                if t.elapsed() > Duration::from_secs(300) || stop.load(Ordering::Relaxed) {
                    break;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    }
    // A clean stop: the launcher checkpoints the learner and the replay table.
    on_event("stopping the fleet (SIGTERM)");
    kill(launcher.id(), libc::SIGTERM);
    let status = launcher.wait().map_err(io("waiting for the launcher"))?;
    if !status.success() {
        report.launcher_exits.push(format!("at the end: {status}"));
    }
    probe_stop.store(true, Ordering::Relaxed);
    let _ = probe_thread.join();
    let p = probe.lock().unwrap_or_else(|e| e.into_inner());
    report.seconds = started.elapsed().as_secs_f64();
    report.checks = p.checks.clone();
    report.probe_acked = p.acks.len() as u64;
    report.probe_checkpoints = p.checkpoints;
    report.probe_errors = p.errors;
    for c in &report.checks {
        report.covered_checked += c.covered_checked;
        report.covered_lost += c.covered_lost;
        report.uncovered_kept += c.uncovered_kept;
        report.uncovered_lost += c.uncovered_lost;
        report.inserts_lost_at_least += c.inserts_before.saturating_sub(c.inserts_after);
    }
    report.last_progress = seen
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .progress
        .clone();
    let path = run.join("soak.json");
    let json = serde_json::to_string_pretty(&(cfg, &report)).expect("json");
    std::fs::write(&path, json).map_err(io(format!("writing {}", path.display())))?;
    Ok(report)
}

fn relaunch(
    exe: &Path,
    config: &Path,
    log: &Path,
    seen: &Arc<Mutex<Seen>>,
    report: &mut SoakReport,
) -> Result<Child> {
    std::thread::sleep(Duration::from_millis(500));
    report.launcher_starts += 1;
    launch(exe, config, log, seen)
}
