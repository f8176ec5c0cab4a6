//! The simulator benchmark behind `safepicking bench sim`.

use std::time::Instant;

use rapier3d::na::{Isometry3, Translation3, Vector3};

use sim::baselines::Baseline;
use sim::env::{EnvConfig, PickingEnv, PileSource};
use sim::error::Result;
use sim::grasp::minimal_rotation;
use sim::objects::ObjectSet;
use sim::panda::{ArmBodies, IkParams, Joints, Panda, HOME};
use sim::pile::{
    generate_pile, largest_drift, spawn_pile, PileCache, PileConfig, Spawn, FIRST_EVAL_SEED,
};
use sim::world::PhysicsWorld;
use sim::{Environment, SimError};

/// Settled piles and physics steps (1 s each) behind `rest_steps_per_s`.
const REST_PILES: usize = 10;
const REST_STEPS: usize = 240;
const REST_REPEATS: usize = 3;

/// Benchmark sizes.
#[derive(Clone, Copy, Debug)]
pub struct BenchParams {
    /// Piles generated for `pile_s` (seeds 0..piles).
    pub piles: usize,
    /// Home -> low -> home sweeps for `sweep_steps_per_s`.
    pub sweeps: usize,
    /// Episodes (Heuristic, cached piles from seed 9000) for `episode_s`.
    pub episodes: usize,
    /// The arm-speed law of those episodes.
    pub joint_speed_norm: sim::JointSpeedNorm,
}

impl Default for BenchParams {
    fn default() -> Self {
        Self {
            piles: 10,
            sweeps: 4,
            episodes: 20,
            joint_speed_norm: sim::JointSpeedNorm::default(),
        }
    }
}

/// Results; the JSON keys are the field names.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SimBench {
    pub object_set: String,
    /// The arm-speed law of the episodes (`l2` or `max`).
    pub joint_speed_norm: sim::JointSpeedNorm,
    /// Mean wall time to generate one pile (s, one core).
    pub pile_s: f64,
    /// Physics steps per second during pile generation.
    pub pile_steps_per_s: f64,
    /// Mean physics steps per pile.
    pub pile_steps: f64,
    /// Physics steps per second while the arm sweeps a settled pile.
    pub sweep_steps_per_s: f64,
    /// Mean wall time of a full episode from a cached pile (s): reset + 5 steps + finish.
    pub episode_s: f64,
    /// Mean wall time of the reset alone (s): load the cached pile, build the
    /// scene, render the heightmap, find the grasp, approach and attach.
    pub reset_s: f64,
    /// Episodes timed for `episode_s`.
    pub episodes: usize,
    /// Physics steps per second of settled evaluation piles (the episodes'
    /// first ones, as cached) with every body awake and kept awake: the load
    /// of a pile's bin-lowering phase, on the same poses whatever the build,
    /// so small changes to shapes or settings compare on equal terms.
    pub rest_steps_per_s: f64,
    /// Stability of those piles after that second: the largest distance an
    /// object moved (mm), and the deepest penetration (mm), means over piles.
    pub rest_drift_mm: f64,
    pub rest_penetration_mm: f64,
}

