//! `safepicking eval`: the paper's Table I over methods on the same valid piles.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use fleet::compare::{compare, Comparison, Method, Piles};
use sim::actions::ActionSetKind;
use sim::baselines::Baseline;
use sim::eval::{heuristic_table, markdown_table, phase_table, EvalSummary};
use sim::observation::NoiseConfig;
use sim::perception::Perception;
use sim::pile::{PileCache, PileConfig};
use sim::{EnvConfig, PileSource};
use std::collections::BTreeMap;
use std::sync::Arc;

use fleet::perception::{MappedPerceiver, MappingQuality, ScanConfig};

use crate::commands::common::*;

#[derive(Args)]
pub(crate) struct EvalArgs {
    /// Methods, comma-separated: naive, heuristic, rrt-connect, learned.
    #[arg(long, default_value = "naive,heuristic")]
    method: String,
    /// For `learned`: checkpoints, comma-separated (a `ckpt-*` directory or
    /// a folder of them, such as the shipped policies/fusion-lite); one row each.
    #[arg(long, value_delimiter = ',', default_value = "policies/fusion-lite")]
    checkpoint: Vec<PathBuf>,
    /// Pile seeds as START..END (end exclusive).
    #[arg(long, default_value = "9000..9600")]
    piles: String,
    /// Instead: the first N valid piles (a target and a reachable grasp)
    /// from the start of `--piles` on; the same set for every method.
    #[arg(long)]
    valid: Option<usize>,
    #[command(flatten)]
    objects: ObjectsArg,
    /// Pile cache directory (default: .cache/piles/<pile fingerprint>).
    #[arg(long)]
    piles_dir: Option<PathBuf>,
    /// Action set: paper or reference.
    #[arg(long, default_value = "paper")]
    actions: ActionSetKind,
    /// Evaluate with the reference pose noise (scale 0.3, miss thresholds 0.2-0.5).
    #[arg(long)]
    noise: bool,
    /// How fast the arm moves: `l2` (the reference's `movej`, 0.005 rad per
    /// physics step in the joint vector's Euclidean norm) or `max` (the
    /// joint that moves most moves 0.005 rad per step).
    #[arg(long, default_value_t = sim::JointSpeedNorm::default())]
    joint_speed_norm: sim::JointSpeedNorm,
    /// How stiffly the suction holds the target: `rigid` (rapier's joint,
    /// what every shipped policy was trained with) or `contact` (as soft as
    /// the contacts, as the reference's PyBullet constraint).
    #[arg(long, default_value_t = sim::SuctionStiffness::default())]
    suction_stiffness: sim::SuctionStiffness,
    /// Where the observations come from: `truth` (the simulator's poses and
    /// heightmap, with `--noise` if given) or `mapped` (each pile scanned
    /// by the simulated wrist camera and mapped: the map's heightmap, pose
    /// estimates and grasp point; the mapping quality is reported too).
    /// Both, comma-separated (`mapped,truth`): every method under each,
    /// on the piles common to all of them (rows "METHOD [PERCEPTION]").
    #[arg(long, value_delimiter = ',', default_value = "truth", value_parser = ["truth", "mapped"])]
    perception: Vec<String>,
    /// Write the summaries (with every episode) as JSON here (with
    /// `--perception mapped`, the mapping quality per pile beside it, as
    /// NAME.mapping.json).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write a bar chart (translation and velocity, mean +- 95 % interval) here (PNG).
    #[arg(long)]
    png: Option<PathBuf>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

/// The command line's progress bars for a comparison: one bar per stage.
struct Bars(std::sync::Mutex<Option<indicatif::ProgressBar>>);

impl fleet::compare::Report for Bars {
    fn begin(&self, stage: &str, n: u64) {
        *self.0.lock().unwrap_or_else(|e| e.into_inner()) = Some(progress_bar(n, stage));
    }
    fn tick(&self) {
        if let Some(pb) = &*self.0.lock().unwrap_or_else(|e| e.into_inner()) {
            pb.inc(1);
        }
    }
    fn end(&self, line: &str) {
        if let Some(pb) = self.0.lock().unwrap_or_else(|e| e.into_inner()).take() {
            pb.finish_and_clear();
        }
        eprintln!("{line}");
    }
}

pub(crate) fn eval(a: EvalArgs) -> Result<()> {
    let set = a.objects.load()?;
    let range = parse_range(&a.piles)?;
    let mut methods: Vec<Method> = Vec::new();
    for m in a.method.split(',').map(str::trim) {
        if m == "learned" {
            for dir in &a.checkpoint {
                let (net, iteration) = policy::model::load_checkpoint(dir, tch::Device::Cpu)
                    .with_context(|| format!("--checkpoint {}", dir.display()))?;
                // policies/NAME, or RUN/checkpoints: the run's name.
                let named = if dir.file_name().is_some_and(|n| n == "checkpoints") {
                    dir.parent().unwrap_or(dir)
                } else {
                    dir.as_path()
                };
                let name = named.file_name().map_or_else(
                    || dir.display().to_string(),
                    |n| n.to_string_lossy().into_owned(),
                );
                methods.push(Method::Learned {
                    label: format!("learned:{name}@{iteration}"),
                    net: Box::new(std::sync::Mutex::new(net)),
                });
            }
        } else {
            methods.push(Method::Baseline(m.parse::<Baseline>().with_context(
                || format!("--method {m}: expected naive, heuristic, rrt-connect or learned"),
            )?));
        }
    }
    // One libtorch thread per evaluation thread.
    tch::set_num_threads(1);
    let dir = a.piles_dir.clone().unwrap_or_else(|| default_cache(&set));
    let cache = PileCache::new(&dir, set, PileConfig::default())?;
    let source = PileSource::Cache(cache);
    let mut perceptions = a.perception.clone();
    perceptions.dedup();
    let mapped = perceptions.iter().any(|p| p == "mapped").then(|| {
        Arc::new(MappedPerceiver::new(
            source.object_set(),
            ScanConfig::default(),
        ))
    });
    if mapped.is_some() && a.noise {
        bail!("--noise applies to the ground-truth poses; --perception mapped has its own noise");
    }
    let cfg_for = |p: &str| EnvConfig {
        action_set: a.actions,
        noise: a.noise.then_some(NoiseConfig::EVALUATION),
        joint_speed_norm: a.joint_speed_norm,
        suction_stiffness: a.suction_stiffness,
        perception: if p == "mapped" {
            Perception(
                mapped
                    .clone()
                    .map(|m| m as Arc<dyn sim::perception::Perceiver>),
            )
        } else {
            Perception::default()
        },
        ..EnvConfig::default()
    };
    if a.valid == Some(0) {
        bail!("--valid 0: the evaluation needs at least one pile");
    }
    let pool = thread_pool(a.threads)?;
    let first = *range.first().context("--piles is empty")?;
    let piles = match a.valid {
        Some(count) => Piles::Valid { first, count },
        None => Piles::Seeds(range.clone()),
    };
    let bars = Bars(std::sync::Mutex::new(None));
    // The first perception picks the piles; the others run on those, and
    // every row is then restricted to the piles common to all.
    let mut summaries: Vec<EvalSummary> = Vec::new();
    let mut seeds: Vec<u64> = Vec::new();
    for (k, p) in perceptions.iter().enumerate() {
        let piles = if k == 0 {
            piles.clone()
        } else {
            Piles::Seeds(seeds.clone())
        };
        let Comparison {
            summaries: mut rows,
            seeds: s,
        } = compare(&methods, &source, &cfg_for(p), &piles, &pool, &bars)?;
        if perceptions.len() > 1 {
            for r in rows.iter_mut() {
                r.method = format!("{} [{p}]", r.method);
            }
        }
        summaries.extend(rows);
        seeds = s;
    }
    if perceptions.len() > 1 {
        seeds = sim::eval::restrict_to_common(&mut summaries, None);
    }
    eprintln!(
        "evaluation set: {} piles common to every method ({}..={})",
        seeds.len(),
        seeds[0],
        seeds[seeds.len() - 1]
    );
    println!(
        "Object set {}, piles {} ({}), action set {}, noise {}, perception {}\n",
        source.object_set().name(),
        match a.valid {
            Some(_) => format!("first {} common valid from {first}", seeds.len()),
            None => format!("{} common to every method", a.piles),
        },
        seeds.len(),
        a.actions,
        if a.noise { "on" } else { "off" },
        perceptions.join(", ")
    );
    print!("{}", markdown_table(&summaries));
    if let Some(vs) = heuristic_table(&summaries) {
        print!(
            "\nAgainst Heuristic, pile by pile on the same piles (method minus Heuristic, \
             mean ± 95 %; change relative to Heuristic's mean):\n\n{vs}"
        );
    }
    print!(
        "\nWhere the other objects moved (per-episode means over the same piles; \
         velocity: the peak speeds reached in each part):\n\n{}",
        phase_table(&summaries)
    );
    let quality = mapped.map(|m| {
        let mut q = m.qualities();
        q.retain(|seed, _| seeds.binary_search(seed).is_ok());
        q
    });
    if let Some(q) = &quality {
        println!(
            "\nMapping on the same {} piles:\n\n{}",
            q.len(),
            mapping_table(q)
        );
    }
    if let Some(path) = a.json {
        std::fs::write(&path, serde_json::to_string_pretty(&summaries)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("\nwrote {}", path.display());
        if let Some(q) = &quality {
            let path = path.with_extension("mapping.json");
            std::fs::write(&path, serde_json::to_string_pretty(q)?)
                .with_context(|| format!("writing {}", path.display()))?;
            println!("wrote {}", path.display());
        }
    }
    if let Some(path) = a.png {
        let bars = |f: &dyn Fn(&EvalSummary) -> (f64, f64)| summaries.iter().map(f).collect();
        // The extraction rate beside each name: a method that drops the
        // target is not safe, however little it moves the rest.
        let methods: Vec<String> = summaries
            .iter()
            .map(|s| format!("{} ({:.1} % out)", s.method, 100.0 * s.target_out_rate))
            .collect();
        fleet::plot::bar_chart(
            &path,
            &format!(
                "{} piles: mean over the piles every method completed (95 % interval)",
                summaries.first().map_or(0, |s| s.episodes)
            ),
            &methods,
            &[
                fleet::plot::Panel {
                    metric: "translation of the other objects (m)",
                    bars: bars(&|s| (s.translation.mean, s.translation.ci95)),
                },
                fleet::plot::Panel {
                    metric: "velocity of the other objects (m/s)",
                    bars: bars(&|s| (s.velocity.mean, s.velocity.ci95)),
                },
            ],
        )
        .with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// The mapping-quality table of `--perception mapped`: detection recall
/// of the visible objects, objects replaced by their model and the pose
/// errors of those (ADD(-S): ADD-S for the symmetric classes, ADD for the
/// others; then ADD and ADD-S of all), ADD(-S) of every estimated object
/// (replaced or not), identities split, seconds per pile.
fn mapping_table(q: &BTreeMap<u64, MappingQuality>) -> String {
    let sum = |f: fn(&MappingQuality) -> usize| q.values().map(f).sum::<usize>();
    let (visible, detected, mapped, replaced, split) = (
        sum(|m| m.visible),
        sum(|m| m.detected),
        sum(|m| m.mapped),
        sum(|m| m.replaced),
        sum(|m| m.split),
    );
    let add: Vec<f64> = q.values().flat_map(|m| m.add.iter().copied()).collect();
    let add_s: Vec<f64> = q.values().flat_map(|m| m.add_s.iter().copied()).collect();
    let either: Vec<f64> = q.values().flat_map(|m| m.add_or_add_s()).collect();
    let estimated: Vec<f64> = q
        .values()
        .flat_map(|m| m.estimated_add_or_add_s.iter().copied())
        .collect();
    let mean = |v: &[f64]| {
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let share = |a: usize, b: usize| 100.0 * a as f64 / b.max(1) as f64;
    let seconds = q.values().map(|m| m.seconds).sum::<f64>() / q.len().max(1) as f64;
    format!(
        "| piles | visible objects | detected (recall) | mapped objects | replaced by model | ADD(-S) of replaced (m) | ADD | ADD-S | estimated objects | their ADD(-S) (m) | objects split | mapping s/pile |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|\n\
         | {} | {visible} | {detected} ({:.1} %) | {mapped} | {replaced} ({:.1} %) | {:.4} | {:.4} | {:.4} | {} | {:.4} | {split} | {seconds:.2} |\n",
        q.len(),
        share(detected, visible),
        share(replaced, mapped),
        mean(&either),
        mean(&add),
        mean(&add_s),
        estimated.len(),
        mean(&estimated),
    )
}
