//! The training fleet on one machine (`safepicking train`): the replay
//! service and the learner in this process, N actor processes
//! (`safepicking actor`), a parameter source, a progress line, a run
//! directory (resolved config, checkpoints, metrics CSV).

pub mod compare;
pub mod eval;
pub mod perception;
pub mod plot;
pub mod runlog;
pub mod soak;

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use actor::{ActorConfig, ActorStatus};
use learner::worker::{LearnerConfig, LearnerStatus};
use replay::grpc::runner::ServeConfig;
use replay::shm::ShmConfig;
use svc::telemetry::Snapshot;

/// Errors of the launcher.
#[derive(Debug, thiserror::Error)]
pub enum FleetError {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    #[error("learner: {0}")]
    Learner(#[from] learner::LearnerError),
    #[error("replay: {0}")]
    Replay(#[from] replay::ReplayError),
    #[error("actor: {0}")]
    Actor(#[from] actor::ActorError),
    #[error("metrics: {0}")]
    Telemetry(#[from] svc::telemetry::Error),
    #[error("writing the resolved config: {0}")]
    ConfigOut(#[from] toml::ser::Error),
    /// The CSV error's message names its cause (an I/O error, a bad
    /// field), so it is not also given as the source (that printed it
    /// twice).
    #[error("{}: {error}", path.display())]
    Csv { path: PathBuf, error: csv::Error },
}

pub type Result<T, E = FleetError> = std::result::Result<T, E>;

/// Starts a thread named `name` running `f`.
fn spawn_named<T: Send + 'static>(
    name: &str,
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<std::thread::JoinHandle<T>> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(f)
        .map_err(io(format!("spawning the {name} thread")))
}

fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> FleetError {
    let what = what.into();
    move |source| FleetError::Io { what, source }
}

/// How actors send transitions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// iceoryx2 shared memory (actors on the replay service's host).
    Shm,
    /// gRPC (any host).
    Grpc,
}

/// Binds `listen` ("" for none) and serves the process's metrics there (see
/// `svc::telemetry::serve_at`), after `describe` named the families.
fn serve_metrics_at(
    listen: &str,
    what: &str,
    describe: impl FnOnce(),
    endpoint: svc::telemetry::Endpoint,
) -> Result<()> {
    if listen.is_empty() {
        return Ok(());
    }
    svc::telemetry::install()?;
    describe();
    Ok(svc::telemetry::serve_at(listen, what, endpoint)?)
}

/// The experiment config (`config/train.toml` documents every field).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Run directory: config.toml, checkpoints/, replay/, metrics.csv.
    pub run_dir: PathBuf,
    /// Actor processes.
    pub actors: usize,
    pub transport: Transport,
    /// The parameter source's address (actors and policy servers follow it).
    pub params_listen: String,
    /// Seconds between metrics CSV rows.
    pub metrics_every_s: f64,
    /// Run the replay service as its own process (restarted from its
    /// checkpoint when it dies) instead of inside the launcher.
    pub replay_process: bool,
    /// Prometheus metrics of the learner (and of the actors as the launcher
    /// sees them, labelled by actor) served by the launcher; "" = off.
    pub metrics_listen: String,
    /// Where each actor process serves its own metrics ("" = off; port 0 =
    /// any free port, printed at start).
    pub actor_metrics_listen: String,
    pub replay: ServeConfig,
    pub learner: LearnerConfig,
    pub actor: ActorConfig,
    pub eval: eval::EvalConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            run_dir: PathBuf::from("runs/default"),
            actors: 1,
            transport: Transport::Shm,
            params_listen: "127.0.0.1:50070".into(),
            metrics_every_s: 5.0,
            replay_process: false,
            metrics_listen: "127.0.0.1:9100".into(),
            actor_metrics_listen: "127.0.0.1:0".into(),
            replay: ServeConfig {
                shm: Some(ShmConfig::default()),
                ..ServeConfig::default()
            },
            learner: LearnerConfig::default(),
            actor: ActorConfig::default(),
            eval: eval::EvalConfig::default(),
        }
    }
}

