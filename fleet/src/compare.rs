//! Methods compared on the same piles (the paper's Tables I and II): every
//! method runs on the same pile seeds; a pile on which one of them gives no
//! episode (no reachable grasp, a motion timeout) is left out of every
//! method's means; with [`Piles::Valid`] more piles are drawn until N are
//! common to every method. Synchronous; episodes run on the caller's pool.

use std::sync::Mutex;

use qnet::QNet;
use sim::baselines::Baseline;
use sim::eval::{evaluate, EvalSummary};
use sim::{EnvConfig, EpisodeInfo, PickingEnv, PileSource, SimError};

/// One compared method (one row of the table).
pub enum Method {
    Baseline(Baseline),
    /// The greedy policy of `net` (shared by the pool's threads).
    Learned {
        label: String,
        net: Box<Mutex<QNet>>,
    },
}

impl Method {
    /// The row's name.
    pub fn name(&self) -> String {
        match self {
            Method::Baseline(b) => b.to_string(),
            Method::Learned { label, .. } => label.clone(),
        }
    }

    fn episode(&self, env: &mut PickingEnv, seed: u64) -> Result<EpisodeInfo, SimError> {
        match self {
            Method::Baseline(b) => b.run(env, seed),
            Method::Learned { net, .. } => crate::eval::greedy_episode(env, seed, net),
        }
    }
}

/// Which piles to compare on.
#[derive(Clone, Debug, PartialEq)]
pub enum Piles {
    /// Exactly these seeds (the means over those common to every method).
    Seeds(Vec<u64>),
    /// The first `count` valid piles (a target and a reachable grasp) from
    /// seed `first` on that every method completes.
    Valid { first: u64, count: usize },
}

/// Where a comparison reports its progress (the command line's progress
/// bars); stages run one after the other. Must be callable from the pool's
/// threads.
pub trait Report: Sync {
    /// `n` steps of `stage` begin.
    fn begin(&self, stage: &str, n: u64);
    /// One step of the current stage is done.
    fn tick(&self);
    /// The current stage ended; `line` says how it went, for the log.
    fn end(&self, line: &str);
}

/// A [`Report`] that reports nothing.
pub struct Quiet;

impl Report for Quiet {
    fn begin(&self, _: &str, _: u64) {}
    fn tick(&self) {}
    fn end(&self, _: &str) {}
}

/// The result of [`compare`].
#[derive(Debug)]
pub struct Comparison {
    /// One per method, in order, restricted to `seeds`.
    pub summaries: Vec<EvalSummary>,
    /// The piles every method completed (ascending).
    pub seeds: Vec<u64>,
}

/// Runs every method of `methods` on `piles` from `source` under `cfg`, on
/// `pool`. Errors when a method fails outright, when `Valid` asks for 0
/// piles, or when no pile gave an episode for every method; fewer common
/// piles than asked for (after 4 N + 100 tried) is a warning in `report`.
pub fn compare(
    methods: &[Method],
    source: &PileSource,
    cfg: &EnvConfig,
    piles: &Piles,
    pool: &rayon::ThreadPool,
    report: &dyn Report,
) -> Result<Comparison, SimError> {
    let find_valid = |from: u64, n: usize| -> Result<Vec<u64>, SimError> {
        report.begin("valid piles", n as u64);
        let s = pool.install(|| sim::eval::valid_seeds(source, cfg, from, n, &|| report.tick()))?;
        report.end(&format!("{} valid piles from {from}", s.len()));
        Ok(s)
    };
    let (mut batch, wanted) = match piles {
        Piles::Seeds(s) => (s.clone(), None),
        Piles::Valid { count: 0, .. } => {
            return Err(SimError::Config(
                "the comparison needs at least one pile".into(),
            ))
        }
        Piles::Valid { first, count } => (find_valid(*first, *count)?, Some(*count)),
    };
    let mut summaries: Vec<EvalSummary> = Vec::new();
    let mut tried = 0usize;
    loop {
        for (i, m) in methods.iter().enumerate() {
            let name = m.name();
            report.begin(&format!("{name:>11}"), batch.len() as u64);
            let s = pool.install(|| {
                evaluate(
                    &name,
                    source,
                    cfg,
                    &batch,
                    |env, seed| m.episode(env, seed),
                    &|| report.tick(),
                )
            })?;
            report.end(&format!(
                "{name}: {} piles in {:.1} s ({:.3} s per episode)",
                batch.len(),
                s.seconds,
                s.seconds_per_episode
            ));
            match summaries.get_mut(i) {
                Some(earlier) => earlier.merge(s),
                None => summaries.push(s),
            }
        }
        tried += batch.len();
        let common = sim::eval::common_seeds(&summaries).len();
        let Some(n) = wanted else { break };
        if common >= n || tried > 4 * n + 100 || batch.is_empty() {
            break;
        }
        let last = *batch.last().expect("non-empty batch");
        report.end(&format!(
            "{common} of {n} piles common to every method; evaluating more"
        ));
        batch = find_valid(last + 1, n - common)?;
    }
    let seeds = sim::eval::restrict_to_common(&mut summaries, wanted);
    if seeds.is_empty() {
        return Err(SimError::Config(
            "no pile gave an episode for every method".into(),
        ));
    }
    if let Some(n) = wanted.filter(|n| seeds.len() < *n) {
        report.end(&format!(
            "warning: only {} piles are common to every method (asked for {n})",
            seeds.len()
        ));
    }
    Ok(Comparison { summaries, seeds })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicU64, Ordering};

    /// Counts the ticks and keeps the lines.
    #[derive(Default)]
    struct Log {
        ticks: AtomicU64,
        lines: Mutex<Vec<String>>,
    }

    impl Report for Log {
        fn begin(&self, _: &str, _: u64) {}
        fn tick(&self) {
            self.ticks.fetch_add(1, Ordering::Relaxed);
        }
        fn end(&self, line: &str) {
            self.lines.lock().unwrap().push(line.to_string());
        }
    }

    #[test]
    fn methods_are_compared_on_the_same_valid_piles() {
        let set = sim::objects::ObjectSetSpec::Ycb7.load().unwrap();
        let source = PileSource::Generate(set, sim::pile::PileConfig::default());
        let cfg = EnvConfig::default();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let methods = [
            Method::Baseline(Baseline::Naive),
            Method::Baseline(Baseline::Heuristic),
        ];
        let log = Log::default();
        let piles = Piles::Valid {
            first: 9000,
            count: 2,
        };
        let c = compare(&methods, &source, &cfg, &piles, &pool, &log).unwrap();
        assert_eq!(c.seeds.len(), 2, "{:?}", log.lines.lock().unwrap());
        for s in &c.summaries {
            let mut seen: Vec<u64> = s.results.iter().map(|r| r.seed).collect();
            seen.sort();
            assert_eq!(seen, c.seeds, "{}", s.method);
        }
        assert_eq!(c.summaries[0].method, "naive");
        // Every episode and every validity check ticked.
        assert!(log.ticks.load(Ordering::Relaxed) >= 2 + 2 * 2);
        let none = Piles::Valid {
            first: 9000,
            count: 0,
        };
        assert!(compare(&methods, &source, &cfg, &none, &pool, &Quiet).is_err());
    }
}
