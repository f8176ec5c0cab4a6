//! `safepicking bench`: the benchmark drivers (simulator and PyBullet
//! anchor, learner, replay, policy server, fleet).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use sim::actions::ActionSetKind;
use sim::objects::{ObjectSet, ObjectSetSpec};

use crate::commands::common::*;

#[derive(Subcommand)]
pub(crate) enum BenchCommand {
    /// Pile generation, physics and episode speed of the simulator.
    Sim(BenchSimArgs),
    /// DQN update speed and action-choice latency of a Q-network.
    Learner(BenchLearnerArgs),
    /// Replay service throughput over gRPC on loopback.
    Replay(BenchReplayArgs),
    /// Act requests/s and latency of the policy server with 1 and 8 clients.
    Serve(BenchServeArgs),
    /// The training fleet: env steps/s, updates/s, policy lag, parameter latency.
    Fleet(BenchFleetArgs),
    /// Object-level mapping of one pile from the wrist camera's scan, on one thread.
    Map(BenchMapArgs),
    /// (internal) One writer process of `bench replay`.
    #[command(hide = true)]
    ReplayWriter {
        /// gRPC address of the service.
        #[arg(long, required_unless_present = "shm_service")]
        addr: Option<String>,
        /// iceoryx2 service name: write over shared memory instead.
        #[arg(long, conflicts_with = "addr")]
        shm_service: Option<String>,
        #[arg(long)]
        id: u64,
        #[arg(long)]
        episodes: u64,
    },
}

