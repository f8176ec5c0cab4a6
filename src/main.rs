//! `safepicking`: the command-line front end. Each subcommand parses its
//! options and calls the libraries; no simulation or learning logic lives here.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use sim::actions::ActionSetKind;
use sim::baselines::Baseline;
use sim::eval::{evaluate, markdown_table, EvalSummary};
use sim::objects::{ObjectSet, ObjectSetSpec};
use sim::observation::NoiseConfig;
use sim::pile::{generate_into, PileCache, PileConfig};
use sim::{EnvConfig, PileSource};

#[derive(Parser)]
#[command(
    name = "safepicking",
    version,
    about = "SafePicking: learning safe object extraction from piles"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Pile generation and caching.
    #[command(subcommand)]
    Piles(PilesCommand),
    /// Evaluate extraction methods on unseen piles and print the paper's table.
    Eval(EvalArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// The replay-buffer service.
    #[command(subcommand)]
    Replay(ReplayCommand),
    /// Serve a trained policy over gRPC (Act, Plan, Info) for robot code.
    Serve(PolicyServeArgs),
    /// Train: the replay service and learner here, N actor processes; a
    /// progress line; Ctrl-C stops cleanly with checkpoints.
    Train(TrainArgs),
    /// The learner as its own process (deployments where the replay service
    /// and the actors run elsewhere): learns from REPLAY, publishes
    /// parameters on `params_listen`, checkpoints into RUN_DIR/checkpoints.
    Learner {
        #[command(flatten)]
        experiment: ExperimentArgs,
        /// The replay service (`http://host:port`).
        #[arg(long, env = "SAFEPICKING_REPLAY")]
        replay: String,
        /// Override `params_listen` (the parameter source's address).
        #[arg(long, env = "SAFEPICKING_PARAMS_LISTEN")]
        params_listen: Option<String>,
        /// Override `metrics_listen` ("" turns metrics off).
        #[arg(long, env = "SAFEPICKING_METRICS_LISTEN")]
        metrics_listen: Option<String>,
    },
    /// An actor process (started by `train`, or on its own in a deployment).
    Actor {
        #[command(flatten)]
        experiment: ExperimentArgs,
        /// Actor number (seeds its exploration); `auto` derives one from the
        /// host name, for replicas that share one command line.
        #[arg(long, env = "SAFEPICKING_ACTOR_ID")]
        id: String,
        /// The replay service (`http://host:port`; unused with the shm transport).
        #[arg(long, env = "SAFEPICKING_REPLAY")]
        replay: String,
        /// The learner's parameter source (`http://host:port`).
        #[arg(long, env = "SAFEPICKING_PARAMS")]
        params: String,
        /// Override `actor_metrics_listen` ("" turns metrics off).
        #[arg(long, env = "SAFEPICKING_ACTOR_METRICS_LISTEN")]
        metrics_listen: Option<String>,
        /// Exit when the parent process dies (the launcher sets this).
        #[arg(long, hide = true)]
        die_with_parent: bool,
    },
    /// The evaluation actor as its own process (deployments): follows the
    /// learner's parameters, evaluates every `eval.every`-th version on the
    /// unseen piles into RUN_DIR/eval.csv, serves `safepicking_eval_*` metrics.
    Evaluator {
        #[command(flatten)]
        experiment: ExperimentArgs,
        /// The learner's parameter source (`http://host:port`).
        #[arg(long, env = "SAFEPICKING_PARAMS")]
        params: String,
        /// Prometheus metrics address ("" to turn off).
        #[arg(
            long,
            env = "SAFEPICKING_EVAL_METRICS_LISTEN",
            default_value = "127.0.0.1:9103"
        )]
        metrics_listen: String,
    },
    /// Fault-injection soak: trains with the replay service as its own
    /// process, SIGKILLs it, actors or the launcher at random times, and
    /// reports what was lost against what was acknowledged (RUN_DIR/soak.json).
    Soak(SoakArgs),
    /// Exit 0 when URL answers an HTTP GET with 200 within 3 s (container
    /// health checks; the images carry no curl).
    #[command(hide = true)]
    Probe { url: String },
}

/// The experiment config and the overrides every fleet command takes (flags
/// or environment variables).
#[derive(Args, Clone)]
struct ExperimentArgs {
    /// Experiment config (TOML; config/train.toml documents every field).
    #[arg(long, env = "SAFEPICKING_CONFIG")]
    config: Option<PathBuf>,
    /// Override `learner.iterations`.
    #[arg(long, env = "SAFEPICKING_ITERATIONS")]
    iterations: Option<u64>,
    /// Override `run_dir`.
    #[arg(long, env = "SAFEPICKING_RUN_DIR")]
    run_dir: Option<PathBuf>,
    /// Override `transport` (`shm` or `grpc`).
    #[arg(long, env = "SAFEPICKING_TRANSPORT")]
    transport: Option<String>,
    /// Override `learner.device`.
    #[arg(long, env = "SAFEPICKING_DEVICE")]
    device: Option<String>,
}

