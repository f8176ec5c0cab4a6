//! Parallel evaluation of an extraction method over many piles, with the
//! statistics of the paper's tables (mean and 95 % interval).

use std::collections::{BTreeMap, BTreeSet};

use rayon::prelude::*;

use crate::env::{EnvConfig, EpisodeInfo, PhaseShare, PickingEnv, PileSource};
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

/// Means of one part of [`EpisodeInfo::by_phase`] over the episodes.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct ShareStat {
    pub translation: Stat,
    pub velocity: Stat,
}

/// Where the means of a summary came from: [`EpisodeInfo::by_phase`]
/// averaged over the same episodes (the parts' means add up to the
/// summary's translation and velocity).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct PhaseStats {
    pub extraction: ShareStat,
    pub lift: ShareStat,
    pub home: ShareStat,
}

impl PhaseStats {
    fn of(results: &[EpisodeInfo]) -> Self {
        let part = |f: fn(&EpisodeInfo) -> PhaseShare| {
            let tr: Vec<f64> = results.iter().map(|r| f(r).translation as f64).collect();
            let ve: Vec<f64> = results.iter().map(|r| f(r).velocity as f64).collect();
            ShareStat {
                translation: Stat::of(&tr),
                velocity: Stat::of(&ve),
            }
        };
        Self {
            extraction: part(|r| r.by_phase.extraction),
            lift: part(|r| r.by_phase.lift),
            home: part(|r| r.by_phase.home),
        }
    }
}

/// One method against another on the piles both finished: the per-pile
/// differences (this method minus the other; a negative mean moved the
/// other objects less) and the relative change of the means.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Paired {
    /// Piles in the comparison.
    pub piles: usize,
    pub translation: Stat,
    pub velocity: Stat,
    /// (mean - other's mean) / other's mean over those piles (0 when the
    /// other's mean is 0).
    pub translation_change: f64,
    pub velocity_change: f64,
}

impl Paired {
    /// `a` against `b`, pile by pile over the seeds both have an episode
    /// on; `None` when they share none.
    pub fn of(a: &EvalSummary, b: &EvalSummary) -> Option<Self> {
        let theirs: BTreeMap<u64, &EpisodeInfo> = b.results.iter().map(|r| (r.seed, r)).collect();
        let pairs: Vec<(&EpisodeInfo, &EpisodeInfo)> = a
            .results
            .iter()
            .filter_map(|r| theirs.get(&r.seed).map(|o| (r, *o)))
            .collect();
        if pairs.is_empty() {
            return None;
        }
        let side = |f: fn(&EpisodeInfo) -> f32| {
            let d: Vec<f64> = pairs.iter().map(|(x, y)| (f(x) - f(y)) as f64).collect();
            let base = pairs.iter().map(|(_, y)| f(y) as f64).sum::<f64>() / pairs.len() as f64;
            let diff = Stat::of(&d);
            let change = if base == 0.0 { 0.0 } else { diff.mean / base };
            (diff, change)
        };
        let (translation, translation_change) = side(|r| r.translation);
        let (velocity, velocity_change) = side(|r| r.velocity);
        Some(Self {
            piles: pairs.len(),
            translation,
            velocity,
            translation_change,
            velocity_change,
        })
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
    /// The heightmap-difference metric (the paper's real-world one):
    /// area (m^2) and volume (m^3) changed by more than 1 cm outside the
    /// target's region ([`EpisodeInfo::heightmap_change_area`]).
    pub heightmap_change_area: Stat,
    pub heightmap_change_volume: Stat,
    /// The translation and velocity by part of the episode.
    pub by_phase: PhaseStats,
    /// Pearson correlation of the changed area with the translation over
    /// the episodes (0 for fewer than 3 or no spread).
    pub change_translation_correlation: f64,
    /// Fraction of episodes that ended with the target out of the pile
    /// (the extraction rate).
    pub target_out_rate: f64,
    /// Fraction of episodes in which the (breaking) suction let the target drop.
    pub suction_lost_rate: f64,
    /// Whether this method extracted the target less often than Heuristic on
    /// the same piles (set by [`restrict_to_common`] when Heuristic is among
    /// the methods): its lower disturbance is then not evidence of safety.
    pub extracts_less_than_heuristic: Option<bool>,
    /// This method against Heuristic, pile by pile (set with
    /// `extracts_less_than_heuristic`).
    pub vs_heuristic: Option<Paired>,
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
        SimError::NotPerceived { .. } => Some("target not found by perception"),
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
    Ok(EvalSummary::from_results(
        method,
        source.object_set().name(),
        seeds.len(),
        results,
        failures,
        t0.elapsed().as_secs_f64(),
    ))
}

impl EvalSummary {
    /// The summary of finished episodes `results` (any order) out of
    /// `piles_requested` piles, `failures` counting the piles without one.
    pub fn from_results(
        method: &str,
        object_set: &str,
        piles_requested: usize,
        mut results: Vec<EpisodeInfo>,
        failures: BTreeMap<String, usize>,
        seconds: f64,
    ) -> Self {
        results.sort_by_key(|r| r.seed);
        let tr: Vec<f64> = results.iter().map(|r| r.translation as f64).collect();
        let ve: Vec<f64> = results.iter().map(|r| r.velocity as f64).collect();
        let area: Vec<f64> = results
            .iter()
            .map(|r| r.heightmap_change_area as f64)
            .collect();
        let volume: Vec<f64> = results
            .iter()
            .map(|r| r.heightmap_change_volume as f64)
            .collect();
        let rate = |f: fn(&EpisodeInfo) -> bool| {
            if results.is_empty() {
                0.0
            } else {
                results.iter().filter(|r| f(r)).count() as f64 / results.len() as f64
            }
        };
        Self {
            method: method.to_string(),
            object_set: object_set.to_string(),
            piles_requested,
            episodes: results.len(),
            translation: Stat::of(&tr),
            velocity: Stat::of(&ve),
            heightmap_change_area: Stat::of(&area),
            heightmap_change_volume: Stat::of(&volume),
            by_phase: PhaseStats::of(&results),
            change_translation_correlation: correlation(&area, &tr),
            target_out_rate: rate(|r| r.target_out),
            suction_lost_rate: rate(|r| r.suction_lost),
            extracts_less_than_heuristic: None,
            vs_heuristic: None,
            fallback_rate: rate(|r| r.planner_fallback),
            seconds,
            seconds_per_episode: seconds / piles_requested.max(1) as f64,
            failures,
            results,
        }
    }

