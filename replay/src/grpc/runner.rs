//! The replay server process: configuration, restore at start, periodic and
//! final checkpoints, Prometheus metrics (`crate::telemetry`), graceful shutdown.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;

use super::server::{serve, with_shutdown_grace, ReplayService, ServiceConfig, TlsIdentity};
use crate::checkpoint;
use crate::error::{ReplayError, Result};
use crate::shm::{ShmConfig, ShmIngest};
use crate::table::{Table, TableConfig};

/// The replay server's configuration file (TOML); every field has a default.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServeConfig {
    /// gRPC address; loopback unless deliberately opened.
    pub listen: String,
    /// Prometheus metrics address (`/metrics`); empty to disable.
    pub metrics_listen: String,
    /// Checkpoint directory; empty to disable checkpoints.
    pub checkpoint_dir: String,
    /// Seconds between periodic checkpoints (0: only on demand and at shutdown).
    pub checkpoint_every_s: u64,
    pub keep_checkpoints: usize,
    pub insert_timeout_s: f64,
    pub sample_timeout_s: f64,
    /// File holding the bearer token clients must present; empty for none.
    pub token_file: String,
    /// PEM certificate chain and private key for TLS; both empty: plaintext.
    pub tls_cert_file: String,
    pub tls_key_file: String,
    /// Seconds to let open streams finish after SIGTERM before stopping.
    pub shutdown_grace_s: f64,
    pub table: TableConfig,
    /// Same-host ingest over iceoryx2 shared memory; absent: off. Its
    /// `num_classes` is taken from the table.
    pub shm: Option<ShmConfig>,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:50051".into(),
            metrics_listen: "127.0.0.1:9101".into(),
            checkpoint_dir: String::new(),
            checkpoint_every_s: 600,
            keep_checkpoints: 3,
            insert_timeout_s: 30.0,
            sample_timeout_s: 30.0,
            token_file: String::new(),
            tls_cert_file: String::new(),
            tls_key_file: String::new(),
            shutdown_grace_s: 5.0,
            table: TableConfig::default(),
            shm: None,
        }
    }
}

/// The longest timeout or grace period a configuration may ask for (s).
pub const MAX_WAIT_S: f64 = 86_400.0;

impl ServeConfig {
    /// Validates everything once, at start.
    pub fn validate(&self) -> Result<()> {
        self.table.validate()?;
        if let Some(s) = &self.shm {
            s.validate()?;
        }
        for (name, v) in [
            ("insert_timeout_s", self.insert_timeout_s),
            ("sample_timeout_s", self.sample_timeout_s),
        ] {
            if !(v > 0.0 && v <= MAX_WAIT_S) {
                return Err(ReplayError::Config(format!(
                    "{name} {v} must be positive and at most {MAX_WAIT_S} s (one day)"
                )));
            }
        }
        if !(self.shutdown_grace_s >= 0.0 && self.shutdown_grace_s <= MAX_WAIT_S) {
            return Err(ReplayError::Config(format!(
                "shutdown_grace_s {} must be in [0, {MAX_WAIT_S}] s",
                self.shutdown_grace_s
            )));
        }
        if self.keep_checkpoints == 0 {
            return Err(ReplayError::Config(
                "keep_checkpoints must be at least 1 (the newest checkpoint is always kept)".into(),
            ));
        }
        if self.tls_cert_file.is_empty() != self.tls_key_file.is_empty() {
            return Err(ReplayError::Config(
                "tls_cert_file and tls_key_file go together: give both or neither".into(),
            ));
        }
        Ok(())
    }

    fn tls(&self) -> Result<Option<TlsIdentity>> {
        if self.tls_cert_file.is_empty() {
            return Ok(None);
        }
        let read = |p: &str| {
            std::fs::read(p).map_err(|e| ReplayError::Io {
                path: p.into(),
                source: e,
            })
        };
        Ok(Some(TlsIdentity {
            cert_pem: read(&self.tls_cert_file)?,
            key_pem: read(&self.tls_key_file)?,
        }))
    }

    fn token(&self) -> Result<Option<String>> {
        if self.token_file.is_empty() {
            return Ok(None);
        }
        let t = std::fs::read_to_string(&self.token_file).map_err(|e| ReplayError::Io {
            path: self.token_file.clone().into(),
            source: e,
        })?;
        let t = t.trim().to_string();
        if t.is_empty() {
            return Err(ReplayError::Config(format!(
                "token file {} is empty",
                self.token_file
            )));
        }
        Ok(Some(t))
    }
}

