//! A fault-injection soak of a training fleet (`safepicking soak`): runs
//! `safepicking train` with the replay service as its own process, SIGKILLs
//! the replay service, an actor or the launcher (which holds the learner) at
//! random times, restarts the launcher when it was the one killed, and
//! counts what was lost against what was acknowledged.
//!
//! Counting uses a probe writer beside the actors: it inserts its own
//! episodes (about one step a second), keeps every acknowledged key, and
//! asks for a checkpoint every `probe_checkpoint_s`; every key acknowledged
//! before such a call returns is covered by a checkpoint (once the next key
//! shows that the same service process answered it). When a new key comes
//! from a new key incarnation (a restored service), it first looks its
//! earlier keys up with one priority update each (`updated` = still
//! stored): the covered keys of the last `window_s` before the last
//! covering checkpoint must all be there (older ones may have been evicted
//! by capacity), and the ones acknowledged after it are either there (a
//! later periodic checkpoint covered them) or lost since the last
//! checkpoint. Before each kill that stops the replay service the soak reads
//! its insert counter and compares it with the counter of the checkpoint
//! the next service restored (from its log line): what all writers lost
//! since the last checkpoint, but for the inserts of the milliseconds
//! between the read and the kill.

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

impl SoakConfig {
    /// Refuses values that cannot make a soak, with the field and why.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(FleetError::Config(format!("soak: {m}")));
        for (name, v) in [
            ("probe_per_s", self.probe_per_s),
            ("probe_checkpoint_s", self.probe_checkpoint_s),
            ("window_s", self.window_s),
            (
                "mean_fault_interval",
                self.mean_fault_interval.as_secs_f64(),
            ),
        ] {
            if !(v > 0.0 && v <= 86_400.0) {
                return bad(format!("{name} {v} must be positive and at most a day"));
            }
        }
        if !(self.weights.iter().all(|w| w.is_finite() && *w >= 0.0)
            && self.weights.iter().sum::<f64>() > 0.0)
        {
            return bad(format!(
                "weights {:?} must be >= 0 and not all 0",
                self.weights
            ));
        }
        Ok(())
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
    /// For faults that stop the replay service: its insert counter read
    /// just before the kill, the counter of the checkpoint the next service
    /// restored, and the difference (inserts of all writers lost, but for
    /// the few in the milliseconds between the read and the kill).
    pub replay_inserts_before: Option<u64>,
    pub replay_inserts_restored: Option<u64>,
    pub replay_inserts_lost: Option<u64>,
}

/// The probe's look at its keys after one restart of the service.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct RestartCheck {
    pub at_s: f64,
    /// The last fault before it (a launcher kill stops the replay service
    /// cleanly, with a final checkpoint: nothing may be lost then).
    pub after: Option<Victim>,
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
}

/// The soak's result (written to `RUN/soak.json`).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct SoakReport {
    pub seconds: f64,
    pub faults: Vec<Fault>,
    pub checks: Vec<RestartCheck>,
    pub probe_acked: u64,
    /// Probe keys acknowledged more than once (keys must never be reused).
    pub keys_reused: u64,
    pub probe_checkpoints: u64,
    pub probe_errors: u64,
    pub covered_checked: u64,
    pub covered_lost: u64,
    pub uncovered_kept: u64,
    pub uncovered_lost: u64,
    /// Probe steps lost at restarts after a launcher kill, whose replay
    /// service stops cleanly (must be 0).
    pub lost_after_clean_stops: u64,
    /// Inserts of all writers lost at restarts ([`Fault::replay_inserts_lost`] summed).
    pub inserts_lost: u64,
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
             probe: {} steps acknowledged ({} keys reused), {} checkpoints, {} errors; at {} service restarts: covered keys {} checked, {} lost; \
             after the last checkpoint {} kept, {} lost ({} after clean stops); all writers lost {} inserts since the last checkpoint",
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
            self.keys_reused,
            self.probe_checkpoints,
            self.probe_errors,
            self.checks.len(),
            self.covered_checked,
            self.covered_lost,
            self.uncovered_kept,
            self.uncovered_lost,
            self.lost_after_clean_stops,
            self.inserts_lost,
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
    /// The iteration the learner resumed at (from its checkpoint).
    resumed: Option<u64>,
    /// The insert counter of every checkpoint a replay service restored.
    restored_inserts: Vec<u64>,
    progress: String,
}

