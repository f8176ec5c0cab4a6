//! Parallel evaluation of an extraction method over many piles, with the
//! statistics of the paper's tables (mean and 95 % interval).

use std::collections::BTreeMap;

use rayon::prelude::*;

use crate::env::{EnvConfig, EpisodeInfo, PickingEnv, PileSource};
use crate::error::{Result, SimError};
use crate::Environment;

/// Mean and half-width of the normal-approximation 95 % confidence interval.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Stat {
    pub mean: f64,
    pub ci95: f64,
}

impl Stat {
    /// Statistics of `values` (zeros for an empty slice).
    pub fn of(values: &[f64]) -> Self {
        let n = values.len();
        if n == 0 {
            return Self::default();
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        if n == 1 {
            return Self { mean, ci95: 0.0 };
        }
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        Self {
            mean,
            ci95: 1.96 * (var / n as f64).sqrt(),
        }
    }
}

impl std::fmt::Display for Stat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:.3} ± {:.3}", self.mean, self.ci95)
    }
}

/// The outcome of one evaluation run.
#[derive(Clone, Debug, serde::Serialize)]
pub struct EvalSummary {
    pub method: String,
    pub object_set: String,
    pub piles_requested: usize,
    /// Episodes that ran to the end.
    pub episodes: usize,
    /// Sum of non-target translations (m).
    pub translation: Stat,
    /// Sum of non-target peak speeds (m/s).
    pub velocity: Stat,
    /// Fraction of episodes that ended with the target out of the pile.
    pub target_out_rate: f64,
    /// Fraction of episodes where a planner found no path (RRT-Connect).
    pub fallback_rate: f64,
    /// Wall time of the run (s) and per episode (s).
    pub seconds: f64,
    pub seconds_per_episode: f64,
    /// Piles that gave no episode, by reason.
    pub failures: BTreeMap<String, usize>,
    /// Every finished episode, by seed.
    pub results: Vec<EpisodeInfo>,
}

/// A pile without an episode: the reason, for the failure table.
pub fn failure_reason(e: &SimError) -> Option<&'static str> {
    match e {
        SimError::NoTarget { .. } => Some("no target with 0.2 < visibility < 0.9"),
        SimError::NoGrasp { .. } => Some("no reachable grasp"),
        SimError::MotionTimeout { .. } => Some("motion timeout"),
        SimError::PileGeneration { .. } => Some("pile generation failed"),
        _ => None,
    }
}

/// Runs `episode` on every seed in parallel (each worker has its own
/// environment), calling `progress` after each pile. Episodes are
/// deterministic per seed, so the result does not depend on the thread
/// count. Errors other than per-pile failures (I/O, configuration) abort.
pub fn evaluate<F>(
    method: &str,
    source: &PileSource,
    cfg: &EnvConfig,
    seeds: &[u64],
    episode: F,
    progress: &(dyn Fn() + Sync),
) -> Result<EvalSummary>
where
    F: Fn(&mut PickingEnv, u64) -> Result<EpisodeInfo> + Sync,
{
    cfg.validate()?;
    for s in seeds {
        crate::pile::check_seed(*s)?;
    }
    let t0 = std::time::Instant::now();
    let outcomes: Vec<Result<std::result::Result<EpisodeInfo, &'static str>>> = seeds
        .par_iter()
        .map_init(
            || PickingEnv::new(source.clone(), cfg.clone()),
            |env, seed| {
                let env = match env {
                    Ok(e) => e,
                    Err(e) => return Err(SimError::Config(e.to_string())),
                };
                let r = match episode(env, *seed) {
                    Ok(info) => Ok(Ok(info)),
                    Err(e) => match failure_reason(&e) {
                        Some(reason) => Ok(Err(reason)),
                        None => Err(e),
                    },
                };
                progress();
                r
            },
        )
        .collect();
    let mut results = Vec::new();
    let mut failures = BTreeMap::new();
    for o in outcomes {
        match o? {
            Ok(info) => results.push(info),
            Err(reason) => *failures.entry(reason.to_string()).or_insert(0) += 1,
        }
    }
    results.sort_by_key(|r| r.seed);
    let tr: Vec<f64> = results.iter().map(|r| r.translation as f64).collect();
    let ve: Vec<f64> = results.iter().map(|r| r.velocity as f64).collect();
    let out = results.iter().filter(|r| r.target_out).count();
    let fell_back = results.iter().filter(|r| r.planner_fallback).count();
    let seconds = t0.elapsed().as_secs_f64();
    let rate = |n: usize| {
        if results.is_empty() {
            0.0
        } else {
            n as f64 / results.len() as f64
        }
    };
    Ok(EvalSummary {
        method: method.to_string(),
        object_set: source.object_set().name().to_string(),
        piles_requested: seeds.len(),
        episodes: results.len(),
        translation: Stat::of(&tr),
        velocity: Stat::of(&ve),
        target_out_rate: rate(out),
        fallback_rate: rate(fell_back),
        seconds,
        seconds_per_episode: seconds / seeds.len().max(1) as f64,
        failures,
        results,
    })
}