impl TrainConfig {
    /// Reads a TOML file (every field optional).
    pub fn load(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).map_err(io(format!("reading {}", path.display())))?;
        let cfg: Self = toml::from_str(&text)
            .map_err(|e| FleetError::Config(format!("{}: {e}", path.display())))?;
        Ok(cfg.resolved())
    }

    /// Fills what follows from other fields: the shared-memory settings
    /// when actors use shared memory (defaults if `[replay.shm]` is absent),
    /// with the table's class count.
    pub fn resolved(mut self) -> Self {
        match self.transport {
            Transport::Shm => {
                let mut s = self.replay.shm.take().unwrap_or_default();
                s.num_classes = self.replay.table.num_classes;
                self.replay.shm = Some(s);
            }
            Transport::Grpc => self.replay.shm = None,
        }
        self
    }

    /// Checks everything once, at start; the message names the field.
    pub fn validate(&self) -> Result<()> {
        if self.actors == 0 {
            return Err(FleetError::Config("actors must be at least 1".into()));
        }
        if self.learner.num_classes != self.replay.table.num_classes {
            return Err(FleetError::Config(format!(
                "learner.num_classes {} and replay.table.num_classes {} differ",
                self.learner.num_classes, self.replay.table.num_classes
            )));
        }
        let actions = sim::actions::ActionSet::new(self.learner.action_set).len();
        if actions != self.replay.table.num_actions {
            return Err(FleetError::Config(format!(
                "replay.table.num_actions {} but the {} action set has {actions}",
                self.replay.table.num_actions, self.learner.action_set
            )));
        }
        if self.learner.action_set != self.actor.env.action_set {
            return Err(FleetError::Config(
                "learner.action_set and actor.env.action_set differ".into(),
            ));
        }
        if self.learner.batch != self.replay.table.sample_batch {
            return Err(FleetError::Config(format!(
                "learner.batch {} and replay.table.sample_batch {} differ",
                self.learner.batch, self.replay.table.sample_batch
            )));
        }
        let (e0, e1) = (
            self.eval.first_pile,
            self.eval.first_pile.saturating_add(self.eval.piles),
        );
        let (t0, t1) = (
            self.actor.first_pile,
            self.actor.first_pile.saturating_add(self.actor.piles),
        );
        if self.eval.every > 0 && e0 < t1 && t0 < e1 {
            return Err(FleetError::Config(format!(
                "eval piles {e0}..{e1} overlap the actors' training piles {t0}..{t1} \
                 (eval.first_pile: use validation piles from 8000 or test piles from 9000)"
            )));
        }
        self.replay.validate()?;
        self.learner.validate()?;
        self.actor.validate()?;
        Ok(())
    }
}

/// What the launcher shows and writes.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Progress {
    pub elapsed_s: f64,
    pub learner: LearnerStatus,
    /// Latest status of each actor (index = actor id).
    pub actors: Vec<Option<ActorStatus>>,
    /// Which start of each actor `actors` holds the status of.
    #[serde(skip)]
    pub status_incarnation: Vec<u64>,
    /// Environment steps of actor processes that have ended, and (on a
    /// resumed run) of the earlier launches, from the last metrics.csv row:
    /// [`Progress::env_steps`] never goes back when an actor restarts.
    pub retired_env_steps: u64,
    pub actor_restarts: u64,
    /// Replay service restarts (when it runs as its own process).
    pub replay_restarts: u64,
    pub replay_size: usize,
    pub replay_inserts: u64,
    pub replay_ratio: f64,
    /// The latest evaluation of the greedy policy, if any.
    pub eval: Option<eval::EvalPoint>,
}

impl Progress {
    /// Environment steps of the whole run: every actor process's, including
    /// those that ended and earlier launches of a resumed run.
    pub fn env_steps(&self) -> u64 {
        self.retired_env_steps
            + self
                .actors
                .iter()
                .flatten()
                .map(|a| a.env_steps)
                .sum::<u64>()
    }

    /// A status line from start `incarnation` of actor `id` (ignored when a
    /// later start of it has reported already).
    pub fn actor_status(&mut self, id: usize, incarnation: u64, s: ActorStatus) {
        if self.status_incarnation.len() < self.actors.len() {
            self.status_incarnation.resize(self.actors.len(), 0);
        }
        if incarnation >= self.status_incarnation[id] {
            self.status_incarnation[id] = incarnation;
            self.actors[id] = Some(s);
        }
    }

    /// Start `incarnation` of actor `id` ended after `last` (its last
    /// status, if any): its steps move to [`Progress::retired_env_steps`].
    pub fn actor_ended(&mut self, id: usize, incarnation: u64, last: Option<&ActorStatus>) {
        self.retired_env_steps += last.map_or(0, |s| s.env_steps);
        if self.status_incarnation.get(id) == Some(&incarnation) {
            self.actors[id] = None;
        }
    }