/// `line` without ANSI colour sequences (`ESC [ ... m`).
fn plain(line: &str) -> String {
    let mut out = String::with_capacity(line.len());
    let mut chars = line.chars();
    while let Some(c) = chars.next() {
        if c == '\x1b' {
            for d in chars.by_ref() {
                if d.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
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
                let line = plain(&line);
                let _ = writeln!(log, "[{name}] {line}");
                let mut s = seen.lock().unwrap_or_else(|e| e.into_inner());
                let pid = |rest: &str| {
                    rest.split_once("(pid ")
                        .and_then(|(_, p)| p.trim_end_matches(')').parse::<u32>().ok())
                };
                if line.contains("restored replay checkpoint") {
                    if let Some(n) = line
                        .split_once("inserts=")
                        .and_then(|(_, n)| n.split_whitespace().next()?.parse().ok())
                    {
                        s.restored_inserts.push(n);
                    }
                } else if line.contains("learner resumed") {
                    s.resumed = line
                        .split_once("iteration=")
                        .and_then(|(_, n)| n.split_whitespace().next()?.parse().ok());
                } else if line.starts_with("replay service started") {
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

/// The replay service's insert counter, if it answers now (the connection
/// is not kept: an idle one would hold the service's graceful stop).
fn replay_inserts(addr: &str) -> Option<u64> {
    let cfg = ClientConfig {
        max_retries: 0,
        ..ClientConfig::default()
    };
    BlockingClient::connect(addr, cfg)
        .ok()?
        .info()
        .ok()
        .map(|i| i.inserts)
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
    /// Acks before this index were looked up at an earlier restart.
    checked: usize,
    checkpoints: u64,
    errors: u64,
    checks: Vec<RestartCheck>,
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

/// Looks up the probe's unchecked keys after a restart; `None` when
/// the service went away again meanwhile (nothing is marked checked).
fn check_keys(
    c: &mut BlockingClient,
    p: &mut Probe,
    now: f64,
    window_s: f64,
) -> Option<RestartCheck> {
    let mut r = RestartCheck {
        at_s: now,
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
    let mut last_checkpoint = Instant::now();
    // A checkpoint call that returned OK: (acks it covers, when, incarnation).
    let mut pending: Option<(usize, f64, u64)> = None;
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
        let s = step.map_or(0, |s| s + 1);
        if s == 0 {
            episode += 1;
        }
        let st = probe_step(&mut rng, episode, s, num_classes);
        match c.insert(&[st]) {
            Ok(acks) => match acks.first() {
                Some(Ok(key)) => {
                    let mut p = lock();
                    let incarnation = key >> KEY_INCARNATION_SHIFT;
                    let before = p.acks.last().map(|(k, _)| k >> KEY_INCARNATION_SHIFT);
                    if let Some((n, at, inc)) = pending.take() {
                        if inc == incarnation {
                            p.covered = p.covered.max(n);
                            p.covered_at = at;
                            p.checkpoints += 1;
                        }
                    }
                    if before.is_some_and(|b| b != incarnation) {
                        // A new service process (restored) or a reset:
                        // look the earlier keys up before going on.
                        match check_keys(c, &mut p, now(), cfg.window_s) {
                            Some(mut r) => {
                                r.incarnation_after = incarnation;
                                p.checks.push(r);
                            }
                            None => {
                                // Gone again; the check comes with the next key.
                                drop(p);
                                client = None;
                                step = None;
                                continue;
                            }
                        }
                    }
                    p.acks.push((*key, now()));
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
                continue;
            }
        }
        if last_checkpoint.elapsed().as_secs_f64() >= cfg.probe_checkpoint_s {
            last_checkpoint = Instant::now();
            let (n, at, incarnation) = {
                let p = lock();
                let inc = p.acks.last().map(|(k, _)| k >> KEY_INCARNATION_SHIFT);
                (p.acks.len(), now(), inc)
            };
            // The client retries a failed call once on a new connection, so
            // an OK may come from the next service process, which never held
            // these keys: the checkpoint counts once the next key shows the
            // same process (incarnation) answered.
            if let (Ok(_), Some(inc)) = (c.checkpoint(), incarnation) {
                pending = Some((n, at, inc));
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
    cfg.validate()?;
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
    // (fault index, restores seen before it) waiting for their restore.
    let mut pending_restores: Vec<(usize, usize)> = Vec::new();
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
            pending_restores.retain(|&(f, before)| {
                let Some(&restored) = s.restored_inserts.get(before) else {
                    return true;
                };
                let fault = &mut report.faults[f];
                fault.replay_inserts_restored = Some(restored);
                fault.replay_inserts_lost = fault
                    .replay_inserts_before
                    .map(|b| b.saturating_sub(restored));
                false
            });
        }
        {
            let p = probe.lock().unwrap_or_else(|e| e.into_inner());
            for c in &p.checks[reported_checks..] {
                on_event(&format!(
                    "{:7.1} s  service back: covered keys {} checked / {} lost, after the last checkpoint {} kept / {} lost",
                    c.at_s,
                    c.covered_checked,
                    c.covered_lost,
                    c.uncovered_kept,
                    c.uncovered_lost,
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
        // What the replay service holds just before it goes, and how many
        // restores came before (the next one is this fault's).
        let (inserts_before, restores_before) = if victim == Victim::Actor {
            (None, 0)
        } else {
            let n = seen
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .restored_inserts
                .len();
            (replay_inserts(&addr), n)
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
            replay_inserts_before: inserts_before,
            replay_inserts_restored: None,
            replay_inserts_lost: None,
        });
        if inserts_before.is_some() {
            pending_restores.push((report.faults.len() - 1, restores_before));
        }
        if victim == Victim::Launcher {
            let _ = launcher.wait();
            // Its replay service checkpoints and exits on its own (it dies
            // with its parent); the next one needs the port.
            let replay = seen.lock().unwrap_or_else(|e| e.into_inner()).replay_pid;
            let t = Instant::now();
            while replay.is_some_and(alive) && t.elapsed() < Duration::from_secs(120) {
                std::thread::sleep(Duration::from_millis(100));
            }
            {
                let mut s = seen.lock().unwrap_or_else(|e| e.into_inner());
                s.iteration = None;
                s.resumed = None;
            }
            launcher = relaunch(exe, config, &log, &seen, &mut report)?;
            // The learner resumes from its checkpoint: count what it redoes
            // (all of it when it starts afresh, without one).
            let t = Instant::now();
            loop {
                let s = seen.lock().unwrap_or_else(|e| e.into_inner());
                if let Some(it) = s.resumed.or(s.iteration.map(|_| 0)) {
                    report.iterations_redone += iteration.saturating_sub(it);
                    break;
                }
                drop(s);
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
    let mut keys: Vec<u64> = p.acks.iter().map(|(k, _)| *k).collect();
    keys.sort_unstable();
    keys.dedup();
    report.keys_reused = p.acks.len() as u64 - keys.len() as u64;
    report.probe_checkpoints = p.checkpoints;
    report.probe_errors = p.errors;
    for c in &mut report.checks {
        c.after = report
            .faults
            .iter()
            .rev()
            .find(|f| f.at_s <= c.at_s)
            .map(|f| f.victim);
    }
    report.inserts_lost = report
        .faults
        .iter()
        .filter_map(|f| f.replay_inserts_lost)
        .sum();
    for c in &report.checks {
        if c.after == Some(Victim::Launcher) {
            report.lost_after_clean_stops += c.uncovered_lost + c.covered_lost;
        }
        report.covered_checked += c.covered_checked;
        report.covered_lost += c.covered_lost;
        report.uncovered_kept += c.uncovered_kept;
        report.uncovered_lost += c.uncovered_lost;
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