#[derive(Args)]
pub(crate) struct BenchMapArgs {
    /// The pile is generated on the built-in set.
    #[command(flatten)]
    scan: ScanArgs,
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Args)]
pub(crate) struct BenchFleetArgs {
    /// Actor counts to measure (comma-separated).
    #[arg(long, default_value = "1,2", value_delimiter = ',')]
    actors: Vec<usize>,
    /// Base experiment config (default: config/train.toml's defaults with
    /// fusion-lite, parameters published every 10 iterations, ephemeral ports).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Seconds measured per fleet size (after the learner's first update).
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Args)]
pub(crate) struct BenchServeArgs {
    /// Network variant (randomly initialised; speed does not depend on training).
    #[arg(long, default_value = "fusion")]
    model: String,
    /// Seconds per concurrency level.
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    /// Write the results as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Args)]
pub(crate) struct BenchReplayArgs {
    /// Episodes (of 5 transitions) each of the 2 writer processes inserts.
    #[arg(long, default_value_t = 1000)]
    episodes: u64,
    /// Seconds of sampling.
    #[arg(long, default_value_t = 5.0)]
    sample_seconds: f64,
    /// Write the results as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Args)]
pub(crate) struct BenchLearnerArgs {
    /// Network: fusion, fusion-lite, conv or pose.
    #[arg(long, default_value = "fusion")]
    model: qnet::ModelKind,
    /// Action set: paper (729 actions) or reference (972).
    #[arg(long, default_value = "paper")]
    actions: ActionSetKind,
    /// Batch size.
    #[arg(long, default_value_t = 128)]
    batch: usize,
    /// Timed updates (after a warm-up).
    #[arg(long, default_value_t = 5)]
    updates: usize,
    /// Fraction of terminal transitions (0: every next state is evaluated, the worst case).
    #[arg(long, default_value_t = 0.0)]
    terminal: f64,
    /// Device: auto, cpu, cuda, cuda:N.
    #[arg(long, default_value = "auto")]
    device: String,
    /// Write the results as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Args)]
pub(crate) struct BenchSimArgs {
    #[command(flatten)]
    objects: ObjectsArg,
    /// Piles generated for the pile timing.
    #[arg(long, default_value_t = 10)]
    piles: usize,
    /// Episodes timed.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// Pile cache directory for the episode timing (default as for eval).
    #[arg(long)]
    piles_dir: Option<PathBuf>,
    /// The arm-speed law of the timed episodes: `l2` (the reference's, the
    /// default) or `max` (see `safepicking eval --help`).
    #[arg(long, default_value_t = sim::JointSpeedNorm::default())]
    joint_speed_norm: sim::JointSpeedNorm,
    /// Write the results as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Also run the PyBullet anchor (scripts/pybullet_anchor.py, same meshes,
    /// same pile procedure and rest rule, same sweep) with this Python, right
    /// after, and print both side by side (`make bench` sets up .venv-bench).
    #[arg(long, value_name = "PYTHON")]
    pybullet: Option<PathBuf>,
}

pub(crate) fn bench_sim(a: BenchSimArgs) -> Result<()> {
    let set = a.objects.load()?;
    let dir = a.piles_dir.clone().unwrap_or_else(|| default_cache(&set));
    eprintln!(
        "benchmarking the simulator on one thread ({}; this takes a minute)",
        set.name()
    );
    let params = crate::bench::sim::BenchParams {
        piles: a.piles.max(1),
        episodes: a.episodes.max(1),
        joint_speed_norm: a.joint_speed_norm,
        ..Default::default()
    };
    // Checked before the long run: the anchor needs meshes and the script.
    let anchor_objects = match &a.pybullet {
        Some(_) => Some(anchor_objects(&a.objects.objects, &set)?),
        None => None,
    };
    let r = crate::bench::sim::run(&set, &dir, params)?;
    let anchor = match (&a.pybullet, anchor_objects) {
        (Some(python), Some(objects)) => Some(pybullet_anchor(python, &objects, params)?),
        _ => None,
    };
    let num = |k: &str| anchor.as_ref().and_then(|v| v[k].as_f64());
    // `faster`: how many times faster rapier is, from the two values.
    let row = |what: &str,
               ours: f64,
               theirs: Option<f64>,
               digits: usize,
               faster: Option<fn(f64, f64) -> f64>| {
        match (theirs, faster) {
            (Some(t), Some(f)) => println!(
                "| {what} | {ours:.digits$} | {t:.digits$} | {:.1}x |",
                f(ours, t)
            ),
            (Some(t), None) => println!("| {what} | {ours:.digits$} | {t:.digits$} | - |"),
            (None, _) => println!("| {what} | {ours:.digits$} | - | - |"),
        }
    };
    let time_ratio: Option<fn(f64, f64) -> f64> = Some(|ours, theirs| theirs / ours);
    let rate_ratio: Option<fn(f64, f64) -> f64> = Some(|ours, theirs| ours / theirs);
    println!("| measure | rapier (this build) | PyBullet (same run) | speed-up |");
    println!("|---|---|---|---|");
    row(
        "pile generation (s/pile)",
        r.pile_s,
        num("pile_s"),
        3,
        time_ratio,
    );
    row(
        "physics steps per pile",
        r.pile_steps,
        num("pile_steps"),
        0,
        None,
    );
    row(
        "pile generation (steps/s)",
        r.pile_steps_per_s,
        num("pile_steps_per_s"),
        0,
        rate_ratio,
    );
    row(
        "arm sweep (steps/s)",
        r.sweep_steps_per_s,
        num("sweep_steps_per_s"),
        0,
        rate_ratio,
    );
    row(
        "settled pile, all awake (steps/s)",
        r.rest_steps_per_s,
        None,
        0,
        rate_ratio,
    );
    row(
        "  its largest drift in 1 s (mm)",
        r.rest_drift_mm,
        None,
        2,
        None,
    );
    row(
        "  its deepest penetration (mm)",
        r.rest_penetration_mm,
        None,
        2,
        None,
    );
    let episode_label = format!("episode from cached pile (s, {})", r.joint_speed_norm);
    row(&episode_label, r.episode_s, None, 4, time_ratio);
    row("reset from cached pile (s)", r.reset_s, None, 4, time_ratio);
    // The rapier keys stay at the top level; the anchor's under "pybullet".
    let mut r = serde_json::to_value(&r)?;
    r["pybullet"] = anchor.unwrap_or(serde_json::Value::Null);
    if let Some(path) = a.json {
        std::fs::write(&path, serde_json::to_string_pretty(&r)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("\nwrote {}", path.display());
    }
    Ok(())
}

pub(crate) const PYBULLET_ANCHOR: &str = "scripts/pybullet_anchor.py";

/// The anchor's `--objects DIR:A,B,...` for this set: refused for the
/// built-in set, and when the script is not at hand.
pub(crate) fn anchor_objects(spec: &str, set: &ObjectSet) -> Result<String> {
    let ObjectSetSpec::Dir { dir, .. } = ObjectSetSpec::parse(spec)? else {
        bail!("the PyBullet anchor needs a mesh directory (--objects DIR[:A,B,...]), not {spec}");
    };
    anyhow::ensure!(
        Path::new(PYBULLET_ANCHOR).is_file(),
        "{PYBULLET_ANCHOR} not found: run the anchor from the repository root"
    );
    let classes: Vec<&str> = set.classes().iter().map(|c| c.name.as_str()).collect();
    Ok(format!("{}:{}", dir.display(), classes.join(",")))
}

/// Runs the PyBullet anchor with `python` on `objects`, with the same pile
/// and sweep counts; returns its JSON.
pub(crate) fn pybullet_anchor(
    python: &Path,
    objects: &str,
    params: crate::bench::sim::BenchParams,
) -> Result<serde_json::Value> {
    eprintln!(
        "running the PyBullet anchor ({} piles; several seconds per pile)",
        params.piles
    );
    let out = std::process::Command::new(python)
        .arg(PYBULLET_ANCHOR)
        .args(["--objects", objects, "--piles", &params.piles.to_string()])
        .args(["--sweeps", &params.sweeps.to_string()])
        .stderr(std::process::Stdio::inherit())
        .output()
        .with_context(|| format!("running {}", python.display()))?;
    anyhow::ensure!(
        out.status.success(),
        "the PyBullet anchor failed ({})",
        out.status
    );
    serde_json::from_slice(&out.stdout).context("reading the PyBullet anchor's JSON")
}

pub(crate) fn bench_learner(a: BenchLearnerArgs) -> Result<()> {
    if !(0.0..=1.0).contains(&a.terminal) {
        bail!("--terminal must be in [0, 1]");
    }
    if a.batch == 0 {
        bail!("--batch must be at least 1");
    }
    let device = qnet::device::parse(&a.device)?;
    eprintln!(
        "benchmarking {} ({} actions, batch {}) on {device:?} with {} threads",
        a.model,
        a.actions,
        a.batch,
        tch::get_num_threads()
    );
    let r = crate::bench::learner::run(crate::bench::learner::LearnerBenchParams {
        model: a.model,
        actions: a.actions,
        batch: a.batch,
        updates: a.updates,
        acts: 20,
        terminal_fraction: a.terminal,
        device,
    })?;
    println!("| measure | value |");
    println!("|---|---|");
    println!("| parameters | {} |", r.parameters);
    println!("| update (s) | {:.4} |", r.update_s);
    println!("| updates/s | {:.2} |", r.updates_per_s);
    println!(
        "| target max over all actions, per update (s) | {:.4} |",
        r.target_s
    );
    println!("| action choice, 1 observation (s) | {:.5} |", r.act_s);
    println!("| scoring | {} |", r.scoring);
    println!(
        "| target max, libtorch operators (s) | {:.4} |",
        r.target_libtorch_s
    );
    println!(
        "| action choice, libtorch operators (s) | {:.5} |",
        r.act_libtorch_s
    );
    println!(
        "| target max GFLOP (8 objects) / GFLOP/s fused / libtorch | {:.1} / {:.1} / {:.1} |",
        r.target_gflop, r.target_gflops, r.target_libtorch_gflops
    );
    println!(
        "| anchors: fp32 SGEMM 4096 / bf16 GEMM 1024 in libtorch (GFLOP/s) | {:.1} / {:.1} |",
        r.sgemm_gflops, r.bf16_gemm_gflops
    );
    if let Some(s) = r.target_avx2_s {
        println!("| target max, AVX2 kernels (s) | {s:.4} |");
    }
    match (r.update_bf16_s, r.target_bf16_s) {
        (Some(u), Some(t)) => {
            println!("| update, bf16 target max (s) | {u:.4} |");
            println!("| target max, bf16 on AMX (s) | {t:.4} |");
            if let (Some(a), Some(sa), Some(e)) = (
                r.bf16_greedy_agreement,
                r.bf16_scan_agreement,
                r.bf16_max_abs_error,
            ) {
                println!(
                    "| bf16 vs fp32 on this batch: greedy agreement (bf16 scan alone) / largest max error | {a:.3} ({sa:.3}) / {e:.2e} |"
                );
            }
        }
        _ => println!("| bf16 target max | not measured (needs the CPU and AMX-BF16) |"),
    }
    if let Some(path) = a.json {
        std::fs::write(&path, serde_json::to_string_pretty(&r)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("\nwrote {}", path.display());
    }
    Ok(())
}

/// Runs the 2 writer processes of `bench replay` (ids from `first_id`) with
/// `target` arguments; returns steps sent, the first writer's first insert
/// and the last writer's last one (Unix seconds; process start-up excluded).
pub(crate) fn run_writers(
    target: &[&str],
    first_id: u64,
    episodes: u64,
) -> Result<(u64, f64, f64)> {
    let exe = std::env::current_exe()?;
    let writers: Vec<_> = (first_id..first_id + 2)
        .map(|id| {
            std::process::Command::new(&exe)
                .args(["bench", "replay-writer", "--id", &id.to_string()])
                .args(target)
                .args(["--episodes", &episodes.to_string()])
                .stdout(std::process::Stdio::piped())
                .spawn()
        })
        .collect::<std::io::Result<_>>()?;
    let (mut inserted, mut first, mut last) = (0u64, f64::MAX, 0.0f64);
    for w in writers {
        let out = w.wait_with_output()?;
        if !out.status.success() {
            bail!("a writer process failed: {:?}", out.status);
        }
        let text = String::from_utf8_lossy(&out.stdout);
        let v: Vec<f64> = text
            .split_whitespace()
            .map(|x| x.parse::<f64>())
            .collect::<Result<_, _>>()
            .with_context(|| format!("writer report {text:?}"))?;
        let [n, start, end] = v[..] else {
            bail!("writer report {text:?}: expected 3 numbers");
        };
        inserted += n as u64;
        first = first.min(start);
        last = last.max(end);
    }
    Ok((inserted, first, last))
}

/// Inserts/s into an empty table and into a full one (every insert evicts,
/// as in a long run), through the writers `round` starts.
pub(crate) fn fresh_and_full(
    what: &str,
    table: &replay::table::Table,
    mut round: impl FnMut(u64) -> Result<(u64, f64)>,
) -> Result<(f64, f64)> {
    let (n, secs) = round(0)?;
    eprintln!("{what}: {n} steps into an empty table in {secs:.2} s");
    let pre = crate::bench::replay::prefill(table)?;
    eprintln!("{what}: filled the table to capacity ({pre} more steps)");
    let (m, secs2) = round(2)?;
    eprintln!("{what}: {m} steps into the full table in {secs2:.2} s");
    Ok((n as f64 / secs, m as f64 / secs2))
}

/// Inserts/s over iceoryx2: 2 writer processes publish into a table in this
/// process; timed from the first publish until the table has stored every step.
pub(crate) fn bench_replay_shm(episodes: u64) -> Result<(f64, f64)> {
    use std::sync::atomic::Ordering::Relaxed;
    let cfg = replay::shm::ShmConfig {
        service: format!("safepicking/bench-replay-{}", std::process::id()),
        ..Default::default()
    };
    let table = std::sync::Arc::new(replay::table::Table::new(
        crate::bench::replay::throughput_table(),
    )?);
    let ingest = replay::shm::ShmIngest::start(table.clone(), cfg.clone())?;
    let stats = ingest.stats();
    let rates = fresh_and_full("iceoryx2", &table, |first_id| {
        let before = stats.stored.load(Relaxed);
        let (sent, first, _) = run_writers(&["--shm-service", &cfg.service], first_id, episodes)?;
        let wait = Instant::now();
        while stats.stored.load(Relaxed) + stats.rejected.load(Relaxed) < before + sent {
            if wait.elapsed() > Duration::from_secs(60) {
                bail!("shm: steps still missing after 60 s");
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        if stats.rejected.load(Relaxed) > 0 {
            bail!("shm: {} steps were refused", stats.rejected.load(Relaxed));
        }
        // Until the last step is stored, not just published.
        Ok((sent, (crate::bench::replay::unix_now() - first).max(1e-9)))
    })?;
    ingest.stop();
    Ok(rates)
}

pub(crate) fn bench_replay(a: BenchReplayArgs) -> Result<()> {
    let server = crate::bench::replay::start_server(crate::bench::replay::throughput_table())?;
    eprintln!(
        "benchmarking the replay service on {} with 2 writer processes x {} episodes",
        server.addr, a.episodes
    );
    let (grpc_fresh, grpc_full) = fresh_and_full("gRPC", &server.table, |first_id| {
        let (n, first, last) = run_writers(&["--addr", &server.addr], first_id, a.episodes)?;
        Ok((n, (last - first).max(1e-9)))
    })?;
    let info = server.table.info();
    let bytes_per_transition = info.bytes as f64 / info.size.max(1) as f64;
    let samples_per_s = crate::bench::replay::sampler(
        &server.addr,
        128,
        Duration::from_secs_f64(a.sample_seconds),
    )?;
    drop(server);
    let (shm_fresh, shm_full) = bench_replay_shm(a.episodes)?;
    let wire = 2.0 * (128.0 * 128.0 * 5.0 + 4.0 * (120.0 + 35.0));
    let mb = |r: f64| r * wire / 1e6;
    println!("| measure | value | anchor (Reverb 0.14, this machine) |");
    println!("|---|---|---|");
    for (what, fresh, full, anchor) in [
        ("gRPC", grpc_fresh, grpc_full, "3 970 (655 MB/s)"),
        (
            "iceoryx2",
            shm_fresh,
            shm_full,
            "3 970 (655 MB/s) over gRPC",
        ),
    ] {
        println!(
            "| inserts/s, {what}, 2 writer processes, full table (evicting) | {full:.0} ({:.0} MB/s) | {anchor} |",
            mb(full)
        );
        println!(
            "| inserts/s, {what}, 2 writer processes, empty table | {fresh:.0} ({:.0} MB/s) | {anchor} |",
            mb(fresh)
        );
    }
    println!(
        "| samples/s, batches of 128 | {samples_per_s:.0} ({:.0} MB/s) | 2 210 (365 MB/s) |",
        mb(samples_per_s)
    );
    println!("| bytes stored per transition | {bytes_per_transition:.0} | goal <= 90 000 |");
    if let Some(path) = a.json {
        let v = serde_json::json!({
            "grpc_inserts_per_s": grpc_full,
            "grpc_inserts_per_s_empty_table": grpc_fresh,
            "shm_inserts_per_s": shm_full,
            "shm_inserts_per_s_empty_table": shm_fresh,
            "samples_per_s": samples_per_s,
            "bytes_per_transition": bytes_per_transition,
            "episodes_per_writer": a.episodes,
        });
        std::fs::write(&path, serde_json::to_string_pretty(&v)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("\nwrote {}", path.display());
    }
    Ok(())
}

pub(crate) fn bench_serve(a: BenchServeArgs) -> Result<()> {
    let kind: qnet::ModelKind = a.model.parse()?;
    let r = crate::bench::policy::run(kind, Duration::from_secs_f64(a.seconds))?;
    println!("| clients | Act requests/s | p50 (s) | p99 (s) | mean batch |");
    println!("|---|---|---|---|---|");
    for c in &r {
        println!(
            "| {} | {:.1} | {:.4} | {:.4} | {:.2} |",
            c.clients, c.act_rps, c.p50_s, c.p99_s, c.mean_batch
        );
    }
    if let Some(path) = a.json {
        let top = r.last().expect("two levels");
        let v = serde_json::json!({
            "model": kind.name(),
            "act_rps": top.act_rps,
            "p50_s": top.p50_s,
            "p99_s": top.p99_s,
            "by_clients": r,
        });
        std::fs::write(&path, serde_json::to_string_pretty(&v)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("\nwrote {}", path.display());
    }
    Ok(())
}

pub(crate) fn bench_map(a: BenchMapArgs) -> Result<()> {
    use rand::SeedableRng;
    let cfg = a.scan.scan_config()?;
    let set = ObjectSetSpec::Ycb7.load()?;
    let pile = sim::pile::generate_pile(&set, a.scan.seed, &sim::pile::PileConfig::default())?;
    let (world, handles) = sim::pile::spawn_pile(&set, &pile.objects, sim::pile::Spawn::Asleep);
    let colliders: Vec<_> = handles.iter().map(|h| h.1).collect();
    let classes: Vec<usize> = pile.objects.iter().map(|o| o.class as usize).collect();
    eprintln!(
        "mapping pile {} ({} objects) from {} views of {} x {} pixels on one thread",
        a.scan.seed,
        colliders.len(),
        cfg.views,
        cfg.intrinsics.width,
        cfg.intrinsics.height
    );
    let models = fleet::perception::class_models(&set, cfg.intrinsics);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.scan.seed);
    let s = fleet::perception::scan_pile(&world, &colliders, &classes, &models, &cfg, &mut rng);
    let tracked = s.identities.iter().filter(|ids| ids.len() == 1).count();
    let replaced = s.map.objects().iter().filter(|o| o.replaced).count();
    let v = serde_json::json!({
        "map_s": s.map_s,
        "pose_s": s.pose_s,
        "render_s": s.render_s,
        "views": s.views,
        "rays": s.rays,
        "rays_per_s": s.rays as f64 / s.map_s.max(1e-9),
        "objects": colliders.len(),
        "objects_mapped": s.map.objects().len(),
        "objects_with_one_identity": tracked,
        "objects_replaced": replaced,
    });
    println!("| map (s) | poses (s) | render (s) | views | rays/s | objects | mapped | one identity | replaced |");
    println!("|---|---|---|---|---|---|---|---|---|");
    println!(
        "| {:.3} | {:.3} | {:.3} | {} | {:.0} | {} | {} | {} | {} |",
        s.map_s,
        s.pose_s,
        s.render_s,
        s.views,
        v["rays_per_s"].as_f64().unwrap_or(0.0),
        colliders.len(),
        s.map.objects().len(),
        tracked,
        replaced
    );
    if let Some(path) = a.json {
        std::fs::write(&path, serde_json::to_string_pretty(&v)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

pub(crate) fn bench_fleet(a: BenchFleetArgs) -> Result<()> {
    let base = match &a.config {
        Some(p) => fleet::TrainConfig::load(p)?,
        None => {
            let mut c = fleet::TrainConfig {
                run_dir: PathBuf::from(".cache/bench-fleet"),
                ..Default::default()
            };
            c.learner.model = qnet::ModelKind::FusionLite;
            // Often enough that a short run sees parameters travel.
            c.learner.publish_every = 10;
            c.params_listen = "127.0.0.1:0".into();
            c.metrics_listen = String::new();
            c.actor_metrics_listen = String::new();
            c.metrics_every_s = 1.0;
            c.replay.listen = "127.0.0.1:0".into();
            c.replay.metrics_listen = String::new();
            c.replay.shm = Some(replay::shm::ShmConfig {
                service: format!("safepicking/bench-fleet-{}", std::process::id()),
                ..Default::default()
            });
            c.actor.pile_dir = PathBuf::from(".cache/train-piles");
            c.resolved()
        }
    };
    base.validate()?;
    install_stop_handlers()?;
    let exe = std::env::current_exe()?;
    eprintln!(
        "benchmarking the fleet ({}, batch {}, ratio {}) for {} s per size",
        base.learner.model,
        base.learner.batch,
        base.replay.table.limiter.samples_per_insert,
        a.seconds
    );
    let r = crate::bench::fleet::run(&base, &exe, &a.actors, a.seconds)?;
    println!("| actors | env steps/s | updates/s | median policy lag | param latency (s) |");
    println!("|---|---|---|---|---|");
    for l in &r {
        println!(
            "| {} | {:.2} | {:.3} | {:.1} | {:.3} ({} samples) |",
            l.actors,
            l.env_steps_per_s,
            l.updates_per_s,
            l.policy_lag,
            l.param_latency_s,
            l.param_latency_samples
        );
    }
    if let Some(path) = a.json {
        let top = r.last().expect("at least one size");
        let v = serde_json::json!({
            "env_steps_per_s": top.env_steps_per_s,
            "updates_per_s": top.updates_per_s,
            "policy_lag": top.policy_lag,
            "param_latency_s": top.param_latency_s,
            "by_actors": r,
        });
        std::fs::write(&path, serde_json::to_string_pretty(&v)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("\nwrote {}", path.display());
    }
    Ok(())
}

/// The hidden `bench replay-writer`: one writer process of `bench replay`;
/// prints "inserted start_s end_s".
pub(crate) fn bench_replay_writer(
    addr: Option<String>,
    shm_service: Option<String>,
    id: u64,
    episodes: u64,
) -> Result<()> {
    let r = match (addr, shm_service) {
        (_, Some(service)) => {
            let cfg = replay::shm::ShmConfig {
                service,
                ..Default::default()
            };
            crate::bench::replay::shm_writer(&cfg, id, episodes)?
        }
        (Some(addr), None) => crate::bench::replay::writer(&addr, id, episodes)?,
        (None, None) => bail!("--addr or --shm-service is required"),
    };
    println!("{} {} {}", r.inserted, r.start_s, r.end_s);
    Ok(())
}