    /// Adds `more` (the same method on other piles) to this summary.
    pub fn merge(&mut self, more: EvalSummary) {
        for (k, v) in more.failures {
            *self.failures.entry(k).or_insert(0) += v;
        }
        let mut results = std::mem::take(&mut self.results);
        results.extend(more.results);
        *self = Self::from_results(
            &self.method,
            &self.object_set,
            self.piles_requested + more.piles_requested,
            results,
            std::mem::take(&mut self.failures),
            self.seconds + more.seconds,
        );
    }
}

/// Pearson's correlation of `a` and `b` (equal lengths); 0 for fewer than
/// 3 values or when either has no spread.
pub fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    if n < 3 {
        return 0.0;
    }
    let (ma, mb) = (
        a[..n].iter().sum::<f64>() / n as f64,
        b[..n].iter().sum::<f64>() / n as f64,
    );
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a[..n].iter().zip(&b[..n]) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    if saa <= 0.0 || sbb <= 0.0 {
        return 0.0;
    }
    sab / (saa * sbb).sqrt()
}

/// The seeds on which every summary has a finished episode, ascending.
pub fn common_seeds(summaries: &[EvalSummary]) -> Vec<u64> {
    let mut sets = summaries
        .iter()
        .map(|s| s.results.iter().map(|r| r.seed).collect::<BTreeSet<u64>>());
    let Some(mut common) = sets.next() else {
        return Vec::new();
    };
    for s in sets {
        common = common.intersection(&s).copied().collect();
    }
    common.into_iter().collect()
}

/// Restricts every summary to the first `count` of the seeds on which all
/// of them have an episode (the reference's counting: every method's means
/// are over the same piles). A pile that some method could not finish
/// counts as "not common" for every method: its failure stays in that
/// method's table, the others' episodes on it are left out. Marks methods
/// that extract the target less often than `heuristic` (when present).
/// Returns the common seeds used.
pub fn restrict_to_common(summaries: &mut [EvalSummary], count: Option<usize>) -> Vec<u64> {
    let mut common = common_seeds(summaries);
    if let Some(n) = count {
        common.truncate(n);
    }
    let keep: BTreeSet<u64> = common.iter().copied().collect();
    for s in summaries.iter_mut() {
        let results: Vec<EpisodeInfo> = s
            .results
            .iter()
            .filter(|r| keep.contains(&r.seed))
            .cloned()
            .collect();
        *s = EvalSummary::from_results(
            &s.method,
            &s.object_set,
            s.piles_requested,
            results,
            s.failures.clone(),
            s.seconds,
        );
    }
    if let Some(h) = summaries.iter().position(|s| s.method == "heuristic") {
        let against: Vec<(bool, Option<Paired>)> = summaries
            .iter()
            .map(|s| {
                let h = &summaries[h];
                (s.target_out_rate < h.target_out_rate, Paired::of(s, h))
            })
            .collect();
        for (s, (below, paired)) in summaries.iter_mut().zip(against) {
            s.extracts_less_than_heuristic = Some(below);
            s.vs_heuristic = paired;
        }
    }
    common
}

