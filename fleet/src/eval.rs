//! The evaluation actor: every `every` iterations, the greedy policy of the
//! newest parameters on unseen piles (seeds 9000 and up), giving the
//! learning curve (`RUN/eval.csv`).

use std::path::PathBuf;
use std::sync::Mutex;
use svc::telemetry::{Series, Snapshot};

use qnet::policy::select_action;
use qnet::QNet;
use rand::SeedableRng;
use sim::{EnvConfig, Environment, Finish, PickingEnv, PileSource, SimError};

/// The `[eval]` section of the experiment config.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    /// Iterations between evaluations (0: never).
    pub every: u64,
    /// Piles per evaluation, seeds `first_pile ..`: by default the
    /// validation piles from 8000 (EVALUATION.md chooses checkpoints on
    /// them; the test piles are 9000 and up). Must not overlap the actors'
    /// training piles.
    pub piles: u64,
    pub first_pile: u64,
    pub pile_dir: PathBuf,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            every: 1000,
            piles: 50,
            first_pile: 8000,
            pile_dir: PathBuf::from(".cache/val-piles"),
        }
    }
}

/// One point of the learning curve.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct EvalPoint {
    pub iteration: u64,
    pub episodes: usize,
    pub translation: f64,
    pub velocity: f64,
    pub target_out_rate: f64,
    pub failures: usize,
}

impl Snapshot for EvalPoint {
    /// The `safepicking_eval_*` series of this snapshot (the one list of their names).
    fn series(&self) -> Vec<Series> {
        vec![
            Series::gauge(
                "safepicking_eval_iteration",
                "Learner iteration (parameter version) of the latest evaluation.",
                self.iteration as f64,
            ),
            Series::gauge(
                "safepicking_eval_episodes",
                "Episodes in the latest evaluation.",
                self.episodes as f64,
            ),
            Series::gauge(
                "safepicking_eval_translation_meters",
                "Mean translation of the other objects, latest evaluation.",
                self.translation,
            ),
            Series::gauge(
                "safepicking_eval_velocity_meters_per_second",
                "Mean velocity of the other objects, latest evaluation.",
                self.velocity,
            ),
            Series::gauge(
                "safepicking_eval_target_out_ratio",
                "Share of episodes that took the target out, latest evaluation.",
                self.target_out_rate,
            ),
            Series::gauge(
                "safepicking_eval_failures",
                "Failed episodes in the latest evaluation.",
                self.failures as f64,
            ),
        ]
    }
}

/// One episode of the greedy policy `net` on pile `seed`: the action with
/// the highest Q among those with an IK solution each step; the episode ends
/// the usual way (lift, then home) when none has one. Deterministic per seed.
/// `net` is shared by the evaluation's threads.
pub fn greedy_episode(
    env: &mut PickingEnv,
    seed: u64,
    net: &Mutex<QNet>,
) -> Result<sim::EpisodeInfo, SimError> {
    let mut obs = env.reset(seed)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    loop {
        let q = net
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .q_values_one(&obs)
            .map_err(|e| SimError::Config(e.to_string()))?;
        let choice = select_action(&q, 0.0, &mut rng, |a| env.action_valid(a))?;
        let Some(c) = choice else {
            return env.finish(Finish::LiftThenHome);
        };
        let out = env.step(c.action())?;
        if out.done {
            return Ok(env.episode_info().expect("episode running"));
        }
        obs = out.observation;
    }
}

/// The greedy policy `net` (see [`greedy_episode`]) on the configured piles.
pub fn evaluate(
    cfg: &EvalConfig,
    objects: &str,
    env: &EnvConfig,
    net: QNet,
    iteration: u64,
) -> Result<EvalPoint, SimError> {
    let set = sim::objects::ObjectSetSpec::parse(objects)?.load()?;
    let cache = sim::pile::PileCache::new(&cfg.pile_dir, set, sim::pile::PileConfig::default())?;
    let seeds: Vec<u64> = (cfg.first_pile..cfg.first_pile + cfg.piles).collect();
    let net = Mutex::new(net);
    let env_cfg = EnvConfig {
        noise: None,
        ..env.clone()
    };
    let s = sim::eval::evaluate(
        "learned",
        &PileSource::Cache(cache),
        &env_cfg,
        &seeds,
        |env: &mut PickingEnv, seed| greedy_episode(env, seed, &net),
        &|| {},
    )?;
    Ok(EvalPoint {
        iteration,
        episodes: s.episodes,
        translation: s.translation.mean,
        velocity: s.velocity.mean,
        target_out_rate: s.target_out_rate,
        failures: s.failures.values().sum(),
    })
}
