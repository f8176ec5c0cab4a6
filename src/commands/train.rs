//! `safepicking train` (the fleet launcher), `safepicking curves` (runs' learning curves side by side) and `safepicking soak` (faults injected into one).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;

use crate::commands::common::*;

#[derive(Args)]
pub(crate) struct TrainArgs {
    #[command(flatten)]
    experiment: ExperimentArgs,
    /// Override `actors`.
    #[arg(long, env = "SAFEPICKING_ACTORS")]
    actors: Option<usize>,
    /// Start a new run from this learner checkpoint (a `ckpt-N` directory,
    /// or a directory of them such as `policies/NAME`, whose newest is
    /// taken): its networks, optimizer state and iteration, with an empty
    /// replay buffer, up to `--iterations`. The run directory must hold no
    /// checkpoint yet.
    #[arg(long, value_name = "CKPT_DIR")]
    init_from: Option<PathBuf>,
}

#[derive(Args)]
pub(crate) struct SoakArgs {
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

#[derive(Args)]
pub(crate) struct CurvesArgs {
    /// A run to draw, `LABEL=RUN_DIR` (its `eval.csv`) or `LABEL=FILE`
    /// (an `eval.csv` kept elsewhere, such as evaluation/curves/); repeat
    /// for each seed or network.
    #[arg(long = "run", required = true, value_parser = parse_labelled_run)]
    runs: Vec<(String, PathBuf)>,
    /// The `eval.csv` column: translation, velocity or target_out_rate.
    #[arg(long, default_value = "translation")]
    column: String,
    /// Where the PNG goes.
    #[arg(long)]
    png: PathBuf,
}

fn parse_labelled_run(s: &str) -> std::result::Result<(String, PathBuf), String> {
    match s.split_once('=') {
        Some((label, dir)) if !label.is_empty() && !dir.is_empty() => {
            Ok((label.to_string(), PathBuf::from(dir)))
        }
        _ => Err(format!("{s:?}: expected LABEL=RUN_DIR")),
    }
}

/// The evaluation curves of several runs in one chart.
pub(crate) fn curves(a: CurvesArgs) -> Result<()> {
    fleet::plot::compare_runs(&a.png, &a.column, &a.runs)?;
    eprintln!("wrote {}", a.png.display());
    Ok(())
}

pub(crate) fn parse_weights(s: &str) -> std::result::Result<[f64; 3], String> {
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

pub(crate) fn soak(a: SoakArgs) -> Result<()> {
    if !(a.minutes > 0.0 && a.minutes <= 7.0 * 24.0 * 60.0) {
        bail!("--minutes {} must be in (0, 10080]", a.minutes);
    }
    if !(a.mean_fault_interval_s > 0.0 && a.mean_fault_interval_s <= 86_400.0) {
        bail!(
            "--mean-fault-interval-s {} must be in (0, 86400]",
            a.mean_fault_interval_s
        );
    }
    install_stop_handlers()?;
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

/// Writes the checkpoint `from` into the run directory as its first one.
fn start_from(cfg: &fleet::TrainConfig, from: &std::path::Path) -> Result<()> {
    let l = &cfg.learner;
    let dir = cfg.run_dir.join("checkpoints");
    let it = learner::checkpoint::start_from(&dir, from, l.net(), l.iterations, l.keep_checkpoints)
        .with_context(|| format!("--init-from {}", from.display()))?;
    eprintln!(
        "starting from {} (iteration {it}) with an empty replay buffer",
        from.display()
    );
    Ok(())
}

pub(crate) fn train(a: TrainArgs) -> Result<()> {
    let mut cfg = a.experiment.load()?;
    if let Some(n) = a.actors {
        cfg.actors = n;
    }
    cfg.validate()?;
    if let Some(from) = &a.init_from {
        start_from(&cfg, from)?;
    }
    install_stop_handlers()?;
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