/// The first `count` seeds from `first` on whose pile gives an episode (a
/// target in the visibility range and a reachable grasp under `cfg`): the
/// evaluation set, the same for every method with the same `cfg` (pose
/// noise has its own random stream, so it leaves the set unchanged). Checks seeds in parallel, in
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
        "| method | episodes | translation (m) | velocity (m/s) | heightmap change (cm^2) | r(change, translation) | extracted | suction lost | planner fallback | failures |\n\
         |---|---|---|---|---|---|---|---|---|---|\n",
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
            "| {} | {} | {} | {} | {:.1} ± {:.1} | {:.2} | {:.1} %{} | {:.1} % | {} | {}{} |\n",
            e.method,
            e.episodes,
            e.translation,
            e.velocity,
            1e4 * e.heightmap_change_area.mean,
            1e4 * e.heightmap_change_area.ci95,
            e.change_translation_correlation,
            100.0 * e.target_out_rate,
            if e.extracts_less_than_heuristic == Some(true) {
                " (below Heuristic)"
            } else {
                ""
            },
            100.0 * e.suction_lost_rate,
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

/// A markdown table of every method against Heuristic on the same piles
/// ([`EvalSummary::vs_heuristic`]), or `None` when Heuristic was not run.
pub fn heuristic_table(summaries: &[EvalSummary]) -> Option<String> {
    let h = summaries.iter().find(|s| s.method == "heuristic")?;
    let mut s = format!(
        "| method | translation minus Heuristic (m) | change | velocity minus Heuristic (m/s) | change | extracted (Heuristic {:.1} %) |\n\
         |---|---|---|---|---|---|\n",
        100.0 * h.target_out_rate
    );
    for e in summaries.iter().filter(|e| e.method != "heuristic") {
        let Some(p) = &e.vs_heuristic else { continue };
        s.push_str(&format!(
            "| {} | {:+.3} ± {:.3} | {:+.1} % | {:+.3} ± {:.3} | {:+.1} % | {:.1} %{} |\n",
            e.method,
            p.translation.mean,
            p.translation.ci95,
            100.0 * p.translation_change,
            p.velocity.mean,
            p.velocity.ci95,
            100.0 * p.velocity_change,
            100.0 * e.target_out_rate,
            if e.extracts_less_than_heuristic == Some(true) {
                " (below Heuristic)"
            } else {
                ""
            },
        ));
    }
    Some(s)
}

