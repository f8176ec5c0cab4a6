//! `safepicking bench fleet`: the fleet's env steps/s with 1 and 2 actors,
//! learner updates/s in the fleet, median policy lag, and the time from a
//! parameter publication to an actor acting with it.

use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use fleet::{train, Result, TrainConfig};

/// One fleet size.
#[derive(Clone, Debug, serde::Serialize)]
pub struct FleetLevel {
    pub actors: usize,
    pub env_steps_per_s: f64,
    pub updates_per_s: f64,
    /// Median over one-second samples of every actor's lag (versions).
    pub policy_lag: f64,
    /// Median seconds from a version's publication to an actor acting with it.
    pub param_latency_s: f64,
    pub param_latency_samples: usize,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Runs `base` for `seconds` with each actor count (fresh run directories
/// under `base.run_dir`); the clock starts once the learner is updating.
pub fn run(
    base: &TrainConfig,
    exe: &Path,
    actors: &[usize],
    seconds: f64,
) -> Result<Vec<FleetLevel>> {
    let mut out = Vec::new();
    for &n in actors {
        let mut cfg = base.clone();
        cfg.actors = n;
        cfg.learner.iterations = 0;
        cfg.run_dir = base.run_dir.join(format!("actors-{n}"));
        let _ = std::fs::remove_dir_all(&cfg.run_dir);
        let stop = AtomicBool::new(false);
        let mut started: Option<(Instant, u64, u64)> = None;
        let mut lags = Vec::new();
        let mut published: HashMap<u64, f64> = HashMap::new();
        let mut seen: HashMap<(usize, u64), f64> = HashMap::new();
        let mut last = (0u64, 0u64, 0.0f64);
        train(&cfg, exe, &stop, |p| {
            published.insert(p.learner.version, p.learner.published_at_unix_s);
            for (i, a) in p.actors.iter().enumerate() {
                if let Some(a) = a {
                    if let Some(v) = a.version {
                        seen.entry((i, v)).or_insert(a.version_since_unix_s);
                    }
                }
            }
            match started {
                None if p.learner.iteration > p.learner.started_at => {
                    started = Some((Instant::now(), p.learner.iteration, p.env_steps()));
                }
                Some((t0, it0, env0)) => {
                    lags.extend(p.actors.iter().flatten().map(|a| a.policy_lag as f64));
                    last = (
                        p.learner.iteration - it0,
                        p.env_steps().saturating_sub(env0),
                        t0.elapsed().as_secs_f64(),
                    );
                    if t0.elapsed() >= Duration::from_secs_f64(seconds) {
                        stop.store(true, Ordering::Relaxed);
                    }
                }
                None => {}
            }
        })?;
        // The first version (published before the actors started) says how
        // fast processes start, not how fast parameters travel: left out.
        let first = published.keys().min().copied().unwrap_or(0);
        let latencies: Vec<f64> = seen
            .iter()
            .filter(|((_, v), _)| *v > first)
            .filter_map(|((_, v), t)| published.get(v).map(|p| t - p))
            .filter(|d| *d >= 0.0)
            .collect();
        let (its, env, secs) = last;
        out.push(FleetLevel {
            actors: n,
            env_steps_per_s: env as f64 / secs.max(1e-9),
            updates_per_s: its as f64 / secs.max(1e-9),
            policy_lag: median(lags),
            param_latency_samples: latencies.len(),
            param_latency_s: median(latencies),
        });
    }
    Ok(out)
}
