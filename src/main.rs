//! `safepicking`: the command-line front end. Each subcommand parses its
//! options and calls the libraries; no simulation or learning logic lives here.

use anyhow::Result;
use clap::{Parser, Subcommand};

mod bench;
mod commands;

use commands::bench::*;
use commands::common::*;
use commands::eval::*;
use commands::map::*;
use commands::piles::*;
use commands::policy_serve::*;
use commands::processes::*;
use commands::replay_serve::*;
use commands::robot::*;
use commands::train::*;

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
    /// Scan one pile with the simulated wrist camera, map it (objects,
    /// poses, heightmap) and show what was found against the truth.
    Map(MapArgs),
    /// One extraction attempt on a Franka arm: plan on the estimated scene
    /// with the policy, check, and with --execute run it (a dry run by
    /// default); writes the attempt's record.
    Robot(RobotArgs),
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
    Learner(LearnerArgs),
    /// An actor process (started by `train`, or on its own in a deployment).
    Actor(ActorArgs),
    /// The evaluation actor as its own process (deployments): follows the
    /// learner's parameters, evaluates every `eval.every`-th version on the
    /// unseen piles into RUN_DIR/eval.csv, serves `safepicking_eval_*` metrics.
    Evaluator(EvaluatorArgs),
    /// The evaluation actor's learning curves of several runs in one chart
    /// (seeds or networks side by side).
    Curves(CurvesArgs),
    /// Fault-injection soak: trains with the replay service as its own
    /// process, SIGKILLs it, actors or the launcher at random times, and
    /// reports what was lost against what was acknowledged (RUN_DIR/soak.json).
    Soak(SoakArgs),
    /// Exit 0 when URL answers an HTTP GET with 200 within 3 s (container
    /// health checks; the images carry no curl).
    #[command(hide = true)]
    Probe { url: String },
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

fn run(cli: Cli) -> Result<()> {
    // A misspelt SAFEPICKING_SCORING is an error here, not a warning later.
    qnet::Scoring::from_env()?;
    match cli.command {
        Command::Piles(PilesCommand::Generate(a)) => piles_generate(a),
        Command::Piles(PilesCommand::Scene(a)) => piles_scene(a),
        Command::Eval(a) => eval(a),
        Command::Curves(a) => curves(a),
        Command::Map(a) => map(a),
        Command::Robot(a) => robot(a),
        Command::Bench(BenchCommand::Sim(a)) => bench_sim(a),
        Command::Bench(BenchCommand::Learner(a)) => bench_learner(a),
        Command::Replay(ReplayCommand::Serve(a)) => replay_serve(a),
        Command::Serve(a) => policy_serve(a),
        Command::Train(a) => train(a),
        Command::Soak(a) => soak(a),
        Command::Learner(a) => run_learner(a),
        Command::Actor(a) => run_actor(a),
        Command::Evaluator(a) => run_evaluator(a),
        Command::Probe { url } => probe(&url),
        Command::Bench(BenchCommand::Serve(a)) => bench_serve(a),
        Command::Bench(BenchCommand::Fleet(a)) => bench_fleet(a),
        Command::Bench(BenchCommand::Map(a)) => bench_map(a),
        Command::Bench(BenchCommand::Replay(a)) => bench_replay(a),
        Command::Bench(BenchCommand::ReplayWriter {
            addr,
            shm_service,
            id,
            episodes,
        }) => bench_replay_writer(addr, shm_service, id, episodes),
    }
}