/// A markdown table of where each summary's translation and velocity came
/// from ([`EvalSummary::by_phase`]), one row per summary.
pub fn phase_table(summaries: &[EvalSummary]) -> String {
    let mut s = String::from(
        "| method | translation: extraction | lift | home | velocity: extraction | lift | home |\n\
         |---|---|---|---|---|---|---|\n",
    );
    for e in summaries {
        let p = &e.by_phase;
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} |\n",
            e.method,
            p.extraction.translation,
            p.lift.translation,
            p.home.translation,
            p.extraction.velocity,
            p.lift.velocity,
            p.home.velocity,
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

    fn episode(seed: u64, translation: f32, out: bool) -> EpisodeInfo {
        EpisodeInfo {
            seed,
            target: 0,
            target_class: 0,
            steps: 5,
            invalid_actions: 0,
            done: true,
            translation,
            velocity: 2.0 * translation,
            target_out: out,
            suction_lost: !out,
            episode_return: -translation,
            physics_steps: 100,
            planner_fallback: false,
            heightmap_change_area: translation / 10.0,
            heightmap_change_volume: translation / 100.0,
            by_phase: crate::env::MotionShares {
                extraction: PhaseShare {
                    translation: 0.25 * translation,
                    velocity: 0.0,
                },
                lift: PhaseShare {
                    translation: 0.5 * translation,
                    velocity: 2.0 * translation,
                },
                home: PhaseShare {
                    translation: 0.25 * translation,
                    velocity: 0.0,
                },
            },
        }
    }

    fn summary(method: &str, eps: Vec<EpisodeInfo>) -> EvalSummary {
        EvalSummary::from_results(method, "ycb7", 4, eps, BTreeMap::new(), 1.0)
    }

    /// A summary of episodes given as (seed, translation, target out).
    fn summary_of(method: &str, eps: &[(u64, f32, bool)]) -> EvalSummary {
        summary(
            method,
            eps.iter().map(|&(s, t, o)| episode(s, t, o)).collect(),
        )
    }

    #[test]
    fn the_phase_means_are_over_the_same_episodes_as_the_totals() {
        let s = summary_of("heuristic", &[(1, 0.4, true), (2, 0.8, true)]);
        let p = &s.by_phase;
        assert!((p.lift.translation.mean - 0.3).abs() < 1e-6);
        assert!(
            (p.extraction.translation.mean + p.lift.translation.mean + p.home.translation.mean
                - s.translation.mean)
                .abs()
                < 1e-6
        );
        assert!((p.lift.velocity.mean - s.velocity.mean).abs() < 1e-6);
        let table = phase_table(&[s]);
        assert!(
            table
                .lines()
                .nth(2)
                .unwrap()
                .starts_with("| heuristic | 0.150 ± "),
            "{table}"
        );
    }

    #[test]
    fn every_method_is_counted_on_the_same_piles() {
        let mut s = vec![
            // Heuristic has no episode on pile 2 (a motion timeout, say).
            summary_of(
                "heuristic",
                &[(1, 0.5, true), (3, 0.5, true), (4, 0.5, true)],
            ),
            summary_of(
                "learned:x@1",
                &[
                    (1, 0.1, true),
                    (2, 9.0, true),
                    (3, 0.1, false),
                    (4, 0.1, false),
                ],
            ),
        ];
        assert_eq!(common_seeds(&s), [1, 3, 4]);
        let used = restrict_to_common(&mut s, Some(2));
        assert_eq!(used, [1, 3]);
        for x in &s {
            let seeds: Vec<u64> = x.results.iter().map(|r| r.seed).collect();
            assert_eq!(seeds, [1, 3], "{}", x.method);
            assert_eq!(x.episodes, 2);
        }
        // Pile 2's large translation is not in the learned mean.
        assert!((s[1].translation.mean - 0.1).abs() < 1e-6);
        assert_eq!(s[1].target_out_rate, 0.5);
        assert_eq!(s[1].suction_lost_rate, 0.5);
        assert_eq!(s[0].extracts_less_than_heuristic, Some(false));
        assert_eq!(s[1].extracts_less_than_heuristic, Some(true));
        let table = markdown_table(&s);
        assert!(
            table.contains("| 50.0 % (below Heuristic) | 50.0 % |"),
            "{table}"
        );
        let json = serde_json::to_value(&s[1]).unwrap();
        assert_eq!(json["target_out_rate"], 0.5);
        assert_eq!(json["suction_lost_rate"], 0.5);
        assert_eq!(json["extracts_less_than_heuristic"], true);
        // Paired over piles 1 and 3: 0.1 - 0.5 each, velocity twice that.
        let p = s[1].vs_heuristic.unwrap();
        assert_eq!(p.piles, 2);
        assert!((p.translation.mean + 0.4).abs() < 1e-6, "{p:?}");
        assert!(p.translation.ci95.abs() < 1e-6);
        assert!((p.velocity.mean + 0.8).abs() < 1e-6);
        assert!((p.translation_change + 0.8).abs() < 1e-6);
        assert!((p.velocity_change + 0.8).abs() < 1e-6);
        assert_eq!(s[0].vs_heuristic.unwrap().translation, Stat::default());
        assert!(
            (json["vs_heuristic"]["translation"]["mean"]
                .as_f64()
                .unwrap()
                + 0.4)
                .abs()
                < 1e-6
        );
        let vs = heuristic_table(&s).unwrap();
        assert!(vs.contains("extracted (Heuristic 100.0 %)"), "{vs}");
        assert!(
            vs.contains("| learned:x@1 | -0.400 ± 0.000 | -80.0 % | -0.800 ± 0.000 | -80.0 % | 50.0 % (below Heuristic) |"),
            "{vs}"
        );
        assert!(!vs.contains("| heuristic |"), "{vs}");
        assert_eq!(heuristic_table(&s[1..]), None);
    }

    #[test]
    fn merged_summaries_keep_every_episode_and_failure() {
        let mut a = summary("naive", vec![episode(2, 1.0, true)]);
        a.failures.insert("motion timeout".into(), 1);
        let b = summary("naive", vec![episode(1, 3.0, true)]);
        a.merge(b);
        let m = a;
        assert_eq!(m.piles_requested, 8);
        assert_eq!(m.results.iter().map(|r| r.seed).collect::<Vec<_>>(), [1, 2]);
        assert!((m.translation.mean - 2.0).abs() < 1e-9);
        assert_eq!(m.failures["motion timeout"], 1);
    }
}
