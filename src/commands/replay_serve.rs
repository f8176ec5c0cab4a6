//! `safepicking replay serve`: the replay service process.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};

use crate::commands::common::*;

#[derive(Subcommand)]
pub(crate) enum ReplayCommand {
    /// Serve a replay table over gRPC (metrics over HTTP; checkpoint on SIGTERM).
    Serve(ReplayServeArgs),
}

#[derive(Args)]
pub(crate) struct ReplayServeArgs {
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

pub(crate) fn replay_serve(a: ReplayServeArgs) -> Result<()> {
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
                seed: None,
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
        let (grpc, metrics) = bind_listeners(&cfg.listen, &cfg.metrics_listen).await?;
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