/// Runs the benchmark on one thread. `cache_dir` holds the evaluation piles
/// (generated first if missing, outside the timing).
pub fn run(set: &ObjectSet, cache_dir: &std::path::Path, params: BenchParams) -> Result<SimBench> {
    let cfg = PileConfig::default();
    // Pile generation.
    let mut steps = 0u64;
    let t = Instant::now();
    let mut first = None;
    for seed in 0..params.piles as u64 {
        let p = generate_pile(set, seed, &cfg)?;
        steps += p.physics_steps as u64;
        first.get_or_insert(p);
    }
    let gen = t.elapsed().as_secs_f64();
    let pile = first.ok_or_else(|| SimError::Config("bench needs at least one pile".into()))?;

    // Sweep: the arm from home down into the settled pile and back.
    let panda = Panda::default();
    let (mut world, _) = spawn_pile(set, &pile.objects, Spawn::Awake);
    let arm = ArmBodies::spawn(&mut world, &panda, &HOME);
    let home = panda.tool_pose(&HOME);
    let down = minimal_rotation(&(home.rotation * Vector3::z()), &-Vector3::z()) * home.rotation;
    let low = Isometry3::from_parts(Translation3::new(0.5, 0.0, 0.05), down);
    let q_low = panda
        .ik_with_restarts(&low, &HOME, &IkParams::default())
        .ok_or_else(|| SimError::Config("no IK solution for the sweep's low pose".into()))?;
    let mut sweep_steps = 0u64;
    let t = Instant::now();
    for _ in 0..params.sweeps {
        for (a, b) in [(HOME, q_low), (q_low, HOME)] {
            sweep_steps += interpolate(&mut world, &arm, &panda, &a, &b, 0.005);
        }
    }
    let sweep = t.elapsed().as_secs_f64();

    // Episodes from cached piles.
    let cache = PileCache::new(cache_dir, set.clone(), cfg)?;
    let source = PileSource::Cache(cache.clone());
    let env_cfg = EnvConfig {
        joint_speed_norm: params.joint_speed_norm,
        ..EnvConfig::default()
    };
    let mut env = PickingEnv::new(source, env_cfg)?;
    let mut times = Vec::new();
    let mut resets = Vec::new();
    let mut seed = FIRST_EVAL_SEED;
    let last = FIRST_EVAL_SEED + 10 * params.episodes as u64 + 10;
    let mut rest_piles = Vec::new();
    while times.len() < params.episodes && seed < last {
        let pile = cache.get_or_generate(seed)?;
        if rest_piles.len() < REST_PILES {
            rest_piles.push(pile);
        }
        let t = Instant::now();
        if env.reset(seed).is_ok() {
            resets.push(t.elapsed().as_secs_f64());
            let t = Instant::now();
            if Baseline::Heuristic.run(&mut env, seed).is_ok() {
                times.push(t.elapsed().as_secs_f64());
            }
        }
        seed += 1;
    }

    // Settled piles, everything awake.
    let mut rest_steps = 0u64;
    let mut rest_s = 0.0;
    let (mut drift, mut depth) = (0.0, 0.0);
    for pile in &rest_piles {
        // Deterministic: the same second three times; the fastest counts
        // (this shared machine's speed wanders by tens of per cent).
        let mut best = f64::INFINITY;
        let mut last = None;
        for _ in 0..REST_REPEATS {
            let (mut world, handles) = spawn_pile(set, &pile.objects, Spawn::NeverSleep);
            let t = Instant::now();
            for _ in 0..REST_STEPS {
                world.step();
            }
            best = best.min(t.elapsed().as_secs_f64());
            last = Some((world, handles));
        }
        rest_s += best;
        rest_steps += REST_STEPS as u64;
        let (world, handles) = last.expect("REST_REPEATS >= 1");
        let bodies: Vec<_> = handles.iter().map(|h| h.0).collect();
        drift += largest_drift(&world, &bodies, &pile.objects) as f64;
        depth += world.max_penetration() as f64;
    }
    let n = rest_piles.len().max(1) as f64;
    Ok(SimBench {
        object_set: set.name().to_string(),
        joint_speed_norm: params.joint_speed_norm,
        pile_s: gen / params.piles as f64,
        pile_steps_per_s: steps as f64 / gen,
        pile_steps: steps as f64 / params.piles as f64,
        sweep_steps_per_s: sweep_steps as f64 / sweep,
        episode_s: times.iter().sum::<f64>() / times.len().max(1) as f64,
        reset_s: resets.iter().sum::<f64>() / resets.len().max(1) as f64,
        episodes: times.len(),
        rest_steps_per_s: rest_steps as f64 / rest_s.max(1e-9),
        rest_drift_mm: drift / n * 1e3,
        rest_penetration_mm: depth / n * 1e3,
    })
}

/// Joint interpolation from `a` to `b`, the largest joint at `step` rad per
/// physics step, as the PyBullet anchor's sweep; returns the steps taken.
fn interpolate(
    world: &mut PhysicsWorld,
    arm: &ArmBodies,
    panda: &Panda,
    a: &Joints,
    b: &Joints,
    step: f64,
) -> u64 {
    let delta: Vec<f64> = b.iter().zip(a).map(|(y, x)| y - x).collect();
    let n = sim::JointSpeedNorm::Max.steps(&delta, step);
    for k in 1..=n {
        let f = k as f64 / n as f64;
        let mut q = *a;
        for i in 0..q.len() {
            q[i] += delta[i] * f;
        }
        arm.set_joints(world, panda, &q, false);
        world.step();
    }
    n as u64
}