/// Runs the server: restores the newest checkpoint (if any), calls `ready`
/// (the moment to announce the service: the table is restored and requests
/// are about to be served), serves gRPC on `grpc` and metrics on `metrics`,
/// checkpoints periodically, and on `shutdown` stops accepting work, closes
/// the table and writes a final checkpoint. Returns the path of the final
/// checkpoint, if one was written.
pub async fn run(
    cfg: ServeConfig,
    grpc: TcpListener,
    metrics: Option<TcpListener>,
    shutdown: impl std::future::Future<Output = ()> + Send,
    ready: impl FnOnce() + Send,
) -> Result<Option<PathBuf>> {
    cfg.validate()?;
    let dir = (!cfg.checkpoint_dir.is_empty()).then(|| PathBuf::from(&cfg.checkpoint_dir));
    let table = match &dir {
        Some(d) => {
            let (path, t) = checkpoint::open(d, cfg.table)?;
            if let Some(path) = path {
                let i = t.info();
                tracing::info!(path = %path.display(), size = i.size, inserts = i.inserts, incarnation = t.incarnation(), "restored replay checkpoint");
            }
            t
        }
        None => Table::new(cfg.table)?,
    };
    let table = Arc::new(table);
    let ingest = match &cfg.shm {
        Some(s) => {
            let s = ShmConfig {
                num_classes: cfg.table.num_classes,
                ..s.clone()
            };
            let name = s.service.clone();
            let t = table.clone();
            let ingest = tokio::task::spawn_blocking(move || ShmIngest::start(t, s)).await??;
            tracing::info!(service = %name, "shared-memory ingest subscribed");
            println!("shm ingest on iceoryx2 service {name}");
            Some(ingest)
        }
        None => None,
    };
    let readiness = svc::telemetry::Readiness::default();
    if let Some(l) = metrics {
        crate::telemetry::describe();
        let stats = ingest.as_ref().map(|i| i.stats());
        let table = table.clone();
        let endpoint = svc::telemetry::Endpoint::new(svc::telemetry::Scope::Replay)
            .readiness(readiness.clone())
            .collect(move || crate::telemetry::record(&table.info(), stats.as_deref()));
        tokio::spawn(async move {
            if let Err(e) = svc::telemetry::serve(l, endpoint).await {
                tracing::error!(error = %e, "the metrics endpoint stopped");
            }
        });
    }
    if let (Some(d), true) = (dir.clone(), cfg.checkpoint_every_s > 0) {
        let (table, keep, every) = (table.clone(), cfg.keep_checkpoints, cfg.checkpoint_every_s);
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(every));
            tick.tick().await;
            loop {
                tick.tick().await;
                let (t, d) = (table.clone(), d.clone());
                match tokio::task::spawn_blocking(move || checkpoint::save(&t, &d, keep)).await {
                    Ok(Ok(p)) => tracing::info!(path = %p.display(), "periodic replay checkpoint"),
                    Ok(Err(e)) => tracing::error!(error = %e, "periodic replay checkpoint failed"),
                    Err(e) => tracing::error!(error = %e, "checkpoint task failed"),
                }
            }
        });
    }
    let service = ReplayService::new(
        table.clone(),
        ServiceConfig {
            insert_timeout: Duration::from_secs_f64(cfg.insert_timeout_s),
            sample_timeout: Duration::from_secs_f64(cfg.sample_timeout_s),
            checkpoint_dir: dir.clone(),
            keep_checkpoints: cfg.keep_checkpoints,
            token: cfg.token()?,
            tls: cfg.tls()?,
            ..ServiceConfig::default()
        },
    );
    let closer = table.clone();
    let (stopping_tx, stopping_rx) = tokio::sync::oneshot::channel::<()>();
    let shutdown = async move {
        shutdown.await;
        // Wake blocked inserts and samples so that streams end promptly.
        closer.close();
        let _ = stopping_tx.send(());
    };
    ready();
    readiness.set(true);
    let grace = Duration::from_secs_f64(cfg.shutdown_grace_s.max(0.0));
    with_shutdown_grace(serve(service, grpc, shutdown), stopping_rx, grace)
        .await
        .map_err(|e| ReplayError::Config(format!("gRPC server: {e}")))?;
    if let Some(i) = ingest {
        tokio::task::spawn_blocking(move || i.stop()).await?;
    }
    match dir {
        Some(d) => {
            let keep = cfg.keep_checkpoints;
            let p =
                tokio::task::spawn_blocking(move || checkpoint::save(&table, &d, keep)).await??;
            Ok(Some(p))
        }
        None => Ok(None),
    }
}
