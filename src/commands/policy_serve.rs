//! `safepicking serve`: the policy service process.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;

use crate::commands::common::*;

#[derive(Args)]
pub(crate) struct PolicyServeArgs {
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

pub(crate) fn policy_serve(a: PolicyServeArgs) -> Result<()> {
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
        (Some(c), Some(k)) => Some(svc::grpc::TlsIdentity {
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
        let (grpc, metrics) = bind_listeners(&a.listen, &a.metrics_listen).await?;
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
