//! The learner process loop: sample from the replay service, update, write
//! priorities back, publish parameters every `publish_every` iterations,
//! checkpoint every `checkpoint_every` and at the end; resumes from the
//! newest checkpoint. The replay service's rate limiter holds the replay
//! ratio (sampling waits while the actors are behind).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use svc::telemetry::{Series, Snapshot};

use qnet::{ModelKind, NetConfig};
use replay::grpc::client::{BlockingClient, ClientConfig};
use sim::actions::ActionSetKind;
use tch::Device;

use crate::dqn::{Batch, Dqn, DqnConfig, TargetPrecision, TransitionRef};
use crate::error::{LearnerError, Result};
use types::check;

/// The `[learner]` section of the experiment config.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    pub model: ModelKind,
    pub action_set: ActionSetKind,
    pub num_classes: usize,
    /// Transformer dropout while training.
    pub dropout: f64,
    pub batch: usize,
    /// Parameters are published every this many iterations (and at start).
    pub publish_every: u64,
    pub checkpoint_every: u64,
    pub keep_checkpoints: usize,
    /// Stop after this iteration (0: run until stopped).
    pub iterations: u64,
    /// Longest wait for one batch (the rate limiter or the service) before retrying.
    pub sample_timeout_s: f64,
    /// `cpu`, `cuda`, `cuda:N` or `auto`.
    pub device: String,
    /// Seeds libtorch before a fresh network is initialised (not on resume).
    pub seed: u64,
    /// Arithmetic of the target network's max: `fp32` (default) or `bf16`
    /// (AMX CPUs only; its agreement with fp32 is measured every
    /// `publish_every` iterations and reported).
    pub target_precision: TargetPrecision,
    pub dqn: DqnConfig,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            model: ModelKind::Fusion,
            action_set: ActionSetKind::Paper,
            num_classes: 7,
            dropout: 0.1,
            batch: 128,
            publish_every: 100,
            checkpoint_every: 1000,
            keep_checkpoints: 3,
            iterations: 0,
            sample_timeout_s: 10.0,
            device: "cpu".into(),
            seed: 0,
            target_precision: TargetPrecision::Fp32,
            dqn: DqnConfig::default(),
        }
    }
}

impl LearnerConfig {
    /// Checks the values; the message names the field.
    pub fn validate(&self) -> Result<()> {
        let named = |m: String| LearnerError::Config(format!("learner.{m}"));
        check::at_least_one("batch", self.batch as u64).map_err(named)?;
        check::at_least_one("publish_every", self.publish_every).map_err(named)?;
        check::at_least_one("checkpoint_every", self.checkpoint_every).map_err(named)?;
        check::positive("sample_timeout_s", self.sample_timeout_s).map_err(named)?;
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(named(format!("dropout {} must be in [0, 1)", self.dropout)));
        }
        self.dqn.validate()
    }

    pub fn net(&self) -> NetConfig {
        NetConfig {
            kind: self.model,
            action_set: self.action_set,
            num_classes: self.num_classes,
            dropout: self.dropout,
        }
    }
}

/// Progress, reported after every update and at the end.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct LearnerStatus {
    pub iteration: u64,
    /// Last published parameter version (= the iteration it was taken at).
    pub version: u64,
    /// When `version` was published (seconds since the Unix epoch).
    pub published_at_unix_s: f64,
    pub loss: f64,
    pub q_mean: f64,
    /// Mean new priority of the last batch (sqrt of the per-transition loss,
    /// a TD-error magnitude).
    pub priority_mean: f64,
    pub updates_per_s: f64,
    /// Iteration the run started (resumed) from.
    pub started_at: u64,
    /// Path of the last checkpoint written.
    pub checkpoint: Option<PathBuf>,
    /// With a bf16 target max: share of the last measured batch's next
    /// states whose greedy action agrees with fp32, and the largest error
    /// of their max (measured every `publish_every` iterations).
    pub bf16_greedy_agreement: Option<f64>,
    pub bf16_max_abs_error: Option<f64>,
}