    /// Describes the families that [`Progress::record`] records.
    pub fn describe() {
        LearnerStatus::describe();
        eval::EvalPoint::describe();
        metrics::describe_counter!(
            "safepicking_fleet_actor_restarts_total",
            "Actor processes restarted."
        );
        metrics::describe_gauge!(
            "safepicking_fleet_actor_policy_lag_versions",
            "Policy lag by actor."
        );
    }

    /// Records the learner's status, the fleet's actor restarts and policy
    /// lags and the latest evaluation (the launcher's metrics endpoint).
    pub fn record(&self) {
        self.learner.record();
        metrics::counter!("safepicking_fleet_actor_restarts_total").absolute(self.actor_restarts);
        for (i, a) in self.actors.iter().enumerate() {
            if let Some(a) = a {
                metrics::gauge!("safepicking_fleet_actor_policy_lag_versions", "actor" => i.to_string())
                    .set(a.policy_lag as f64);
            }
        }
        if let Some(e) = &self.eval {
            e.record();
        }
    }

    pub fn env_steps_per_s(&self) -> f64 {
        self.actors
            .iter()
            .flatten()
            .map(|a| a.env_steps_per_s)
            .sum()
    }

    /// One line for the terminal.
    pub fn line(&self) -> String {
        let lag: Vec<String> = self
            .actors
            .iter()
            .map(|a| a.as_ref().map_or("-".into(), |a| a.policy_lag.to_string()))
            .collect();
        let ret: Vec<f64> = self
            .actors
            .iter()
            .flatten()
            .map(|a| a.mean_return)
            .collect();
        let mean_ret = if ret.is_empty() {
            0.0
        } else {
            ret.iter().sum::<f64>() / ret.len() as f64
        };
        let rr = if self.replay_restarts > 0 {
            format!(" | replay restarts {}", self.replay_restarts)
        } else {
            String::new()
        };
        let ev = self.eval.as_ref().map_or(String::new(), |e| {
            format!(
                " | eval@{}: translation {:.3} m, target out {:.0} %",
                e.iteration,
                e.translation,
                100.0 * e.target_out_rate
            )
        });
        format!(
            "it {} ({:.2} upd/s) | v{} | env {} steps ({:.1}/s) | replay {} (ratio {:.2}) | lag [{}] | return {:.3} | restarts {}{rr}{ev}",
            self.learner.iteration,
            self.learner.updates_per_s,
            self.learner.version,
            self.env_steps(),
            self.env_steps_per_s(),
            self.replay_size,
            self.replay_ratio,
            lag.join(","),
            mean_ret,
            self.actor_restarts,
        )
    }
}

struct ActorProc {
    child: Option<Child>,
    restarts: u64,
    next_start: Instant,
}

