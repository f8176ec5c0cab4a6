//! The actor: K pile environments in one process acting epsilon-greedily
//! with its own copy of the policy at a known parameter version, sending
//! every step (with that version) to the replay service.
//!
//! ```no_run
//! # fn demo(cfg: actor::ActorConfig, writer: Box<dyn actor::ReplayWriter>) -> actor::Result<()> {
//! let stop = std::sync::atomic::AtomicBool::new(false);
//! let params = actor::Parameters::follow("http://127.0.0.1:50070".into());
//! actor::run(&cfg, writer, &params, &stop, |status| println!("{status:?}"))?;
//! # Ok(()) }
//! ```
//!
//! New parameters are taken between steps, never during one. When the
//! replay service is away, unsent steps are kept up to a bound (older whole
//! episodes are dropped first, and counted) and sending is retried with
//! backoff.

mod writer;

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use svc::telemetry::{Series, Snapshot};

use qnet::policy::{select_action, EpsilonSchedule};
use qnet::QNet;
use rand::SeedableRng;
use replay::table::InsertStep;
use replay::PackedObservation;
use sim::{EnvConfig, Environment, PickingEnv, PileSource};
use types::check;

pub use writer::{GrpcWriter, ReplayWriter, ShmReplayWriter};

/// Errors of the actor.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error("simulator: {0}")]
    Sim(#[from] sim::SimError),
    #[error("network: {0}")]
    Net(#[from] qnet::QnetError),
    #[error("replay: {0}")]
    Replay(#[from] replay::ReplayError),
    #[error("invalid configuration: {0}")]
    Config(String),
}

pub type Result<T, E = ActorError> = std::result::Result<T, E>;

/// Actor settings (the `[actor]` section of the experiment config).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActorConfig {
    /// Environments stepped by this process.
    pub envs: usize,
    /// Training piles: seeds `first_pile .. first_pile + piles` (kept below
    /// the evaluation seeds 9000 and up), cached in `pile_dir`.
    pub first_pile: u64,
    pub piles: u64,
    pub pile_dir: PathBuf,
    /// Object set (`ycb7` or a mesh directory).
    pub objects: String,
    pub epsilon: EpsilonConfig,
    /// Unsent steps kept while the replay service is away.
    pub max_buffered_steps: usize,
    /// Steps sent per insert call.
    pub send_batch: usize,
    /// Seed of this actor's random stream (episodes, exploration).
    pub seed: u64,
    pub env: EnvConfig,
}

/// Epsilon by learner iteration: `start` to `end` linearly over `steps`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EpsilonConfig {
    pub start: f64,
    pub end: f64,
    pub steps: u64,
}

impl Default for EpsilonConfig {
    fn default() -> Self {
        let d = EpsilonSchedule::default();
        Self {
            start: d.start,
            end: d.end,
            steps: d.steps,
        }
    }
}

impl ActorConfig {
    /// Checks the values; the message names the field.
    pub fn validate(&self) -> Result<()> {
        let named = |m: String| ActorError::Config(format!("actor.{m}"));
        check::at_least_one("envs", self.envs as u64).map_err(named)?;
        check::at_least_one("piles", self.piles).map_err(named)?;
        if self.first_pile + self.piles > 9000 {
            return Err(named(format!(
                "first_pile + piles = {} reaches the evaluation seeds (9000 and up)",
                self.first_pile + self.piles
            )));
        }
        let e = self.epsilon;
        if !(0.0..=1.0).contains(&e.start) || !(0.0..=1.0).contains(&e.end) {
            return Err(named(format!(
                "epsilon start {} and end {} must be in [0, 1]",
                e.start, e.end
            )));
        }
        if self.send_batch == 0 || self.max_buffered_steps < self.send_batch {
            return Err(named(
                "send_batch must be >= 1 and <= max_buffered_steps".into(),
            ));
        }
        self.env.validate().map_err(ActorError::Sim)
    }
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self {
            envs: 1,
            first_pile: 0,
            piles: 1000,
            pile_dir: PathBuf::from(".cache/train-piles"),
            objects: "ycb7".into(),
            epsilon: EpsilonConfig::default(),
            max_buffered_steps: 2000,
            send_batch: 8,
            seed: 0,
            env: EnvConfig::default(),
        }
    }
}

/// The newest parameters seen, shared between the follower and the actor loop.
#[derive(Clone, Default)]
pub struct Parameters {
    latest: Arc<Mutex<Option<params::Published>>>,
}