impl Snapshot for LearnerStatus {
    /// The `safepicking_learner_*` series of this snapshot (the one list of their names).
    fn series(&self) -> Vec<Series> {
        let mut v = vec![
            Series::counter(
                "safepicking_learner_iterations_total",
                "Updates done.",
                self.iteration,
            ),
            Series::gauge(
                "safepicking_learner_parameter_version",
                "Last published parameter version.",
                self.version as f64,
            ),
            Series::gauge(
                "safepicking_learner_loss",
                "Loss of the last update.",
                self.loss,
            ),
            Series::gauge(
                "safepicking_learner_q_mean",
                "Mean Q of the taken actions, last batch.",
                self.q_mean,
            ),
            Series::gauge(
                "safepicking_learner_td_error_mean",
                "Mean new priority of the last batch (sqrt of the per-transition Huber loss of the TD error).",
                self.priority_mean,
            ),
            Series::gauge(
                "safepicking_learner_updates_per_second",
                "Updates per second since start.",
                self.updates_per_s,
            ),
            Series::gauge(
                "safepicking_learner_started_at_iteration",
                "Iteration this process started (resumed) from.",
                self.started_at as f64,
            ),
        ];
        if let (Some(a), Some(e)) = (self.bf16_greedy_agreement, self.bf16_max_abs_error) {
            v.push(Series::gauge(
                "safepicking_learner_bf16_greedy_agreement",
                "With target_precision bf16: share of next states of the last measured batch whose greedy action agrees with fp32.",
                a,
            ));
            v.push(Series::gauge(
                "safepicking_learner_bf16_max_abs_error",
                "With target_precision bf16: largest error of the target max against fp32, last measured batch.",
                e,
            ));
        }
        v
    }
}

fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Where the learner publishes parameters (the fleet's parameter source).
pub trait ParamSink {
    fn publish(&self, version: u64, blob: Vec<u8>);
}

impl ParamSink for params::ParamSource {
    fn publish(&self, version: u64, blob: Vec<u8>) {
        params::ParamSource::publish(self, version, blob);
    }
}

/// A new learner for a fresh run, initialised from `cfg.seed`: the same
/// seed gives the same network. Seeds libtorch's global generator, so it
/// is not for threads that draw from it concurrently.
pub fn fresh(cfg: &LearnerConfig, device: Device) -> Result<Dqn> {
    // i64::MAX keeps every u64 seed a valid libtorch seed.
    tch::manual_seed((cfg.seed % i64::MAX as u64) as i64);
    Dqn::new(cfg.net(), cfg.dqn, device)
}

/// Runs until `stop` is set or `cfg.iterations` is reached; checkpoints at
/// the end either way. `replay` is the replay service's address.
pub fn run(
    cfg: &LearnerConfig,
    replay: &str,
    client: ClientConfig,
    checkpoint_dir: &std::path::Path,
    sink: &dyn ParamSink,
    stop: &AtomicBool,
    mut on_status: impl FnMut(&LearnerStatus),
) -> Result<LearnerStatus> {
    cfg.validate()?;
    let device: Device = qnet::device::parse(&cfg.device)?;
    let mut dqn = match crate::checkpoint::latest(checkpoint_dir)? {
        Some(p) => {
            let d = crate::checkpoint::load(&p, device)?;
            if *d.online.config() != cfg.net() {
                return Err(LearnerError::Config(format!(
                    "checkpoint {} holds another network ({:?}) than the config ({:?})",
                    p.display(),
                    d.online.config(),
                    cfg.net()
                )));
            }
            tracing::info!(path = %p.display(), iteration = d.iteration, "learner resumed");
            d
        }
        None => fresh(cfg, device)?,
    };
    dqn.set_target_precision(cfg.target_precision)?;
    let mut st = LearnerStatus {
        iteration: dqn.iteration,
        version: dqn.iteration,
        started_at: dqn.iteration,
        ..LearnerStatus::default()
    };
    sink.publish(
        dqn.iteration,
        qnet::blob::encode(&dqn.online, dqn.iteration),
    );
    st.published_at_unix_s = unix_now();
    // Reported before the first batch, which waits for the replay buffer to
    // fill: a resumed run shows its iteration from the start.
    on_status(&st);
    let save = |dqn: &Dqn| crate::checkpoint::save(checkpoint_dir, dqn, cfg.keep_checkpoints);
    let mut c = BlockingClient::connect(replay, client)?;
    let timeout = Duration::from_secs_f64(cfg.sample_timeout_s);
    let num_actions = dqn.online.num_actions();
    let started = Instant::now();
    let mut done_here = 0u64;
    while !stop.load(Ordering::Relaxed) && (cfg.iterations == 0 || dqn.iteration < cfg.iterations) {
        let batch = match c.sample(cfg.batch as u32, timeout) {
            Ok(b) => b,
            Err(replay::ReplayError::Rpc { code, message }) => {
                // Waiting on the rate limiter (actors behind) or the service
                // restarting: try again, unless stopping.
                tracing::debug!(?code, %message, "no batch yet");
                if matches!(
                    code,
                    tonic::Code::DeadlineExceeded | tonic::Code::Unavailable
                ) {
                    continue;
                }
                return Err(replay::ReplayError::Rpc { code, message }.into());
            }
            Err(e) => return Err(e.into()),
        };
        let obs: Vec<sim::Observation> = batch.iter().map(|s| s.observation.unpack()).collect();
        let next: Vec<Option<sim::Observation>> = batch
            .iter()
            .map(|s| s.next_observation.as_ref().map(|o| o.unpack()))
            .collect();
        let ts: Vec<TransitionRef> = batch
            .iter()
            .enumerate()
            .map(|(i, s)| TransitionRef {
                obs: &obs[i],
                action: s.action as usize,
                reward: s.reward,
                next_obs: next[i].as_ref(),
                weight: s.weight,
            })
            .collect();
        let b = Batch::new(&ts, cfg.num_classes, num_actions, device)?;
        let stats = dqn.update(&b)?;
        let prios: Vec<(u64, f64)> = batch
            .iter()
            .zip(&stats.priorities)
            .map(|(s, p)| (s.key, *p as f64))
            .collect();
        match c.update_priorities(&prios) {
            Ok(out) if out.unknown > 0 => tracing::warn!(
                unknown = out.unknown,
                "priority updates for keys the replay service did not issue (it was restored or reset since the batch was sampled): skipped"
            ),
            Ok(_) => {}
            Err(e) => tracing::warn!(error = %e, "priority update failed"),
        }
        done_here += 1;
        st.iteration = dqn.iteration;
        st.loss = stats.loss;
        st.q_mean = stats.q_mean;
        st.priority_mean = stats.priorities.iter().map(|p| *p as f64).sum::<f64>()
            / stats.priorities.len().max(1) as f64;
        st.updates_per_s = done_here as f64 / started.elapsed().as_secs_f64().max(1e-9);
        if dqn.iteration.is_multiple_of(cfg.publish_every) {
            if let Some(a) = dqn.target_agreement(&b) {
                tracing::info!(
                    iteration = dqn.iteration,
                    greedy_agreement = a.greedy,
                    scan_agreement = a.scan_greedy,
                    max_abs_error = a.max_abs_error,
                    near_ties = a.near_ties,
                    "bf16 target max against fp32"
                );
                st.bf16_greedy_agreement = Some(a.greedy);
                st.bf16_max_abs_error = Some(a.max_abs_error);
            }
            sink.publish(
                dqn.iteration,
                qnet::blob::encode(&dqn.online, dqn.iteration),
            );
            st.published_at_unix_s = unix_now();
            st.version = dqn.iteration;
        }
        if dqn.iteration.is_multiple_of(cfg.checkpoint_every) {
            st.checkpoint = Some(save(&dqn)?);
        }
        on_status(&st);
    }
    if st
        .checkpoint
        .as_ref()
        .is_none_or(|p| !p.ends_with(format!("ckpt-{:010}", dqn.iteration)))
    {
        st.checkpoint = Some(save(&dqn)?);
    }
    on_status(&st);
    Ok(st)
}