/// Runs the fleet until the learner reaches `learner.iterations` or `stop`
/// is set; then stops the actors, checkpoints the learner and the replay
/// table. `exe` is the `safepicking` binary (for the actor processes).
/// `on_progress` is called about once a second.
pub fn train(
    cfg: &TrainConfig,
    exe: &Path,
    stop: &AtomicBool,
    mut on_progress: impl FnMut(&Progress),
) -> Result<Progress> {
    cfg.validate()?;
    let run = &cfg.run_dir;
    std::fs::create_dir_all(run).map_err(io(format!("creating {}", run.display())))?;
    let mut cfg = cfg.clone().resolved();
    if cfg.replay.checkpoint_dir.is_empty() {
        cfg.replay.checkpoint_dir = run.join("replay").display().to_string();
    }
    let resolved = toml::to_string_pretty(&cfg)?;
    let config_path = run.join("config.toml");
    std::fs::write(&config_path, &resolved)
        .map_err(io(format!("writing {}", config_path.display())))?;

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(io("tokio runtime"))?;
    // The replay service: in this process, or as a child process that is
    // restarted (from its checkpoint) when it dies.
    let mut replay = if cfg.replay_process {
        ReplayHost::Process(ReplayChild::start(exe, run, &cfg.replay)?)
    } else {
        let listener = rt
            .block_on(tokio::net::TcpListener::bind(&cfg.replay.listen))
            .map_err(io(format!("binding {}", cfg.replay.listen)))?;
        let addr = format!(
            "http://{}",
            listener.local_addr().map_err(io("local address"))?
        );
        let metrics = if cfg.replay.metrics_listen.is_empty() {
            None
        } else {
            Some(
                rt.block_on(tokio::net::TcpListener::bind(&cfg.replay.metrics_listen))
                    .map_err(io(format!("binding {}", cfg.replay.metrics_listen)))?,
            )
        };
        if let Some(m) = metrics.as_ref().and_then(|m| m.local_addr().ok()) {
            eprintln!("replay metrics on http://{m}/metrics");
        }
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let task = rt.spawn(replay::grpc::runner::run(
            cfg.replay.clone(),
            listener,
            metrics,
            async {
                let _ = rx.await;
            },
            || {},
        ));
        ReplayHost::InProcess {
            addr,
            stop: tx,
            task,
        }
    };
    let replay_addr = replay.addr();
    eprintln!("replay service on {replay_addr}");
    let info_client = Arc::new(Mutex::new(None::<replay::grpc::client::BlockingClient>));

    // The parameter source.
    let source = params::ParamSource::new();
    let plistener = rt
        .block_on(tokio::net::TcpListener::bind(&cfg.params_listen))
        .map_err(io(format!("binding {}", cfg.params_listen)))?;
    let params_addr = format!(
        "http://{}",
        plistener.local_addr().map_err(io("local address"))?
    );
    eprintln!("parameters on {params_addr}");
    rt.spawn(source.clone().serve(plistener, std::future::pending()));

    // The learner, on its own thread.
    let progress = Arc::new(Mutex::new(Progress {
        actors: vec![None; cfg.actors],
        status_incarnation: vec![0; cfg.actors],
        retired_env_steps: runlog::last_env_steps(&run.join("metrics.csv")),
        ..Progress::default()
    }));
    let learner_stop = Arc::new(AtomicBool::new(false));
    let learner = {
        let (cfg2, addr, src, p, ls) = (
            cfg.clone(),
            replay_addr.clone(),
            source.clone(),
            progress.clone(),
            learner_stop.clone(),
        );
        spawn_named("learner", move || {
            // Same-host actors get parameters over shared memory too.
            let shm = match (&cfg2.transport, &cfg2.replay.shm) {
                (Transport::Shm, Some(s)) => Some(shm_param_thread(params_service(&s.service))),
                _ => None,
            };
            let sink = Sinks { grpc: src, shm };
            learner::worker::run(
                &cfg2.learner,
                &addr,
                replay::grpc::client::ClientConfig::default(),
                &cfg2.run_dir.join("checkpoints"),
                &sink,
                &ls,
                |s| p.lock().unwrap_or_else(|e| e.into_inner()).learner = s.clone(),
            )
        })?
    };

    // The evaluation actor: a thread that evaluates each `eval.every`-th version.
    let eval_thread = (cfg.eval.every > 0)
        .then(|| {
            let (cfg2, src, p, ls) = (
                cfg.clone(),
                source.clone(),
                progress.clone(),
                learner_stop.clone(),
            );
            spawn_named("eval", move || {
                eval_loop(&cfg2, &|| src.latest(), &ls, |point| {
                    p.lock().unwrap_or_else(|e| e.into_inner()).eval = Some(point)
                })
            })
        })
        .transpose()?;

    {
        let p = progress.clone();
        serve_metrics_at(
            &cfg.metrics_listen,
            "learner",
            Progress::describe,
            svc::telemetry::Endpoint::new(svc::telemetry::Scope::Process)
                .collect(move || p.lock().unwrap_or_else(|e| e.into_inner()).record()),
        )?;
    }

    // The actors, as processes (restarted when they die).
    let mut actors: Vec<ActorProc> = (0..cfg.actors)
        .map(|_| ActorProc {
            child: None,
            restarts: 0,
            next_start: Instant::now(),
        })
        .collect();
    let spawn_actor = |id: usize, incarnation: u64| -> std::io::Result<Child> {
        let mut child = Command::new(exe)
            .args(["actor", "--config"])
            .arg(&config_path)
            .args([
                "--id",
                &id.to_string(),
                "--replay",
                &replay_addr,
                "--params",
                &params_addr,
                "--die-with-parent",
            ])
            // The resolved config already holds every override; an address
            // meant for one deployed actor would clash between these.
            .env_remove("SAFEPICKING_ACTOR_METRICS_LISTEN")
            .stdout(Stdio::piped())
            .spawn()?;
        let out = child.stdout.take().expect("piped");
        let p = progress.clone();
        std::thread::spawn(move || {
            let mut last = None;
            for line in BufReader::new(out).lines() {
                let Ok(line) = line else { break };
                if let Some(j) = line.strip_prefix("status ") {
                    if let Ok(s) = serde_json::from_str::<ActorStatus>(j) {
                        p.lock().unwrap_or_else(|e| e.into_inner()).actor_status(
                            id,
                            incarnation,
                            s.clone(),
                        );
                        last = Some(s);
                    }
                }
            }
            // The process is gone (its stdout closed): keep its steps.
            p.lock()
                .unwrap_or_else(|e| e.into_inner())
                .actor_ended(id, incarnation, last.as_ref());
        });
        Ok(child)
    };

    let mut csv = runlog::CsvLog::append(&run.join("metrics.csv"))?;
    let started = Instant::now();
    let mut last_csv = Instant::now();
    let mut last_show = Instant::now();
    let result = loop {
        // Actors: start, and restart the ones that died.
        for (id, a) in actors.iter_mut().enumerate() {
            if let Some(c) = a.child.as_mut() {
                if let Ok(Some(status)) = c.try_wait() {
                    tracing::warn!(actor = id, %status, "actor died; restarting");
                    a.child = None;
                    a.restarts += 1;
                    a.next_start = Instant::now() + Duration::from_secs(1);
                }
            }
            if a.child.is_none() && Instant::now() >= a.next_start && !stop.load(Ordering::Relaxed)
            {
                match spawn_actor(id, a.restarts) {
                    Ok(c) => {
                        eprintln!("actor {id} started (pid {})", c.id());
                        a.child = Some(c);
                    }
                    Err(e) => {
                        tracing::error!(actor = id, error = %e, "cannot start actor");
                        a.next_start = Instant::now() + Duration::from_secs(5);
                    }
                }
            }
        }
        if let ReplayHost::Process(c) = &mut replay {
            if !stop.load(Ordering::Relaxed) {
                if let Err(e) = c.restart_if_dead(exe) {
                    tracing::error!(error = %e, "cannot restart the replay service");
                }
            }
        }
        if learner.is_finished() || stop.load(Ordering::Relaxed) {
            learner_stop.store(true, Ordering::Relaxed);
            break learner.join();
        }
        std::thread::sleep(Duration::from_millis(100));
        if last_show.elapsed() >= Duration::from_secs(1) {
            last_show = Instant::now();
            let mut g = info_client.lock().unwrap_or_else(|e| e.into_inner());
            if g.is_none() {
                *g = replay::grpc::client::BlockingClient::connect(
                    &replay_addr,
                    replay::grpc::client::ClientConfig {
                        max_retries: 0,
                        ..Default::default()
                    },
                )
                .ok();
            }
            let info = g.as_mut().and_then(|c| c.info().ok());
            let mut p = progress.lock().unwrap_or_else(|e| e.into_inner());
            p.elapsed_s = started.elapsed().as_secs_f64();
            p.actor_restarts = actors.iter().map(|a| a.restarts).sum();
            if let ReplayHost::Process(c) = &replay {
                p.replay_restarts = c.restarts;
            }
            if let Some(i) = info {
                p.replay_size = i.size as usize;
                p.replay_inserts = i.inserts;
                p.replay_ratio = i.ratio;
            }
            on_progress(&p);
            if last_csv.elapsed().as_secs_f64() >= cfg.metrics_every_s {
                last_csv = Instant::now();
                if let Err(e) = csv.write(&runlog::MetricsRow::of(&p)) {
                    tracing::error!(error = %e, "cannot log progress");
                }
            }
        }
    };
    // Stop: actors first (no more inserts), then the replay service (final checkpoint).
    for a in actors.iter_mut() {
        if let Some(mut c) = a.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
    let learner_result =
        result.map_err(|_| FleetError::Config("the learner thread panicked".into()))?;
    // An evaluation in progress finishes (its point is kept).
    if let Some(t) = eval_thread {
        let _ = t.join();
    }
    // Our own open connection would hold the replay service's graceful shutdown.
    info_client.lock().unwrap_or_else(|e| e.into_inner()).take();
    replay.stop(&rt);
    let mut p = progress.lock().unwrap_or_else(|e| e.into_inner()).clone();
    p.learner = learner_result?;
    p.elapsed_s = started.elapsed().as_secs_f64();
    if let Err(e) = csv.write(&runlog::MetricsRow::of(&p)) {
        tracing::error!(error = %e, "cannot log progress");
    }
    drop(csv);
    match plot::plot_run(run) {
        Ok(files) => tracing::info!(n = files.len(), "training-curve plots written"),
        Err(e) => tracing::warn!(error = %e, "training-curve plots"),
    }
    Ok(p)
}

/// The iceoryx2 service of a run's parameters.
pub fn params_service(replay_service: &str) -> String {
    format!("{replay_service}/params")
}

/// The learner's parameter sinks: gRPC (any host) and, for same-host
/// actors, shared memory.
struct Sinks {
    grpc: params::ParamSource,
    shm: Option<std::sync::mpsc::Sender<(u64, Vec<u8>)>>,
}

impl learner::worker::ParamSink for Sinks {
    fn publish(&self, version: u64, blob: Vec<u8>) {
        if let Some(s) = &self.shm {
            let _ = s.send((version, blob.clone()));
        }
        self.grpc.publish(version, blob);
    }
}

/// A thread owning the shared-memory parameter publisher (iceoryx2 handles
/// stay on their thread): it publishes what it is sent and, every 10 ms,
/// hands the latest version to subscribers that just joined, so a late
/// actor never waits for the next publication. Ends when the sender is dropped.
fn shm_param_thread(service: String) -> std::sync::mpsc::Sender<(u64, Vec<u8>)> {
    let (tx, rx) = std::sync::mpsc::channel::<(u64, Vec<u8>)>();
    std::thread::Builder::new()
        .name("params-shm".into())
        .spawn(move || {
            let publisher = match params::shm::ShmParamPublisher::new(&service, 1 << 20) {
                Ok(p) => p,
                Err(e) => {
                    tracing::error!(error = %e, "parameters over shared memory unavailable");
                    return;
                }
            };
            loop {
                match rx.recv_timeout(Duration::from_millis(10)) {
                    Ok((version, blob)) => {
                        if let Err(e) = publisher.publish(version, &blob) {
                            tracing::warn!(error = %e, version, "parameters over shared memory");
                        }
                    }
                    Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                        publisher.serve_late_joiners()
                    }
                    Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => return,
                }
            }
        })
        .expect("spawning the parameter publisher");
    tx
}

