//! `safepicking eval`: the paper's Table I over methods on the same valid piles.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use fleet::compare::{compare, Comparison, Method, Piles};
use sim::actions::ActionSetKind;
use sim::baselines::Baseline;
use sim::eval::{markdown_table, EvalSummary};
use sim::observation::NoiseConfig;
use sim::pile::{PileCache, PileConfig};
use sim::{EnvConfig, PileSource};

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
    /// Write the summaries (with every episode) as JSON here.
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
    let cfg = EnvConfig {
        action_set: a.actions,
        noise: a.noise.then_some(NoiseConfig::EVALUATION),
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
    let Comparison { summaries, seeds } = compare(&methods, &source, &cfg, &piles, &pool, &bars)?;
    eprintln!(
        "evaluation set: {} piles common to every method ({}..={})",
        seeds.len(),
        seeds[0],
        seeds[seeds.len() - 1]
    );
    println!(
        "Object set {}, piles {} ({}), action set {}, noise {}\n",
        source.object_set().name(),
        match a.valid {
            Some(_) => format!("first {} common valid from {first}", seeds.len()),
            None => format!("{} common to every method", a.piles),
        },
        seeds.len(),
        a.actions,
        if a.noise { "on" } else { "off" }
    );
    print!("{}", markdown_table(&summaries));
    if let Some(path) = a.json {
        std::fs::write(&path, serde_json::to_string_pretty(&summaries)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("\nwrote {}", path.display());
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
