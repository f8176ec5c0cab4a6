//! The learner benchmark behind `safepicking bench learner`.

use std::time::Instant;

use qnet::batch::synthetic_observation;
use qnet::fused::Isa;
use qnet::{ModelKind, NetConfig, QNet, Scoring};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim::actions::ActionSetKind;
use tch::{Device, Kind, Tensor};

use learner::dqn::{Batch, Dqn, DqnConfig, TargetPrecision, TransitionRef};
use learner::error::Result;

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
    /// How every motion was scored (`Fused(..)` or `Libtorch`).
    pub scoring: String,
    /// The same target max and action choice with the libtorch operators
    /// (the path before the fused kernels), for comparison in one run.
    pub target_libtorch_s: f64,
    pub act_libtorch_s: f64,
    /// Nominal multiply-adds x 2 of one target max (8 objects per state),
    /// and the rate each path reached.
    pub target_gflop: f64,
    pub target_gflops: f64,
    pub target_libtorch_gflops: f64,
    /// Anchors measured in the same run: one 4096 x 4096 fp32 matrix
    /// product in libtorch, and a 1024 x 1024 bf16 one (far slower where the CPU has no bf16 arithmetic).
    pub sgemm_gflops: f64,
    pub bf16_gemm_gflops: f64,
    /// Where the default kernels are AVX-512: the target max with the AVX2
    /// ones (the kernels before), in the same run.
    pub target_avx2_s: Option<f64>,
    /// With AMX-BF16 (`learner.target_precision = "bf16"`): the update and
    /// the target max with the bf16 target max, and on this batch's next
    /// states the share whose greedy action agrees with fp32 (after the
    /// fp32 rescoring of the best bf16 candidates, and from the bf16 scan
    /// alone) and the largest error of the max (synthetic observations;
    /// BENCHMARKS.md has the agreement on real replay batches).
    pub update_bf16_s: Option<f64>,
    pub target_bf16_s: Option<f64>,
    pub bf16_greedy_agreement: Option<f64>,
    pub bf16_scan_agreement: Option<f64>,
    pub bf16_max_abs_error: Option<f64>,
}

/// FLOPs of scoring one observation's every motion, 8 objects (multiply-adds x 2).
fn score_flops(model: ModelKind, motions: usize, heads: usize) -> f64 {
    let d = 32.0;
    let layer = d * 3.0 * d + d * d + 2.0 * d * 64.0 + 2.0 * 8.0 * d; // per token
    let per_motion = match model {
        ModelKind::Fusion => 8.0 * (d * d + 4.0 * layer) + d * heads as f64,
        ModelKind::Pose => 8.0 * 4.0 * layer + d * heads as f64,
        ModelKind::Conv | ModelKind::FusionLite => 64.0 * 64.0 + 64.0 * heads as f64,
    };
    2.0 * per_motion * motions as f64
}

/// GFLOP/s of one `n x n` matrix product of `kind` in libtorch (best of 3).
pub fn gemm_gflops(n: i64, kind: Kind) -> f64 {
    let a = Tensor::randn([n, n], (Kind::Float, Device::Cpu)).to_kind(kind);
    let b = Tensor::randn([n, n], (Kind::Float, Device::Cpu)).to_kind(kind);
    let _ = a.matmul(&b); // warm-up
    let best = (0..3)
        .map(|_| {
            let t = Instant::now();
            let c = a.matmul(&b);
            let _ = c.numel();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min);
    2.0 * (n as f64).powi(3) / best / 1e9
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
    let n = p.updates.max(1);
    // Mean seconds of one update, and of one target max (after a warm-up each).
    let time_updates = |dqn: &mut Dqn| -> Result<f64> {
        dqn.update(&batch)?;
        let t = Instant::now();
        for _ in 0..n {
            dqn.update(&batch)?;
        }
        Ok(t.elapsed().as_secs_f64() / n as f64)
    };
    let time_targets = |dqn: &Dqn| {
        let _ = dqn.targets(&batch);
        let t = Instant::now();
        for _ in 0..n {
            let _ = dqn.targets(&batch);
        }
        t.elapsed().as_secs_f64() / n as f64
    };
    let update_s = time_updates(&mut dqn)?;
    let target_s = time_targets(&dqn);
    let time_acts = |net: &QNet| -> Result<f64> {
        net.q_values_one(&obs[0])?; // warm-up
        let t = Instant::now();
        for i in 0..p.acts.max(1) {
            net.q_values_one(&obs[i % obs.len()])?;
        }
        Ok(t.elapsed().as_secs_f64() / p.acts.max(1) as f64)
    };
    let act_s = time_acts(&dqn.online)?;
    let scoring = format!("{:?}", dqn.target.scoring());
    let exact = dqn.target.scoring();
    let target_avx2_s = (exact == Scoring::Fused(Isa::Avx512)).then(|| {
        dqn.target.set_scoring(Scoring::Fused(Isa::Avx2Fma));
        let s = time_targets(&dqn);
        dqn.target.set_scoring(exact);
        s
    });
    let (mut update_bf16_s, mut target_bf16_s, mut agreement) = (None, None, None);
    if p.device == Device::Cpu && Isa::amx_bf16().is_some() {
        dqn.set_target_precision(TargetPrecision::Bf16)?;
        target_bf16_s = Some(time_targets(&dqn));
        agreement = dqn.target_agreement(&batch);
        update_bf16_s = Some(time_updates(&mut dqn)?);
        dqn.set_target_precision(TargetPrecision::Fp32)?;
    }
    // The libtorch path, for comparison.
    dqn.target.set_scoring(Scoring::Libtorch);
    dqn.online.set_scoring(Scoring::Libtorch);
    let target_libtorch_s = time_targets(&dqn);
    let act_libtorch_s = time_acts(&dqn.online)?;
    let heads = net.head() as usize;
    let next_states = ts.iter().filter(|t| t.next_obs.is_some()).count();
    let motions = dqn.online.num_actions() / heads;
    let target_gflop = score_flops(p.model, motions, heads) * next_states as f64 / 1e9;
    Ok(LearnerBench {
        model: p.model.to_string(),
        actions: p.actions.to_string(),
        batch: p.batch,
        terminal_fraction: p.terminal_fraction,
        device: format!("{:?}", p.device),
        threads: tch::get_num_threads(),
        parameters: dqn.online.num_parameters(),
        update_s,
        updates_per_s: 1.0 / update_s,
        target_s,
        act_s,
        scoring,
        target_libtorch_s,
        act_libtorch_s,
        target_gflop,
        target_gflops: target_gflop / target_s,
        target_libtorch_gflops: target_gflop / target_libtorch_s,
        sgemm_gflops: gemm_gflops(4096, Kind::Float),
        bf16_gemm_gflops: gemm_gflops(1024, Kind::BFloat16),
        target_avx2_s,
        update_bf16_s,
        target_bf16_s,
        bf16_greedy_agreement: agreement.map(|a| a.greedy),
        bf16_scan_agreement: agreement.map(|a| a.scan_greedy),
        bf16_max_abs_error: agreement.map(|a| a.max_abs_error),
    })
}