/// Where the replay service runs.
enum ReplayHost {
    InProcess {
        addr: String,
        stop: tokio::sync::oneshot::Sender<()>,
        task: tokio::task::JoinHandle<replay::Result<Option<PathBuf>>>,
    },
    Process(ReplayChild),
}

impl ReplayHost {
    fn addr(&self) -> String {
        match self {
            ReplayHost::InProcess { addr, .. } => addr.clone(),
            ReplayHost::Process(c) => c.addr.clone(),
        }
    }

    /// Stops the service; it writes its final checkpoint.
    fn stop(self, rt: &tokio::runtime::Runtime) {
        match self {
            ReplayHost::InProcess { stop, task, .. } => {
                let _ = stop.send(());
                match rt.block_on(task) {
                    Ok(Ok(Some(p))) => tracing::info!(path = %p.display(), "replay checkpoint"),
                    Ok(Ok(None)) => {}
                    Ok(Err(e)) => tracing::error!(error = %e, "replay service"),
                    Err(e) => tracing::error!(error = %e, "replay task"),
                }
            }
            ReplayHost::Process(mut c) => c.terminate(),
        }
    }
}

/// `safepicking replay serve` as a child process, on a fixed address so
/// that a restarted one is found again by the learner and the actors.
struct ReplayChild {
    child: Child,
    addr: String,
    config: PathBuf,
    restarts: u64,
}

