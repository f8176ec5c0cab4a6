//! The policy server process: load or follow parameters, serve gRPC and
//! metrics until shutdown.

use std::path::PathBuf;

use tokio::net::TcpListener;

use crate::error::{PolicyError, Result};
use crate::model::{load_checkpoint, Worker};
use crate::server::{serve, PolicyConfig, PolicyService};

/// Where the parameters come from.
#[derive(Clone, Debug)]
pub enum Source {
    /// A learner checkpoint directory (or a root holding `ckpt-*`).
    Checkpoint(PathBuf),
    /// A learner's parameter source (`http://host:port`).
    Follow(String),
}

/// Everything `run` needs besides listeners.
#[derive(Clone)]
pub struct ServeOptions {
    pub source: Source,
    pub device: tch::Device,
    /// Most Act queries in one forward pass.
    pub max_batch: usize,
    pub service: PolicyConfig,
}

/// Starts the inference worker for `opts`: loads a checkpoint now (so a bad
/// one fails here, with its reason), or starts following the learner.
pub async fn start_worker(opts: &ServeOptions) -> Result<Worker> {
    Ok(match &opts.source {
        Source::Checkpoint(path) => {
            let (p, d) = (path.clone(), opts.device);
            let (net, version) =
                tokio::task::spawn_blocking(move || load_checkpoint(&p, d)).await??;
            tracing::info!(path = %path.display(), version, model = %net.config().kind, "loaded checkpoint");
            Worker::start(
                Some(net),
                version,
                path.display().to_string(),
                opts.max_batch,
                opts.device,
            )
        }
        Source::Follow(addr) => {
            let w = Worker::start(None, 0, addr.clone(), opts.max_batch, opts.device);
            let (w2, addr) = (w.clone(), addr.clone());
            tokio::spawn(async move {
                tracing::info!(%addr, "following the learner's parameters");
                let r = params::follow(&addr, params::FollowConfig::default(), |p| {
                    w2.load(p.blob.to_vec()).is_ok()
                })
                .await;
                if let Err(e) = r {
                    tracing::error!(error = %e, "cannot follow the learner");
                }
            });
            w
        }
    })
}

/// Serves `worker` over gRPC on `grpc` (and metrics on `metrics`) until
/// `shutdown`; open connections then get `grace` to finish, after which the
/// server stops anyway (idle client connections would hold a graceful
/// shutdown forever).
pub async fn run(
    worker: Worker,
    service: PolicyConfig,
    grpc: TcpListener,
    metrics: Option<TcpListener>,
    shutdown: impl std::future::Future<Output = ()> + Send,
    grace: std::time::Duration,
) -> Result<()> {
    if let Some(l) = metrics {
        let endpoint = svc::telemetry::Endpoint::new(svc::telemetry::Scope::Process)
            .readiness(worker.readiness());
        tokio::spawn(async move {
            if let Err(e) = svc::telemetry::serve(l, endpoint).await {
                tracing::error!(error = %e, "the metrics endpoint stopped");
            }
        });
    }
    let service = PolicyService::new(worker, service);
    let (stopping_tx, stopping_rx) = tokio::sync::oneshot::channel::<()>();
    let shutdown = async move {
        shutdown.await;
        let _ = stopping_tx.send(());
    };
    svc::grpc::with_shutdown_grace(serve(service, grpc, shutdown), stopping_rx, grace)
        .await
        .map_err(|e| PolicyError::Load(format!("gRPC server: {e}")))
}
