//! The learner benchmark behind `safepicking bench learner`.

use std::time::Instant;

use qnet::batch::synthetic_observation;
use qnet::{ModelKind, NetConfig, QNet};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim::actions::ActionSetKind;
use tch::Device;

use crate::dqn::{Batch, Dqn, DqnConfig, TransitionRef};
use crate::error::Result;

/// Benchmark settings.
#[derive(Clone, Copy, Debug)]
pub struct LearnerBenchParams {
    pub model: ModelKind,
    pub actions: ActionSetKind,
    pub batch: usize,
    /// Timed updates (after one warm-up update).
    pub updates: usize,
    /// Timed action choices.
    pub acts: usize,
    /// Fraction of terminal transitions in the batch (they need no target
    /// evaluation). 0 gives the worst case, every next state evaluated.
    pub terminal_fraction: f64,
    pub device: Device,
}

/// Results; the JSON keys are the field names.
#[derive(Clone, Debug, serde::Serialize)]
pub struct LearnerBench {
    pub model: String,
    pub actions: String,
    pub batch: usize,
    pub terminal_fraction: f64,
    pub device: String,
    pub threads: i32,
    pub parameters: i64,
    /// Mean seconds per DQN update.
    pub update_s: f64,
    pub updates_per_s: f64,
    /// Mean seconds of the target network's max over all actions within an update.
    pub target_s: f64,
    /// Mean seconds to score every action of one observation.
    pub act_s: f64,
}

/// Runs the benchmark on synthetic observations (8 objects each).
pub fn run(p: LearnerBenchParams) -> Result<LearnerBench> {
    tch::manual_seed(0);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let net = NetConfig::new(p.model, p.actions);
    let mut dqn = Dqn::new(net, DqnConfig::default(), p.device)?;
    let n = dqn.online.num_actions();
    let obs: Vec<_> = (0..p.batch)
        .map(|_| synthetic_observation(&mut rng, 8, 7))
        .collect();
    let next: Vec<_> = (0..p.batch)
        .map(|_| synthetic_observation(&mut rng, 8, 7))
        .collect();
    let ts: Vec<TransitionRef> = (0..p.batch)
        .map(|i| TransitionRef {
            obs: &obs[i],
            action: rng.gen_range(0..n),
            reward: -rng.gen_range(0.0f32..0.3),
            next_obs: (!rng.gen_bool(p.terminal_fraction.clamp(0.0, 1.0))).then_some(&next[i]),
            weight: rng.gen_range(0.5f32..1.0),
        })
        .collect();
    let batch = Batch::new(&ts, 7, n, p.device)?;
    dqn.update(&batch)?; // warm-up
    let n = p.updates.max(1);
    let t = Instant::now();
    for _ in 0..n {
        dqn.update(&batch)?;
    }
    let total = t.elapsed().as_secs_f64();
    let t = Instant::now();
    for _ in 0..n {
        let _ = dqn.targets(&batch);
    }
    let target_s = t.elapsed().as_secs_f64();
    let updates = n as f64;
    let act_net: &QNet = &dqn.online;
    act_net.q_values_one(&obs[0])?; // warm-up
    let t = Instant::now();
    for i in 0..p.acts.max(1) {
        act_net.q_values_one(&obs[i % obs.len()])?;
    }
    let act_s = t.elapsed().as_secs_f64() / p.acts.max(1) as f64;
    Ok(LearnerBench {
        model: p.model.to_string(),
        actions: p.actions.to_string(),
        batch: p.batch,
        terminal_fraction: p.terminal_fraction,
        device: format!("{:?}", p.device),
        threads: tch::get_num_threads(),
        parameters: dqn.online.num_parameters(),
        update_s: total / updates,
        updates_per_s: updates / total,
        target_s: target_s / updates,
        act_s,
    })
}