impl ReplayChild {
    fn start(exe: &Path, run: &Path, cfg: &ServeConfig) -> Result<Self> {
        let config = run.join("replay.toml");
        let write = |c: &ServeConfig| -> Result<()> {
            let text = toml::to_string_pretty(c)?;
            std::fs::write(&config, text).map_err(io(format!("writing {}", config.display())))
        };
        write(cfg)?;
        let (child, addr) = Self::spawn(exe, &config)?;
        // Restarts must come back on the same port.
        write(&ServeConfig {
            listen: addr.trim_start_matches("http://").to_string(),
            ..cfg.clone()
        })?;
        Ok(Self {
            child,
            addr,
            config,
            restarts: 0,
        })
    }

    fn spawn(exe: &Path, config: &Path) -> Result<(Child, String)> {
        let mut child = Command::new(exe)
            .args(["replay", "serve", "--die-with-parent", "--config"])
            .arg(config)
            .stdout(Stdio::piped())
            .spawn()
            .map_err(io("starting the replay service"))?;
        eprintln!("replay service started (pid {})", child.id());
        let mut out = BufReader::new(child.stdout.take().expect("piped"));
        let mut line = String::new();
        let addr = loop {
            line.clear();
            let n = out
                .read_line(&mut line)
                .map_err(io("reading the replay service's output"))?;
            if n == 0 {
                let status = child.wait().map_err(io("waiting for the replay service"))?;
                return Err(FleetError::Config(format!(
                    "the replay service exited at start ({status}); see its log above"
                )));
            }
            if let Some(a) = line.trim().strip_prefix("replay listening on ") {
                break format!("http://{a}");
            }
            if let Some(m) = line.trim().strip_prefix("metrics on ") {
                eprintln!("replay metrics on {m}");
            }
        };
        std::thread::spawn(move || {
            let mut sink = String::new();
            while out.read_line(&mut sink).map(|n| n > 0).unwrap_or(false) {
                if let Some(m) = sink.trim().strip_prefix("metrics on ") {
                    eprintln!("replay metrics on {m}");
                }
                sink.clear();
            }
        });
        Ok((child, addr))
    }

