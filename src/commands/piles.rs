//! `safepicking piles`: generate and cache piles, and write a pile's scene
//! for the policy server.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use sim::pile::{generate_into, PileCache, PileConfig};

use crate::commands::common::*;

#[derive(Subcommand)]
pub(crate) enum PilesCommand {
    /// Generate piles into a directory (parallel, resumable).
    Generate(GenerateArgs),
    /// Write one pile's scene as JSON: object classes and poses, the target
    /// and grasp point the simulator chooses, and the first observation (for
    /// robot-code examples and the policy server's Plan).
    Scene(SceneArgs),
}

#[derive(Args)]
pub(crate) struct SceneArgs {
    /// Pile seed; the first seed from here on with a reachable grasp is used.
    #[arg(long, default_value_t = 9000)]
    seed: u64,
    /// Output file.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    objects: ObjectsArg,
}

#[derive(Args)]
pub(crate) struct GenerateArgs {
    /// First seed.
    #[arg(long, default_value_t = 0)]
    first: u64,
    /// Number of seeds.
    #[arg(long, default_value_t = 10_000)]
    count: u64,
    /// Output directory (created; existing valid piles are kept).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    objects: ObjectsArg,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

pub(crate) fn piles_generate(a: GenerateArgs) -> Result<()> {
    let set = a.objects.load()?;
    let seeds: Vec<u64> = (a.first..a.first.saturating_add(a.count)).collect();
    if let Some(last) = seeds.last() {
        sim::pile::check_seed(*last)?;
    }
    let cache = PileCache::new(&a.out, set, PileConfig::default())?;
    let pool = thread_pool(a.threads)?;
    let pb = progress_bar(seeds.len() as u64, "piles");
    let t = Instant::now();
    let report = pool.install(|| generate_into(&cache, &seeds, &|| pb.inc(1)))?;
    pb.finish_and_clear();
    let secs = t.elapsed().as_secs_f64();
    println!(
        "{} generated, {} already present, {} failed in {:.1} s ({} threads) -> {}",
        report.generated,
        report.skipped,
        report.failed.len(),
        secs,
        pool.current_num_threads(),
        a.out.display()
    );
    if report.generated > 0 {
        println!(
            "mean {:.0} physics steps per pile, {:.3} s per pile per thread",
            report.physics_steps as f64 / report.generated as f64,
            secs * pool.current_num_threads() as f64 / report.generated as f64
        );
    }
    for (seed, why) in &report.failed {
        eprintln!("seed {seed}: {why}");
    }
    if !report.failed.is_empty() {
        bail!("{} piles could not be generated", report.failed.len());
    }
    Ok(())
}

pub(crate) fn piles_scene(a: SceneArgs) -> Result<()> {
    use sim::Environment;
    let set = a.objects.load()?;
    let pcfg = sim::pile::PileConfig::default();
    let mut env = sim::PickingEnv::new(
        sim::PileSource::Generate(set.clone(), pcfg.clone()),
        sim::EnvConfig::default(),
    )?;
    let mut found = None;
    for seed in a.seed..a.seed + 100 {
        match env.reset(seed) {
            Ok(obs) => {
                found = Some((seed, obs));
                break;
            }
            Err(e) => eprintln!("pile {seed}: {e}; trying the next"),
        }
    }
    let Some((seed, obs)) = found else {
        bail!(
            "no pile from {} to {} has a reachable grasp",
            a.seed,
            a.seed + 99
        );
    };
    let info = env.episode_info().context("episode started")?;
    let tool = env.tool_pose().context("episode started")?;
    let pile = sim::pile::generate_pile(&set, seed, &pcfg)?;
    let v = serde_json::json!({
        "seed": seed,
        "object_set": set.name(),
        "classes": set.classes().iter().map(|c| c.name.clone()).collect::<Vec<_>>(),
        "objects": pile.objects.iter().map(|o| serde_json::json!({
            "class": o.class,
            "pose": [o.position[0], o.position[1], o.position[2],
                     o.rotation[0], o.rotation[1], o.rotation[2], o.rotation[3]],
        })).collect::<Vec<_>>(),
        "target": info.target,
        "grasp": [tool.translation.x, tool.translation.y, tool.translation.z],
        "observation": obs.to_json(),
    });
    std::fs::write(&a.out, serde_json::to_string(&v)?)
        .with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "pile {seed}: target {} of {} objects -> {}",
        info.target,
        pile.objects.len(),
        a.out.display()
    );
    Ok(())
}