impl Parameters {
    /// Parameters that `follow` keeps up to date (with [`Parameters::set`])
    /// on a background thread named `name`.
    fn followed_by(name: &str, follow: impl FnOnce(Parameters) + Send + 'static) -> Self {
        let p = Parameters::default();
        let q = p.clone();
        std::thread::Builder::new()
            .name(name.into())
            .spawn(move || follow(q))
            .expect("spawning the parameter follower");
        p
    }

    /// Follows a parameter source on a background thread (reconnecting with backoff).
    pub fn follow(addr: String) -> Self {
        Self::followed_by("actor-params", move |p| {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .expect("tokio runtime");
            let cfg = params::FollowConfig::default();
            let _ = rt.block_on(params::follow(&addr, cfg, |v| {
                p.set(v);
                true
            }));
        })
    }

    /// Follows parameters over iceoryx2 shared memory (same host as the
    /// learner) on a background thread that polls every 5 ms.
    pub fn follow_shm(service: String) -> Self {
        Self::followed_by("actor-params-shm", move |p| {
            let sub = loop {
                match params::shm::ShmParamSubscriber::new(&service) {
                    Ok(s) => break s,
                    Err(e) => {
                        tracing::warn!(error = %e, "parameter subscription failed; retrying");
                        std::thread::sleep(Duration::from_secs(1));
                    }
                }
            };
            loop {
                match sub.latest() {
                    Ok(Some(v)) => p.set(v),
                    Ok(None) => {}
                    Err(e) => tracing::warn!(error = %e, "parameters over shared memory"),
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        })
    }

    /// Sets the newest parameters (in-process sources and tests).
    pub fn set(&self, p: params::Published) {
        *self.latest.lock().unwrap_or_else(|e| e.into_inner()) = Some(p);
    }

    fn newer_than(&self, version: Option<u64>) -> Option<params::Published> {
        let g = self.latest.lock().unwrap_or_else(|e| e.into_inner());
        g.as_ref().filter(|p| Some(p.version) != version).cloned()
    }

    /// The newest parameters seen, if any.
    pub fn latest(&self) -> Option<params::Published> {
        self.latest
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// The newest version seen, if any.
    pub fn latest_version(&self) -> Option<u64> {
        self.latest
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .as_ref()
            .map(|p| p.version)
    }
}

/// What the actor has done so far (reported through `on_status`).
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct ActorStatus {
    pub env_steps: u64,
    pub episodes: u64,
    /// Parameter version acted with (None before the first arrived).
    pub version: Option<u64>,
    /// When this actor started acting with `version` (seconds since the Unix epoch).
    pub version_since_unix_s: f64,
    /// Newest version published minus the version acted with.
    pub policy_lag: u64,
    pub epsilon: f64,
    pub steps_sent: u64,
    pub steps_refused: u64,
    pub steps_dropped: u64,
    pub buffered: usize,
    /// Mean over the last 100 episodes.
    pub mean_return: f64,
    pub mean_translation: f64,
    pub target_out_rate: f64,
    pub env_steps_per_s: f64,
}

impl Snapshot for ActorStatus {
    /// The `safepicking_actor_*` series of this snapshot (the one list of their names).
    fn series(&self) -> Vec<Series> {
        vec![
            Series::counter(
                "safepicking_actor_env_steps_total",
                "Environment steps.",
                self.env_steps,
            ),
            Series::counter(
                "safepicking_actor_episodes_total",
                "Episodes finished.",
                self.episodes,
            ),
            Series::gauge(
                "safepicking_actor_parameter_version",
                "Parameter version acted with (-1: none yet).",
                self.version.map_or(-1.0, |v| v as f64),
            ),
            Series::gauge(
                "safepicking_actor_policy_lag_versions",
                "Newest published version minus the version acted with.",
                self.policy_lag as f64,
            ),
            Series::gauge(
                "safepicking_actor_epsilon",
                "Exploration rate.",
                self.epsilon,
            ),
            Series::counter(
                "safepicking_actor_steps_sent_total",
                "Steps the replay service stored.",
                self.steps_sent,
            ),
            Series::counter(
                "safepicking_actor_steps_refused_total",
                "Steps the replay service refused.",
                self.steps_refused,
            ),
            Series::counter(
                "safepicking_actor_steps_dropped_total",
                "Steps dropped while the replay service was away.",
                self.steps_dropped,
            ),
            Series::gauge(
                "safepicking_actor_buffered_steps",
                "Steps waiting to be sent.",
                self.buffered as f64,
            ),
            Series::gauge(
                "safepicking_actor_episode_return",
                "Mean return of the last 100 episodes.",
                self.mean_return,
            ),
            Series::gauge(
                "safepicking_actor_episode_translation_meters",
                "Mean translation of the other objects, last 100 episodes.",
                self.mean_translation,
            ),
            Series::gauge(
                "safepicking_actor_target_out_ratio",
                "Share of the last 100 episodes with the target out.",
                self.target_out_rate,
            ),
            Series::gauge(
                "safepicking_actor_env_steps_per_second",
                "Environment steps per second since start.",
                self.env_steps_per_s,
            ),
        ]
    }
}

struct Slot {
    env: PickingEnv,
    episode: u64,
    t: u32,
    obs: Option<sim::Observation>,
    first: bool,
}

/// Runs until `stop` is set: acts, sends, and reports its status about
/// once a second. Waits for the first parameters before acting.
pub fn run(
    cfg: &ActorConfig,
    mut writer: Box<dyn ReplayWriter>,
    params: &Parameters,
    stop: &AtomicBool,
    mut on_status: impl FnMut(&ActorStatus),
) -> Result<ActorStatus> {
    cfg.validate()?;
    let set = sim::objects::ObjectSetSpec::parse(&cfg.objects)?.load()?;
    let cache =
        sim::pile::PileCache::new(&cfg.pile_dir, set.clone(), sim::pile::PileConfig::default())?;
    let mut slots: Vec<Slot> = (0..cfg.envs)
        .map(|_| {
            Ok(Slot {
                env: PickingEnv::new(PileSource::Cache(cache.clone()), cfg.env.clone())?,
                episode: 0,
                t: 0,
                obs: None,
                first: true,
            })
        })
        .collect::<Result<_>>()?;
    let num_classes = set.len();
    let schedule = EpsilonSchedule {
        start: cfg.epsilon.start,
        end: cfg.epsilon.end,
        steps: cfg.epsilon.steps,
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut net: Option<QNet> = None;
    let mut st = ActorStatus::default();
    let mut buffer: VecDeque<InsertStep> = VecDeque::new();
    // Episode ids must not repeat across processes or restarts (the table
    // refuses a step 0 for an id it holds): random high 32 bits per run.
    let mut next_episode = episode_id_base(cfg.seed);
    let mut pile_cursor = cfg.seed % cfg.piles;
    let mut recent: VecDeque<(f32, f32, bool)> = VecDeque::new();
    let mut reporter = Reporter::new();
    let send_waits =
        || svc::retry::exponential(Duration::from_millis(100), Duration::from_secs(5), None);
    let mut waits = send_waits();
    let mut retry_at = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        // New parameters between steps, never during one.
        if let Some(p) = params.newer_than(st.version) {
            match load(&mut net, &p.blob, num_classes) {
                Ok(()) => {
                    st.version = Some(p.version);
                    st.version_since_unix_s = unix_now();
                    tracing::info!(version = p.version, "actor acting with new parameters");
                }
                Err(e) => tracing::error!(error = %e, "parameters refused"),
            }
        }
        let Some(q_net) = net.as_ref() else {
            std::thread::sleep(Duration::from_millis(20));
            reporter.tick(&mut st, params, buffer.len(), &recent, &mut on_status);
            continue;
        };
        let version = st.version.unwrap_or(0);
        st.epsilon = schedule.at(version);
        for slot in slots.iter_mut() {
            if slot.obs.is_none() {
                let seed = cfg.first_pile + pile_cursor;
                pile_cursor = (pile_cursor + 1) % cfg.piles;
                match slot.env.reset(seed) {
                    Ok(o) => {
                        slot.obs = Some(o);
                        slot.t = 0;
                        slot.first = true;
                        slot.episode = next_episode;
                        next_episode += 1;
                    }
                    // A pile without an episode (no target, no reachable
                    // grasp, a motion that timed out): the next pile.
                    Err(e) if sim::eval::failure_reason(&e).is_some() => continue,
                    Err(e) => return Err(e.into()),
                }
            }
            let obs = slot.obs.take().expect("reset above");
            let q = q_net.q_values_one(&obs)?;
            let env = &slot.env;
            let choice = select_action(&q, st.epsilon, &mut rng, |a| env.action_valid(a))?;
            let Some(choice) = choice else {
                // No feasible action: the episode ends here without a step.
                continue;
            };
            let out = match slot.env.step(choice.action()) {
                Ok(o) => o,
                // A motion that timed out ends this episode, not the actor
                // (its steps so far are whole transitions).
                Err(e) if sim::eval::failure_reason(&e).is_some() => {
                    tracing::warn!(error = %e, "episode abandoned");
                    continue;
                }
                Err(e) => return Err(e.into()),
            };
            st.env_steps += 1;
            buffer.push_back(InsertStep {
                episode: slot.episode,
                step: slot.t,
                observation: slot.first.then(|| PackedObservation::pack(&obs)),
                action: choice.action() as u32,
                reward: out.reward,
                terminal: out.done,
                next_observation: (!out.done).then(|| PackedObservation::pack(&out.observation)),
                policy_version: version,
            });
            slot.first = false;
            slot.t += 1;
            if out.done {
                st.episodes += 1;
                if let Some(i) = slot.env.episode_info() {
                    recent.push_back((i.episode_return, i.translation, i.target_out));
                    if recent.len() > 100 {
                        recent.pop_front();
                    }
                }
            } else {
                slot.obs = Some(out.observation);
            }
        }
        // Send; keep what could not be sent, within the bound.
        if buffer.len() >= cfg.send_batch && Instant::now() >= retry_at {
            let n = buffer.len().min(cfg.send_batch.max(buffer.len()));
            let batch: Vec<InsertStep> = buffer.iter().take(n).cloned().collect();
            match writer.insert(&batch) {
                Ok(refused) => {
                    buffer.drain(..n);
                    st.steps_sent += (n - refused) as u64;
                    st.steps_refused += refused as u64;
                    waits = send_waits();
                }
                Err(e) => {
                    let wait = waits.next().unwrap_or(Duration::from_secs(5));
                    tracing::warn!(error = %e, retry_in = ?wait, "replay service unavailable");
                    retry_at = Instant::now() + wait;
                }
            }
        }
        while buffer.len() > cfg.max_buffered_steps {
            // Drop the oldest whole episode.
            let ep = buffer.front().map(|s| s.episode).expect("non-empty");
            while buffer.front().is_some_and(|s| s.episode == ep) {
                buffer.pop_front();
                st.steps_dropped += 1;
            }
        }
        reporter.tick(&mut st, params, buffer.len(), &recent, &mut on_status);
    }
    Ok(st)
}

/// Seconds since the Unix epoch (comparable across processes).
pub fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

fn episode_id_base(seed: u64) -> u64 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let mut x = seed ^ nanos ^ ((std::process::id() as u64) << 20);
    // splitmix64
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (x ^ (x >> 31)) & !0xFFFF_FFFF
}

fn load(net: &mut Option<QNet>, blob: &[u8], num_classes: usize) -> Result<()> {
    let info = qnet::blob::info(blob)?;
    if info.num_classes != num_classes {
        return Err(ActorError::Config(format!(
            "parameters for {} classes, the actor's object set has {num_classes}",
            info.num_classes
        )));
    }
    // Same network: load in place; another one: build it from the blob.
    let cfg = qnet::blob::config(blob)?;
    match net.as_mut() {
        Some(n) if n.config().kind == cfg.kind && n.config().action_set == cfg.action_set => {
            qnet::blob::load_into(n, blob)?;
        }
        _ => *net = Some(qnet::blob::build(blob, tch::Device::Cpu)?.0),
    }
    Ok(())
}

/// Produces the actor's status at most once a second.
struct Reporter {
    started: Instant,
    last: Instant,
}

impl Reporter {
    fn new() -> Self {
        let now = Instant::now();
        Self {
            started: now,
            last: now,
        }
    }

    /// Completes `st` and hands it to `on_status`, if a second has passed
    /// since the last time.
    fn tick(
        &mut self,
        st: &mut ActorStatus,
        params: &Parameters,
        buffered: usize,
        recent: &VecDeque<(f32, f32, bool)>,
        on_status: &mut impl FnMut(&ActorStatus),
    ) {
        let (started, last) = (&self.started, &mut self.last);
        if last.elapsed() < Duration::from_secs(1) {
            return;
        }
        *last = Instant::now();
        st.buffered = buffered;
        st.policy_lag = params
            .latest_version()
            .zip(st.version)
            .map_or(0, |(l, v)| l.saturating_sub(v));
        st.env_steps_per_s = st.env_steps as f64 / started.elapsed().as_secs_f64().max(1e-9);
        if !recent.is_empty() {
            let n = recent.len() as f64;
            st.mean_return = recent.iter().map(|r| r.0 as f64).sum::<f64>() / n;
            st.mean_translation = recent.iter().map(|r| r.1 as f64).sum::<f64>() / n;
            st.target_out_rate = recent.iter().filter(|r| r.2).count() as f64 / n;
        }
        on_status(st);
    }
}