    fn restart_if_dead(&mut self, exe: &Path) -> Result<()> {
        if let Ok(Some(status)) = self.child.try_wait() {
            tracing::warn!(%status, "the replay service died; restarting it from its checkpoint");
            let (child, addr) = Self::spawn(exe, &self.config)?;
            self.child = child;
            self.restarts += 1;
            eprintln!(
                "replay service restarted on {addr} (restart {})",
                self.restarts
            );
        }
        Ok(())
    }

    fn terminate(&mut self) {
        // SAFETY: sending a signal to our own child process.
        unsafe {
            libc::kill(self.child.id() as i32, libc::SIGTERM);
        }
        match self.child.wait() {
            Ok(s) if s.success() => {}
            Ok(s) => tracing::warn!(status = %s, "the replay service exited badly"),
            Err(e) => tracing::error!(error = %e, "waiting for the replay service"),
        }
    }
}

/// Evaluates every `eval.every`-th version that `latest` returns until
/// `stop`; appends each point to `RUN/eval.csv` and hands it to `on_point`.
/// Errors of one evaluation are logged and the loop goes on.
fn eval_loop(
    cfg: &TrainConfig,
    latest: &dyn Fn() -> Option<params::Published>,
    stop: &AtomicBool,
    mut on_point: impl FnMut(eval::EvalPoint),
) {
    let path = cfg.run_dir.join("eval.csv");
    if let Err(e) = std::fs::create_dir_all(&cfg.run_dir) {
        tracing::error!(path = %cfg.run_dir.display(), error = %e, "cannot make the run directory");
        return;
    }
    let mut log = match runlog::CsvLog::<eval::EvalPoint>::append(&path) {
        Ok(l) => l,
        Err(e) => {
            tracing::error!(error = %e, "cannot open the evaluation log");
            return;
        }
    };
    let mut done: Option<u64> = None;
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(200));
        let Some(p) = latest() else { continue };
        if !p.version.is_multiple_of(cfg.eval.every) || done == Some(p.version) {
            continue;
        }
        done = Some(p.version);
        let net = match qnet::blob::build(&p.blob, tch::Device::Cpu) {
            Ok((n, _)) => n,
            Err(e) => {
                tracing::error!(error = %e, "evaluation: parameters refused");
                continue;
            }
        };
        let t = Instant::now();
        match eval::evaluate(
            &cfg.eval,
            &cfg.actor.objects,
            &cfg.actor.env,
            net,
            p.version,
        ) {
            Ok(point) => {
                tracing::info!(
                    iteration = p.version,
                    episodes = point.episodes,
                    translation = point.translation,
                    target_out = point.target_out_rate,
                    secs = t.elapsed().as_secs_f64(),
                    "evaluation"
                );
                if let Err(e) = log.write(&point) {
                    tracing::error!(error = %e, "cannot log the evaluation");
                }
                on_point(point);
            }
            Err(e) => tracing::error!(error = %e, "evaluation failed"),
        }
    }
}

/// The evaluation actor as its own process (`safepicking evaluator`, for
/// deployments): follows the parameter source at `params_addr` over gRPC,
/// evaluates every `eval.every`-th version on the unseen piles, appends to
/// `RUN/eval.csv`, serves `safepicking_eval_*` on `metrics_listen` ("" for
/// none) and prints `eval {json}` lines. Blocks until `stop`.
pub fn evaluator_process(
    cfg: &TrainConfig,
    params_addr: &str,
    metrics_listen: &str,
    stop: &AtomicBool,
) -> Result<()> {
    if cfg.eval.every == 0 {
        return Err(FleetError::Config(
            "eval.every is 0: the evaluator has nothing to do".into(),
        ));
    }
    serve_metrics_at(
        metrics_listen,
        "evaluator",
        || {
            eval::EvalPoint::describe();
            metrics::describe_gauge!("safepicking_eval_up", "The evaluator is running.");
            metrics::gauge!("safepicking_eval_up").set(1.0);
        },
        svc::telemetry::Endpoint::new(svc::telemetry::Scope::Process),
    )?;
    // One libtorch thread: the evaluator shares cores with the fleet.
    tch::set_num_threads(1);
    let params = actor::Parameters::follow(params_addr.to_string());
    let out = std::io::stdout();
    eval_loop(cfg, &|| params.latest(), stop, |p| {
        let mut o = out.lock();
        let _ = writeln!(o, "eval {}", serde_json::to_string(&p).unwrap_or_default());
        let _ = o.flush();
        p.record();
    });
    Ok(())
}