/// The first `count` seeds from `first` on whose pile gives an episode (a
/// target in the visibility range and a reachable grasp under `cfg`): the
/// evaluation set, the same for every method with the same `cfg` (noise
/// changes the draws, so it has its own set). Checks seeds in parallel, in
/// order-preserving chunks; `progress` is called per valid seed found.
pub fn valid_seeds(
    source: &PileSource,
    cfg: &EnvConfig,
    first: u64,
    count: usize,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<u64>> {
    let mut out = Vec::with_capacity(count);
    let mut next = first;
    while out.len() < count {
        let want = count - out.len();
        let chunk: Vec<u64> = (next..next + (want + want / 4 + 8) as u64).collect();
        next += chunk.len() as u64;
        for s in &chunk {
            crate::pile::check_seed(*s)?;
        }
        let ok: Vec<Result<bool>> = chunk
            .par_iter()
            .map_init(
                || PickingEnv::new(source.clone(), cfg.clone()),
                |env, seed| {
                    let env = env.as_mut().map_err(|e| SimError::Config(e.to_string()))?;
                    match env.reset(*seed) {
                        Ok(_) => {
                            progress();
                            Ok(true)
                        }
                        Err(e) if failure_reason(&e).is_some() => Ok(false),
                        Err(e) => Err(e),
                    }
                },
            )
            .collect();
        for (seed, v) in chunk.iter().zip(ok) {
            if v? && out.len() < count {
                out.push(*seed);
            }
        }
    }
    Ok(out)
}

/// A markdown table in the layout of the paper's Table I, one row per summary.
pub fn markdown_table(summaries: &[EvalSummary]) -> String {
    let mut s = String::from(
        "| method | episodes | translation (m) | velocity (m/s) | target out | planner fallback | failures |\n\
         |---|---|---|---|---|---|---|\n",
    );
    for e in summaries {
        let failed: usize = e.failures.values().sum();
        let why = e
            .failures
            .iter()
            .map(|(k, v)| format!("{k}: {v}"))
            .collect::<Vec<_>>()
            .join("; ");
        s.push_str(&format!(
            "| {} | {} | {} | {} | {:.1} % | {} | {}{} |\n",
            e.method,
            e.episodes,
            e.translation,
            e.velocity,
            100.0 * e.target_out_rate,
            if e.method == "rrt-connect" {
                format!("{:.1} %", 100.0 * e.fallback_rate)
            } else {
                "-".to_string()
            },
            failed,
            if why.is_empty() {
                String::new()
            } else {
                format!(" ({why})")
            }
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats() {
        let s = Stat::of(&[1.0, 2.0, 3.0, 4.0]);
        assert!((s.mean - 2.5).abs() < 1e-12);
        // sample sd = 1.2910, / sqrt(4) * 1.96
        assert!((s.ci95 - 1.96 * 1.290_994_448_7 / 2.0).abs() < 1e-9);
        assert_eq!(Stat::of(&[]), Stat::default());
    }
}