impl ExperimentArgs {
    /// The config file (or the defaults) with the overrides applied and resolved.
    fn load(&self) -> Result<fleet::TrainConfig> {
        let mut cfg = match &self.config {
            Some(p) => fleet::TrainConfig::load(p)?,
            None => fleet::TrainConfig::default(),
        };
        if let Some(i) = self.iterations {
            cfg.learner.iterations = i;
        }
        if let Some(d) = &self.run_dir {
            cfg.run_dir = d.clone();
        }
        if let Some(t) = &self.transport {
            cfg.transport = match t.as_str() {
                "shm" => fleet::Transport::Shm,
                "grpc" => fleet::Transport::Grpc,
                other => bail!("--transport {other:?}: expected shm or grpc"),
            };
        }
        if let Some(d) = &self.device {
            cfg.learner.device = d.clone();
        }
        Ok(cfg.resolved())
    }
}

#[derive(Args)]
struct TrainArgs {
    #[command(flatten)]
    experiment: ExperimentArgs,
    /// Override `actors`.
    #[arg(long, env = "SAFEPICKING_ACTORS")]
    actors: Option<usize>,
}

#[derive(Args)]
struct PolicyServeArgs {
    /// A learner checkpoint directory, or a directory of `ckpt-*` (the newest
    /// complete one); without it and `--follow`, the shipped policies/fusion-lite.
    #[arg(long, conflicts_with = "follow")]
    checkpoint: Option<PathBuf>,
    /// Follow a learner's parameter source instead (`http://host:port`).
    #[arg(long)]
    follow: Option<String>,
    /// gRPC address (loopback unless deliberately opened).
    #[arg(long, default_value = "127.0.0.1:50061")]
    listen: String,
    /// Prometheus metrics address ("" to turn off).
    #[arg(long, default_value = "127.0.0.1:9102")]
    metrics_listen: String,
    /// File holding the bearer token callers must present.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// PEM certificate chain and key for TLS (both or neither).
    #[arg(long, requires = "tls_key_file")]
    tls_cert_file: Option<PathBuf>,
    #[arg(long, requires = "tls_cert_file")]
    tls_key_file: Option<PathBuf>,
    /// `cpu`, `cuda`, `cuda:N` or `auto`.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Most concurrent Act queries answered by one forward pass.
    #[arg(long, default_value_t = 32)]
    max_batch: usize,
    /// Seconds open connections get to finish after SIGTERM or Ctrl-C
    /// before the server stops anyway (a client holding an idle connection
    /// would otherwise keep it up).
    #[arg(long, default_value_t = 5.0)]
    shutdown_grace_s: f64,
    /// Longest a Plan may run, in seconds (DEADLINE_EXCEEDED after; a call's
    /// own shorter deadline stops it too).
    #[arg(long, default_value_t = policy::server::DEFAULT_PLAN_TIME_LIMIT.as_secs_f64())]
    plan_time_limit_s: f64,
    #[command(flatten)]
    objects: ObjectsArg,
}

#[derive(Subcommand)]
enum ReplayCommand {
    /// Serve a replay table over gRPC (metrics over HTTP; checkpoint on SIGTERM).
    Serve(ReplayServeArgs),
}

#[derive(Args)]
struct ReplayServeArgs {
    /// TOML configuration (see `--print-config` for every field and its default).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Take the configuration from an experiment config's `[replay]`
    /// section instead (what `train` runs; checkpoints default to RUN_DIR/replay).
    #[arg(long, conflicts_with = "config")]
    experiment: Option<PathBuf>,
    /// With `--experiment` (ignored otherwise): override its `transport` (`grpc` turns the
    /// iceoryx2 ingest off, `shm` on).
    #[arg(long, env = "SAFEPICKING_TRANSPORT")]
    transport: Option<String>,
    /// Override the gRPC address (`listen`).
    #[arg(long)]
    listen: Option<String>,
    /// Override the metrics address (`metrics_listen`).
    #[arg(long)]
    metrics_listen: Option<String>,
    /// Override the checkpoint directory (`checkpoint_dir`).
    #[arg(long)]
    checkpoint_dir: Option<String>,
    /// Print the resolved configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
    /// Stop (with the final checkpoint) when the parent process dies (the
    /// launcher sets this).
    #[arg(long, hide = true)]
    die_with_parent: bool,
}

#[derive(Args)]
struct SoakArgs {
    /// The fleet's experiment config: `replay_process = true`, transport
    /// grpc, a fixed `replay.listen` port.
    #[arg(long, default_value = "config/soak.toml")]
    config: PathBuf,
    #[arg(long, default_value_t = 20.0)]
    minutes: f64,
    /// Seeds the fault schedule.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Mean seconds between faults (exponentially distributed).
    #[arg(long, default_value_t = 60.0)]
    mean_fault_interval_s: f64,
    /// Relative weights of the victims: the replay service, an actor, the
    /// launcher (with the learner).
    #[arg(long, default_value = "2,2,1", value_parser = parse_weights)]
    weights: [f64; 3],
    /// Seconds between the probe's checkpoint requests.
    #[arg(long, default_value_t = 20.0)]
    probe_checkpoint_s: f64,
}