/// The learner as its own process (`safepicking learner`, for deployments
/// where the replay service and the actors run elsewhere) with experiment
/// config `cfg`: serves the parameter source on `params_listen` (and
/// over iceoryx2 with the shm transport), learns from the replay service at
/// `replay_addr` until `stop` or `learner.iterations`, checkpoints into
/// `RUN/checkpoints`, serves `metrics_listen`, and prints `status {json}`
/// lines and `parameters on ADDR` at start.
pub fn learner_process(
    cfg: &TrainConfig,
    replay_addr: &str,
    stop: &AtomicBool,
) -> Result<LearnerStatus> {
    cfg.validate()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(io("tokio runtime"))?;
    let source = params::ParamSource::new();
    let plistener = rt
        .block_on(tokio::net::TcpListener::bind(&cfg.params_listen))
        .map_err(io(format!("binding {}", cfg.params_listen)))?;
    println!(
        "parameters on http://{}",
        plistener.local_addr().map_err(io("local address"))?
    );
    rt.spawn(source.clone().serve(plistener, std::future::pending()));
    let shm = match (&cfg.transport, &cfg.replay.shm) {
        (Transport::Shm, Some(s)) => Some(shm_param_thread(params_service(&s.service))),
        _ => None,
    };
    serve_metrics_at(
        &cfg.metrics_listen,
        "learner",
        LearnerStatus::describe,
        svc::telemetry::Endpoint::new(svc::telemetry::Scope::Process),
    )?;
    let sink = Sinks { grpc: source, shm };
    let out = std::io::stdout();
    let mut last = Instant::now() - Duration::from_secs(1);
    let st = learner::worker::run(
        &cfg.learner,
        replay_addr,
        replay::grpc::client::ClientConfig::default(),
        &cfg.run_dir.join("checkpoints"),
        &sink,
        stop,
        |s| {
            s.record();
            if last.elapsed() >= Duration::from_secs(1) {
                last = Instant::now();
                let mut o = out.lock();
                let _ = writeln!(o, "status {}", serde_json::to_string(s).unwrap_or_default());
                let _ = o.flush();
            }
        },
    )?;
    println!("status {}", serde_json::to_string(&st).unwrap_or_default());
    Ok(st)
}

/// The actor process (`safepicking actor`) with experiment config `cfg`:
/// sends over the configured transport, follows the parameter source, and
/// prints `status {json}` lines about once a second.
pub fn actor_process(
    cfg: &TrainConfig,
    id: u64,
    replay_addr: &str,
    params_addr: &str,
    stop: &AtomicBool,
) -> Result<()> {
    // One libtorch thread per actor: the cores are shared with the learner
    // and the other actors.
    tch::set_num_threads(1);
    let mut acfg = cfg.actor.clone();
    acfg.seed = acfg.seed.wrapping_add(id * 7919 + 1);
    let writer: Box<dyn actor::ReplayWriter> = match (cfg.transport, &cfg.replay.shm) {
        (Transport::Shm, Some(s)) => Box::new(actor::ShmReplayWriter::connect(&ShmConfig {
            num_classes: cfg.replay.table.num_classes,
            ..s.clone()
        })?),
        _ => Box::new(actor::GrpcWriter::new(
            replay_addr.to_string(),
            replay::grpc::client::ClientConfig::default(),
        )),
    };
    let params = match (cfg.transport, &cfg.replay.shm) {
        (Transport::Shm, Some(s)) => actor::Parameters::follow_shm(params_service(&s.service)),
        _ => actor::Parameters::follow(params_addr.to_string()),
    };
    serve_metrics_at(
        &cfg.actor_metrics_listen,
        &format!("actor {id}"),
        ActorStatus::describe,
        svc::telemetry::Endpoint::new(svc::telemetry::Scope::Process),
    )?;
    let out = std::io::stdout();
    actor::run(&acfg, writer, &params, stop, |s| {
        s.record();
        let mut o = out.lock();
        let _ = writeln!(o, "status {}", serde_json::to_string(s).unwrap_or_default());
        let _ = o.flush();
    })?;
    Ok(())
}

pub use runlog::read_metrics;