fn parse_weights(s: &str) -> std::result::Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|w| w.trim().parse::<f64>().map_err(|e| format!("{w:?}: {e}")))
        .collect::<std::result::Result<_, _>>()?;
    match v[..] {
        [a, b, c] if v.iter().all(|w| w.is_finite() && *w >= 0.0) && a + b + c > 0.0 => {
            Ok([a, b, c])
        }
        _ => Err(format!(
            "{s:?}: expected three weights >= 0 (replay, actor, launcher), not all 0"
        )),
    }
}

#[derive(Subcommand)]
enum PilesCommand {
    /// Generate piles into a directory (parallel, resumable).
    Generate(GenerateArgs),
    /// Write one pile's scene as JSON: object classes and poses, the target
    /// and grasp point the simulator chooses, and the first observation (for
    /// robot-code examples and the policy server's Plan).
    Scene(SceneArgs),
}

#[derive(Args)]
struct SceneArgs {
    /// Pile seed; the first seed from here on with a reachable grasp is used.
    #[arg(long, default_value_t = 9000)]
    seed: u64,
    /// Output file.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    objects: ObjectsArg,
}

#[derive(Subcommand)]
enum BenchCommand {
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
struct BenchFleetArgs {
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
struct BenchServeArgs {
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
struct BenchReplayArgs {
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
struct BenchLearnerArgs {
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
struct ObjectsArg {
    /// Object set: `ycb7` (built-in) or a directory of NAME/model.urdf (optionally `DIR:A,B,C`).
    #[arg(long, default_value = "ycb7")]
    objects: String,
}

impl ObjectsArg {
    fn load(&self) -> Result<ObjectSet> {
        let spec = ObjectSetSpec::parse(&self.objects)?;
        spec.load()
            .with_context(|| format!("loading object set {spec}"))
    }
}

#[derive(Args)]
struct GenerateArgs {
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

#[derive(Args)]
struct EvalArgs {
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

#[derive(Args)]
struct BenchSimArgs {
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
    /// Write the results as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Also run the PyBullet anchor (scripts/pybullet_anchor.py, same meshes,
    /// same pile procedure and rest rule, same sweep) with this Python, right
    /// after, and print both side by side (`make bench` sets up .venv-bench).
    #[arg(long, value_name = "PYTHON")]
    pybullet: Option<PathBuf>,
}

fn main() {
    let cli = Cli::parse();
    if matches!(
        cli.command,
        Command::Replay(ReplayCommand::Serve(_))
            | Command::Train(_)
            | Command::Bench(BenchCommand::Replay(_) | BenchCommand::ReplayWriter { .. })
    ) {
        reexec_with_huge_pages();
    }
    // Logs: human-readable on stderr; `SAFEPICKING_LOG_FORMAT=json` for one
    // JSON object a line (log shippers). `RUST_LOG` sets the filter.
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        // iceoryx2 warns that it runs on its built-in defaults.
        .unwrap_or_else(|_| "info,iceoryx2_bb_loggers=error".into());
    let fmt = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    if std::env::var("SAFEPICKING_LOG_FORMAT").is_ok_and(|v| v == "json") {
        fmt.json().init();
    } else {
        fmt.init();
    }
    if let Err(e) = run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

/// glibc reads its tunables only when a program starts, so processes that
/// move gigabytes of observations re-execute themselves once with
/// `glibc.malloc.hugetlb=1`: malloc then asks for transparent huge pages,
/// and the kernel's clearing of fresh 4 KiB pages, which was most of the
/// replay service's time, shrinks (BENCHMARKS.md, replay section).
/// `SAFEPICKING_HUGEPAGES=0` turns this off; other tunables are kept.
fn reexec_with_huge_pages() {
    use std::os::unix::process::CommandExt;
    const TUNABLE: &str = "glibc.malloc.hugetlb=1";
    let current = std::env::var("GLIBC_TUNABLES").unwrap_or_default();
    if current.contains("glibc.malloc.hugetlb")
        || std::env::var("SAFEPICKING_HUGEPAGES").is_ok_and(|v| v == "0")
    {
        return;
    }
    let Ok(exe) = std::env::current_exe() else {
        return;
    };
    let tunables = if current.is_empty() {
        TUNABLE.to_string()
    } else {
        format!("{current}:{TUNABLE}")
    };
    let mut args = std::env::args_os();
    let mut cmd = std::process::Command::new(exe);
    if let Some(arg0) = args.next() {
        cmd.arg0(arg0);
    }
    // `exec` returns only if it failed; then go on without huge pages.
    let err = cmd.args(args).env("GLIBC_TUNABLES", tunables).exec();
    eprintln!("note: could not re-execute with huge pages ({err}); continuing without");
}

fn run(cli: Cli) -> Result<()> {
    // A misspelt SAFEPICKING_SCORING is an error here, not a warning later.
    qnet::Scoring::from_env()?;
    match cli.command {
        Command::Piles(PilesCommand::Generate(a)) => piles_generate(a),
        Command::Piles(PilesCommand::Scene(a)) => piles_scene(a),
        Command::Eval(a) => eval(a),
        Command::Bench(BenchCommand::Sim(a)) => bench_sim(a),
        Command::Bench(BenchCommand::Learner(a)) => bench_learner(a),
        Command::Replay(ReplayCommand::Serve(a)) => replay_serve(a),
        Command::Serve(a) => policy_serve(a),
        Command::Train(a) => train(a),
        Command::Soak(a) => soak(a),
        Command::Learner {
            experiment,
            replay,
            params_listen,
            metrics_listen,
        } => {
            let mut cfg = experiment.load()?;
            if let Some(l) = params_listen {
                cfg.params_listen = l;
            }
            if let Some(l) = metrics_listen {
                cfg.metrics_listen = l;
            }
            install_stop_handlers();
            let st = fleet::learner_process(&cfg, &replay, &STOP)?;
            eprintln!("learner stopped at iteration {}", st.iteration);
            Ok(())
        }
        Command::Actor {
            experiment,
            id,
            replay,
            params,
            metrics_listen,
            die_with_parent,
        } => {
            let mut cfg = experiment.load()?;
            if let Some(l) = metrics_listen {
                cfg.actor_metrics_listen = l;
            }
            cfg.validate()?;
            let id = actor_id(&id)?;
            install_stop_handlers();
            if die_with_parent {
                // An actor never outlives its launcher (even one killed with SIGKILL).
                die_with_parent_process()?;
            }
            fleet::actor_process(&cfg, id, &replay, &params, &STOP)?;
            Ok(())
        }
        Command::Evaluator {
            experiment,
            params,
            metrics_listen,
        } => {
            let cfg = experiment.load()?;
            cfg.validate()?;
            install_stop_handlers();
            fleet::evaluator_process(&cfg, &params, &metrics_listen, &STOP)?;
            Ok(())
        }
        Command::Probe { url } => probe(&url),
        Command::Bench(BenchCommand::Serve(a)) => bench_serve(a),
        Command::Bench(BenchCommand::Fleet(a)) => bench_fleet(a),
        Command::Bench(BenchCommand::Replay(a)) => bench_replay(a),
        Command::Bench(BenchCommand::ReplayWriter {
            addr,
            shm_service,
            id,
            episodes,
        }) => {
            let r = match (addr, shm_service) {
                (_, Some(service)) => {
                    let cfg = replay::shm::ShmConfig {
                        service,
                        ..Default::default()
                    };
                    replay::bench::shm_writer(&cfg, id, episodes)?
                }
                (Some(addr), None) => replay::bench::writer(&addr, id, episodes)?,
                (None, None) => bail!("--addr or --shm-service is required"),
            };
            println!("{} {} {}", r.inserted, r.start_s, r.end_s);
            Ok(())
        }
    }
}

fn thread_pool(threads: Option<usize>) -> Result<rayon::ThreadPool> {
    let mut b = rayon::ThreadPoolBuilder::new();
    if let Some(n) = threads {
        if n == 0 {
            bail!("--threads must be at least 1");
        }
        b = b.num_threads(n);
    }
    Ok(b.build()?)
}

fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template(&format!(
            "{what} {{bar:40}} {{pos}}/{{len}} [{{elapsed_precise}} < {{eta_precise}}] {{per_sec}}"
        ))
        .expect("valid template"),
    );
    pb
}

/// `START..END` (end exclusive) as a list of seeds.
fn parse_range(s: &str) -> Result<Vec<u64>> {
    let (a, b) = s.split_once("..").with_context(|| {
        format!("pile range {s:?}: expected START..END, for example 9000..9600")
    })?;
    let a: u64 = a
        .trim()
        .parse()
        .with_context(|| format!("pile range {s:?}: bad start"))?;
    let b: u64 = b
        .trim()
        .parse()
        .with_context(|| format!("pile range {s:?}: bad end"))?;
    if b <= a {
        bail!("pile range {s:?} is empty");
    }
    if b > sim::pile::MAX_SEED {
        bail!(
            "pile range {s:?} out of range: seeds must be below {}",
            sim::pile::MAX_SEED
        );
    }
    Ok((a..b).collect())
}

fn default_cache(set: &ObjectSet) -> PathBuf {
    let fp = sim::pile::pile_fingerprint(set, &PileConfig::default());
    Path::new(".cache/piles").join(format!("{fp:016x}"))
}

fn piles_generate(a: GenerateArgs) -> Result<()> {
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

/// One row of `eval`.
enum EvalMethod {
    Baseline(Baseline),
    Learned {
        label: String,
        net: Box<std::sync::Mutex<qnet::QNet>>,
    },
}

fn eval(a: EvalArgs) -> Result<()> {
    let set = a.objects.load()?;
    let range = parse_range(&a.piles)?;
    let mut methods: Vec<EvalMethod> = Vec::new();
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
                methods.push(EvalMethod::Learned {
                    label: format!("learned:{name}@{iteration}"),
                    net: Box::new(std::sync::Mutex::new(net)),
                });
            }
        } else {
            methods.push(EvalMethod::Baseline(m.parse::<Baseline>().with_context(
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
    let find_valid = |from: u64, n: usize| -> Result<Vec<u64>> {
        let pb = progress_bar(n as u64, "valid piles");
        let s = pool.install(|| sim::eval::valid_seeds(&source, &cfg, from, n, &|| pb.inc(1)))?;
        pb.finish_and_clear();
        Ok(s)
    };
    let mut batch = match a.valid {
        Some(n) => find_valid(first, n)?,
        None => range.clone(),
    };
    // Every method runs on the same piles; a pile on which one of them gives
    // no episode (a motion timeout, say) is left out of every method's
    // means, and with --valid more piles are drawn until N are common.
    let mut summaries: Vec<EvalSummary> = Vec::new();
    let mut tried = 0usize;
    loop {
        for (i, m) in methods.iter().enumerate() {
            let name = match m {
                EvalMethod::Baseline(b) => b.to_string(),
                EvalMethod::Learned { label, .. } => label.clone(),
            };
            let pb = progress_bar(batch.len() as u64, &format!("{name:>11}"));
            let s = pool.install(|| {
                evaluate(
                    &name,
                    &source,
                    &cfg,
                    &batch,
                    |env, seed| match m {
                        EvalMethod::Baseline(b) => b.run(env, seed),
                        EvalMethod::Learned { net, .. } => {
                            fleet::eval::greedy_episode(env, seed, net)
                        }
                    },
                    &|| pb.inc(1),
                )
            })?;
            pb.finish_and_clear();
            eprintln!(
                "{name}: {} piles in {:.1} s ({:.3} s per episode)",
                batch.len(),
                s.seconds,
                s.seconds_per_episode
            );
            match summaries.get_mut(i) {
                Some(earlier) => earlier.merge(s),
                None => summaries.push(s),
            }
        }
        tried += batch.len();
        let common = sim::eval::common_seeds(&summaries).len();
        let Some(n) = a.valid else { break };
        if common >= n || tried > 4 * n + 100 {
            break;
        }
        let last = *batch.last().expect("non-empty batch");
        eprintln!("{common} of {n} piles common to every method; evaluating more");
        batch = find_valid(last + 1, n - common)?;
    }
    let seeds = sim::eval::restrict_to_common(&mut summaries, a.valid);
    if seeds.is_empty() {
        anyhow::bail!("no pile gave an episode for every method");
    }
    if let Some(n) = a.valid {
        if seeds.len() < n {
            eprintln!(
                "warning: only {} piles are common to every method (asked for {n})",
                seeds.len()
            );
        }
    }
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
        let panel = |f: &dyn Fn(&EvalSummary) -> (f64, f64)| summaries.iter().map(f).collect();
        fleet::plot::bar_chart(
            &path,
            &[
                panel(&|s| (s.translation.mean, s.translation.ci95)),
                panel(&|s| (s.velocity.mean, s.velocity.ci95)),
            ],
        )
        .with_context(|| format!("writing {}", path.display()))?;
        let legend: Vec<String> = summaries
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let [r, g, b] = fleet::plot::PALETTE[i % fleet::plot::PALETTE.len()];
                format!("{} #{r:02x}{g:02x}{b:02x}", s.method)
            })
            .collect();
        println!(
            "wrote {} (left: translation (m), right: velocity (m/s); bars: {})",
            path.display(),
            legend.join(", ")
        );
    }
    Ok(())
}

fn bench_sim(a: BenchSimArgs) -> Result<()> {
    let set = a.objects.load()?;
    let dir = a.piles_dir.clone().unwrap_or_else(|| default_cache(&set));
    eprintln!(
        "benchmarking the simulator on one thread ({}; this takes a minute)",
        set.name()
    );
    let params = sim::bench::BenchParams {
        piles: a.piles.max(1),
        episodes: a.episodes.max(1),
        ..Default::default()
    };
    // Checked before the long run: the anchor needs meshes and the script.
    let anchor_objects = match &a.pybullet {
        Some(_) => Some(anchor_objects(&a.objects.objects, &set)?),
        None => None,
    };
    let r = sim::bench::run(&set, &dir, params)?;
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
    row(
        "episode from cached pile (s)",
        r.episode_s,
        None,
        4,
        time_ratio,
    );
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

const PYBULLET_ANCHOR: &str = "scripts/pybullet_anchor.py";

/// The anchor's `--objects DIR:A,B,...` for this set: refused for the
/// built-in set, and when the script is not at hand.
fn anchor_objects(spec: &str, set: &ObjectSet) -> Result<String> {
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
fn pybullet_anchor(
    python: &Path,
    objects: &str,
    params: sim::bench::BenchParams,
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

fn bench_learner(a: BenchLearnerArgs) -> Result<()> {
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
    let r = learner::bench::run(learner::bench::LearnerBenchParams {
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
    if let Some(path) = a.json {
        std::fs::write(&path, serde_json::to_string_pretty(&r)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("\nwrote {}", path.display());
    }
    Ok(())
}

/// Asks the kernel for a SIGTERM when the parent process dies (even by
/// SIGKILL); an error when it is already gone.
fn die_with_parent_process() -> Result<()> {
    // SAFETY: prctl with PR_SET_PDEATHSIG only sets a flag of this process.
    unsafe {
        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
    }
    if std::os::unix::process::parent_id() == 1 {
        bail!("the launcher is gone");
    }
    Ok(())
}

fn soak(a: SoakArgs) -> Result<()> {
    if !(a.minutes > 0.0 && a.minutes <= 7.0 * 24.0 * 60.0) {
        bail!("--minutes {} must be in (0, 10080]", a.minutes);
    }
    if !(a.mean_fault_interval_s > 0.0 && a.mean_fault_interval_s <= 86_400.0) {
        bail!(
            "--mean-fault-interval-s {} must be in (0, 86400]",
            a.mean_fault_interval_s
        );
    }
    install_stop_handlers();
    let cfg = fleet::soak::SoakConfig {
        duration: std::time::Duration::from_secs_f64(a.minutes * 60.0),
        seed: a.seed,
        mean_fault_interval: std::time::Duration::from_secs_f64(a.mean_fault_interval_s),
        weights: a.weights,
        probe_checkpoint_s: a.probe_checkpoint_s,
        ..fleet::soak::SoakConfig::default()
    };
    let exe = std::env::current_exe()?;
    eprintln!(
        "soak of {} for {} min, a fault every {} s on average (seed {}); Ctrl-C stops early",
        a.config.display(),
        a.minutes,
        a.mean_fault_interval_s,
        a.seed
    );
    let report = fleet::soak::soak(&a.config, &exe, &cfg, &STOP, |line| eprintln!("{line}"))?;
    println!("{}", report.summary());
    if report.covered_lost > 0 {
        bail!(
            "{} acknowledged steps that a checkpoint covered were lost",
            report.covered_lost
        );
    }
    Ok(())
}

fn replay_serve(a: ReplayServeArgs) -> Result<()> {
    use replay::grpc::runner::{run, ServeConfig};
    if a.die_with_parent {
        die_with_parent_process()?;
    }
    let mut cfg: ServeConfig = match (&a.config, &a.experiment) {
        (_, Some(p)) => {
            let e = ExperimentArgs {
                config: Some(p.clone()),
                iterations: None,
                run_dir: None,
                transport: a.transport.clone(),
                device: None,
            }
            .load()?;
            e.validate()?;
            let mut r = e.replay;
            if r.checkpoint_dir.is_empty() {
                r.checkpoint_dir = e.run_dir.join("replay").display().to_string();
            }
            r
        }
        (Some(p), None) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str(&text)
                .with_context(|| format!("invalid configuration {}", p.display()))?
        }
        (None, None) => ServeConfig::default(),
    };
    if let Some(v) = a.listen {
        cfg.listen = v;
    }
    if let Some(v) = a.metrics_listen {
        cfg.metrics_listen = v;
    }
    if let Some(v) = a.checkpoint_dir {
        cfg.checkpoint_dir = v;
    }
    cfg.validate()?;
    if a.print_config {
        print!("{}", toml::to_string(&cfg)?);
        return Ok(());
    }
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async move {
        let grpc = tokio::net::TcpListener::bind(&cfg.listen)
            .await
            .with_context(|| format!("binding {}", cfg.listen))?;
        let metrics = if cfg.metrics_listen.is_empty() {
            None
        } else {
            Some(
                tokio::net::TcpListener::bind(&cfg.metrics_listen)
                    .await
                    .with_context(|| format!("binding {}", cfg.metrics_listen))?,
            )
        };
        let local = grpc.local_addr()?;
        let metrics_addr = metrics.as_ref().map(|m| m.local_addr()).transpose()?;
        let (no_token, no_tls) = (cfg.token_file.is_empty(), cfg.tls_cert_file.is_empty());
        // Announced once the table is restored, so clients that wait for this
        // line never reach a service still loading its checkpoint.
        let ready = move || {
            println!("replay listening on {local}");
            if !local.ip().is_loopback() && no_token {
                eprintln!(
                    "warning: {local} is reachable from the network and no token_file is set: \
                     anyone who can connect can insert into or drain the buffer"
                );
            }
            if !local.ip().is_loopback() && no_tls {
                eprintln!(
                    "warning: {local} is reachable from the network without TLS (tls_cert_file)"
                );
            }
            if let Some(m) = metrics_addr {
                println!("metrics on http://{m}/metrics");
            }
        };
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        let shutdown = async move {
            tokio::select! {
                _ = term.recv() => {}
                _ = tokio::signal::ctrl_c() => {}
            }
            eprintln!("shutting down: finishing requests and writing a checkpoint");
        };
        if let Some(p) = run(cfg, grpc, metrics, shutdown, ready).await? {
            println!("final checkpoint {}", p.display());
        }
        Ok(())
    })
}

/// Runs the 2 writer processes of `bench replay` (ids from `first_id`) with
/// `target` arguments; returns steps sent, the first writer's first insert
/// and the last writer's last one (Unix seconds; process start-up excluded).
fn run_writers(target: &[&str], first_id: u64, episodes: u64) -> Result<(u64, f64, f64)> {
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
fn fresh_and_full(
    what: &str,
    table: &replay::table::Table,
    mut round: impl FnMut(u64) -> Result<(u64, f64)>,
) -> Result<(f64, f64)> {
    let (n, secs) = round(0)?;
    eprintln!("{what}: {n} steps into an empty table in {secs:.2} s");
    let pre = replay::bench::prefill(table)?;
    eprintln!("{what}: filled the table to capacity ({pre} more steps)");
    let (m, secs2) = round(2)?;
    eprintln!("{what}: {m} steps into the full table in {secs2:.2} s");
    Ok((n as f64 / secs, m as f64 / secs2))
}

/// Inserts/s over iceoryx2: 2 writer processes publish into a table in this
/// process; timed from the first publish until the table has stored every step.
fn bench_replay_shm(episodes: u64) -> Result<(f64, f64)> {
    use std::sync::atomic::Ordering::Relaxed;
    let cfg = replay::shm::ShmConfig {
        service: format!("safepicking/bench-replay-{}", std::process::id()),
        ..Default::default()
    };
    let table = std::sync::Arc::new(replay::table::Table::new(replay::bench::throughput_table())?);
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
        Ok((sent, (replay::bench::unix_now() - first).max(1e-9)))
    })?;
    ingest.stop();
    Ok(rates)
}

fn bench_replay(a: BenchReplayArgs) -> Result<()> {
    let server = replay::bench::start_server(replay::bench::throughput_table())?;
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
    let samples_per_s =
        replay::bench::sampler(&server.addr, 128, Duration::from_secs_f64(a.sample_seconds))?;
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

fn read_token(path: &Option<PathBuf>) -> Result<Option<String>> {
    let Some(p) = path else { return Ok(None) };
    let t = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    let t = t.trim().to_string();
    if t.is_empty() {
        bail!("token file {} is empty", p.display());
    }
    Ok(Some(t))
}

fn policy_serve(a: PolicyServeArgs) -> Result<()> {
    if !(a.shutdown_grace_s >= 0.0 && a.shutdown_grace_s <= replay::grpc::runner::MAX_WAIT_S) {
        bail!(
            "--shutdown-grace-s {} must be in [0, {}] s",
            a.shutdown_grace_s,
            replay::grpc::runner::MAX_WAIT_S
        );
    }
    let grace = std::time::Duration::from_secs_f64(a.shutdown_grace_s);
    if !(a.plan_time_limit_s > 0.0 && a.plan_time_limit_s <= replay::grpc::runner::MAX_WAIT_S) {
        bail!(
            "--plan-time-limit-s {} must be in (0, {}] s",
            a.plan_time_limit_s,
            replay::grpc::runner::MAX_WAIT_S
        );
    }
    let tls = match (&a.tls_cert_file, &a.tls_key_file) {
        (Some(c), Some(k)) => Some(replay::grpc::server::TlsIdentity {
            cert_pem: std::fs::read(c).with_context(|| format!("reading {}", c.display()))?,
            key_pem: std::fs::read(k).with_context(|| format!("reading {}", k.display()))?,
        }),
        _ => None,
    };
    let source = match (a.checkpoint, a.follow) {
        (Some(p), _) => policy::run::Source::Checkpoint(p),
        (None, Some(addr)) => policy::run::Source::Follow(addr),
        (None, None) => policy::run::Source::Checkpoint(PathBuf::from("policies/fusion-lite")),
    };
    let opts = policy::run::ServeOptions {
        source,
        device: qnet::device::parse(&a.device)?,
        max_batch: a.max_batch.max(1),
        service: policy::server::PolicyConfig {
            token: read_token(&a.token_file)?,
            tls,
            max_message_bytes: 16 << 20,
            objects: a.objects.load()?,
            env: sim::EnvConfig::default(),
            plan_time_limit: std::time::Duration::from_secs_f64(a.plan_time_limit_s),
        },
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let grpc = tokio::net::TcpListener::bind(&a.listen)
            .await
            .with_context(|| format!("binding {}", a.listen))?;
        let metrics = if a.metrics_listen.is_empty() {
            None
        } else {
            Some(
                tokio::net::TcpListener::bind(&a.metrics_listen)
                    .await
                    .with_context(|| format!("binding {}", a.metrics_listen))?,
            )
        };
        let local = grpc.local_addr()?;
        if !local.ip().is_loopback() && opts.service.token.is_none() {
            eprintln!("warning: {local} is reachable from the network and no --token-file is set");
        }
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        let shutdown = async move {
            tokio::select! {
                _ = term.recv() => {}
                _ = tokio::signal::ctrl_c() => {}
            }
            eprintln!("shutting down");
        };
        // Load first (a bad checkpoint fails here), then announce the ports.
        let worker = policy::run::start_worker(&opts).await?;
        println!("policy listening on {local}");
        if let Some(m) = &metrics {
            println!("metrics on http://{}/metrics", m.local_addr()?);
        }
        policy::run::run(worker, opts.service, grpc, metrics, shutdown, grace).await?;
        Ok(())
    })
}

fn bench_serve(a: BenchServeArgs) -> Result<()> {
    let kind: qnet::ModelKind = a.model.parse()?;
    let r = policy::bench::run(kind, Duration::from_secs_f64(a.seconds))?;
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

fn piles_scene(a: SceneArgs) -> Result<()> {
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
    let n = 128 * 128;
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
        "observation": {
            "grasp_xy": obs.grasp_xy,
            "heights": &obs.heightmap[..n],
            "target_mask": obs.heightmap[n..].iter().map(|v| u8::from(*v > 0.5)).collect::<Vec<_>>(),
            "objects": obs.objects,
            "object_mask": obs.object_mask,
            "ee_history": obs.ee_history,
        },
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

/// Set by SIGINT / SIGTERM (see [`install_stop_handlers`]).
static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

extern "C" fn on_stop_signal(_: libc::c_int) {
    STOP.store(true, std::sync::atomic::Ordering::SeqCst);
}

/// Makes SIGINT and SIGTERM set [`STOP`] (the loops stop cleanly).
fn install_stop_handlers() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(
            libc::SIGINT,
            on_stop_signal as *const () as libc::sighandler_t,
        );
        libc::signal(
            libc::SIGTERM,
            on_stop_signal as *const () as libc::sighandler_t,
        );
    }
}

/// `--id`: a number, or `auto` (a hash of the host name: container replicas
/// get distinct ids from one command line).
fn actor_id(id: &str) -> Result<u64> {
    if id != "auto" {
        return id
            .parse()
            .with_context(|| format!("--id {id:?}: expected a number or auto"));
    }
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .context("reading the host name for --id auto")?;
    // FNV-1a, kept small so that seeds stay readable.
    let h = host.trim().bytes().fold(0xcbf29ce484222325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100000001b3)
    });
    let id = h % 1_000_000;
    eprintln!("actor id {id} (from host name {:?})", host.trim());
    Ok(id)
}

/// `probe URL`: an HTTP/1.0 GET of a plain `http://host:port/path`; Ok when
/// the status is 200 within 3 s.
fn probe(url: &str) -> Result<()> {
    use std::io::{Read, Write};
    let rest = url
        .strip_prefix("http://")
        .with_context(|| format!("{url}: expected http://host:port/path"))?;
    let (host, path) = rest.split_once('/').unwrap_or((rest, ""));
    let addr = std::net::ToSocketAddrs::to_socket_addrs(host)
        .with_context(|| format!("resolving {host}"))?
        .next()
        .with_context(|| format!("{host} has no address"))?;
    let timeout = Duration::from_secs(3);
    let mut s = std::net::TcpStream::connect_timeout(&addr, timeout)
        .with_context(|| format!("connecting to {host}"))?;
    s.set_read_timeout(Some(timeout))?;
    s.set_write_timeout(Some(timeout))?;
    write!(s, "GET /{path} HTTP/1.0\r\nHost: {host}\r\n\r\n")?;
    let mut head = [0u8; 12];
    s.read_exact(&mut head)
        .with_context(|| format!("reading the answer of {url}"))?;
    let line = String::from_utf8_lossy(&head);
    if !line.starts_with("HTTP/1.") || &line[9..12] != "200" {
        bail!("{url} answered {line:?}");
    }
    Ok(())
}

fn train(a: TrainArgs) -> Result<()> {
    let mut cfg = a.experiment.load()?;
    if let Some(n) = a.actors {
        cfg.actors = n;
    }
    cfg.validate()?;
    install_stop_handlers();
    let exe = std::env::current_exe()?;
    eprintln!(
        "training {} ({} actors over {:?}) into {}; Ctrl-C stops with checkpoints",
        cfg.learner.model,
        cfg.actors,
        cfg.transport,
        cfg.run_dir.display()
    );
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let p = fleet::train(&cfg, &exe, &STOP, |p| {
        if tty {
            eprint!("\r\x1b[2K{}", p.line());
        } else {
            eprintln!("{}", p.line());
        }
    })?;
    if tty {
        eprintln!();
    }
    println!("{}", p.line());
    println!(
        "run directory {}: config.toml, checkpoints/ (iteration {}), replay/, metrics.csv, eval.csv, plot-*.png",
        cfg.run_dir.display(),
        p.learner.iteration
    );
    Ok(())
}

fn bench_fleet(a: BenchFleetArgs) -> Result<()> {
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
    install_stop_handlers();
    let exe = std::env::current_exe()?;
    eprintln!(
        "benchmarking the fleet ({}, batch {}, ratio {}) for {} s per size",
        base.learner.model,
        base.learner.batch,
        base.replay.table.limiter.samples_per_insert,
        a.seconds
    );
    let r = fleet::bench::run(&base, &exe, &a.actors, a.seconds)?;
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
