//! The gRPC replay server. Blocking table calls run on tokio's blocking pool.

use std::path::PathBuf;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use proto::replay as pb;
use proto::replay::replay_server::{Replay, ReplayServer};
use tokio::net::TcpListener;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use super::convert::{step_from_proto, transition_to_proto};
use super::to_status;
use crate::checkpoint;
use crate::table::Table;

/// Service settings.
#[derive(Clone, Debug)]
pub struct ServiceConfig {
    /// Longest wait of one insert for the rate limiter.
    pub insert_timeout: Duration,
    /// Default longest wait of one sample batch.
    pub sample_timeout: Duration,
    /// Where `Checkpoint` writes (None: the RPC fails with FAILED_PRECONDITION).
    pub checkpoint_dir: Option<PathBuf>,
    /// Checkpoints kept.
    pub keep_checkpoints: usize,
    /// Largest accepted message (bytes).
    pub max_message_bytes: usize,
    /// Largest batch a client may ask for.
    pub max_batch: u32,
    /// When set, every Replay call must carry `authorization: Bearer <token>`.
    pub token: Option<String>,
    /// When set, the server speaks TLS (rustls) with this identity.
    pub tls: Option<TlsIdentity>,
    /// Most Sample calls waiting on the rate limiter at once; each holds a
    /// thread of tokio's blocking pool (512), which inserts and checkpoints
    /// need too. Beyond it a Sample that would wait is refused at once with
    /// RESOURCE_EXHAUSTED.
    pub max_waiting_samplers: usize,
}

/// A server certificate chain and its private key, both PEM.
pub use svc::grpc::TlsIdentity;

impl Default for ServiceConfig {
    fn default() -> Self {
        Self {
            insert_timeout: Duration::from_secs(30),
            sample_timeout: Duration::from_secs(30),
            checkpoint_dir: None,
            keep_checkpoints: 3,
            max_message_bytes: 64 << 20,
            max_batch: 4096,
            token: None,
            tls: None,
            max_waiting_samplers: 256,
        }
    }
}

/// The service over one table.
#[derive(Clone)]
pub struct ReplayService {
    table: Arc<Table>,
    cfg: ServiceConfig,
    /// Permits for Sample calls waiting in the blocking pool.
    waiting: Arc<tokio::sync::Semaphore>,
    started: Instant,
}

impl ReplayService {
    pub fn new(table: Arc<Table>, cfg: ServiceConfig) -> Self {
        Self {
            table,
            waiting: Arc::new(tokio::sync::Semaphore::new(cfg.max_waiting_samplers.max(1))),
            cfg,
            started: Instant::now(),
        }
    }
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl Replay for ReplayService {
    type InsertStream = BoxStream<pb::InsertAck>;
    type SampleStream = BoxStream<pb::SampleBatch>;

    async fn insert(
        &self,
        req: Request<Streaming<pb::InsertRequest>>,
    ) -> Result<Response<Self::InsertStream>, Status> {
        let mut inbound = req.into_inner();
        let (tx, rx) = mpsc::channel(4);
        let table = self.table.clone();
        let timeout = self.cfg.insert_timeout;
        tokio::spawn(async move {
            while let Some(msg) = inbound.next().await {
                let msg = match msg {
                    Ok(m) => m,
                    Err(status) => {
                        // An undecodable or oversized message: say why, and
                        // end the stream (its framing cannot be trusted).
                        table.count_rejected();
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                };
                let seq = msg.seq;
                let parsed = msg
                    .step
                    .ok_or_else(|| crate::ReplayError::invalid("insert request", "missing step"))
                    .and_then(step_from_proto);
                let stored = match parsed {
                    Err(e) => {
                        table.count_rejected();
                        Err(e.to_string())
                    }
                    // Stored at once when the rate limiter allows it (the
                    // common case); otherwise wait on a blocking thread.
                    Ok(step) => match table.try_insert(step) {
                        Ok(r) => r.map_err(|e| e.to_string()),
                        Err(step) => {
                            let t = table.clone();
                            match tokio::task::spawn_blocking(move || t.insert(*step, timeout))
                                .await
                            {
                                Ok(r) => r.map_err(|e| e.to_string()),
                                Err(e) => Err(format!("internal: {e}")),
                            }
                        }
                    },
                };
                let ack = match stored {
                    Ok(key) => pb::InsertAck {
                        seq,
                        key,
                        error: String::new(),
                    },
                    Err(error) => pb::InsertAck { seq, key: 0, error },
                };
                if tx.send(Ok(ack)).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn sample(
        &self,
        req: Request<pb::SampleRequest>,
    ) -> Result<Response<Self::SampleStream>, Status> {
        let r = req.into_inner();
        if r.batch_size == 0 || r.batch_size > self.cfg.max_batch {
            return Err(Status::invalid_argument(format!(
                "batch_size {} must be in 1..={}",
                r.batch_size, self.cfg.max_batch
            )));
        }
        let timeout = if r.timeout_ms == 0 {
            self.cfg.sample_timeout
        } else {
            Duration::from_millis(r.timeout_ms as u64)
        };
        let (tx, rx) = mpsc::channel(2);
        let table = self.table.clone();
        let waiting = self.waiting.clone();
        let max_waiting = self.cfg.max_waiting_samplers;
        tokio::spawn(async move {
            let mut sent = 0u32;
            while r.batches == 0 || sent < r.batches {
                let n = r.batch_size as usize;
                // Nothing is drawn for a client that has gone: not before a
                // draw, and a wait ends (and frees its thread) when it goes.
                if tx.is_closed() {
                    break;
                }
                let drawn = match table.try_sample(n) {
                    Some(r) => Ok(r),
                    None => {
                        let Ok(permit) = waiting.clone().try_acquire_owned() else {
                            let busy = Status::resource_exhausted(format!(
                                "{max_waiting} samplers are already waiting for data; try again later"
                            ));
                            let _ = tx.send(Err(busy)).await;
                            break;
                        };
                        let t = table.clone();
                        let cancelled = Arc::new(AtomicBool::new(false));
                        let flag = cancelled.clone();
                        let mut wait = tokio::task::spawn_blocking(move || {
                            let _permit = permit;
                            t.sample_unless(n, timeout, &flag)
                        });
                        tokio::select! {
                            r = &mut wait => r,
                            _ = tx.closed() => {
                                cancelled.store(true, Ordering::Release);
                                table.wake();
                                let _ = wait.await;
                                break;
                            }
                        }
                    }
                };
                let out = match drawn {
                    Ok(Ok(batch)) => Ok(pb::SampleBatch {
                        transitions: batch.iter().map(transition_to_proto).collect(),
                    }),
                    Ok(Err(e)) => Err(to_status(&e)),
                    Err(e) => Err(Status::internal(e.to_string())),
                };
                let failed = out.is_err();
                if tx.send(out).await.is_err() || failed {
                    break;
                }
                sent += 1;
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn update_priorities(
        &self,
        req: Request<pb::UpdatePrioritiesRequest>,
    ) -> Result<Response<pb::UpdatePrioritiesResponse>, Status> {
        let updates: Vec<(u64, f64)> = req
            .into_inner()
            .updates
            .iter()
            .map(|u| (u.key, u.priority))
            .collect();
        let out = self
            .table
            .update_priorities(&updates)
            .map_err(|e| to_status(&e))?;
        Ok(Response::new(pb::UpdatePrioritiesResponse {
            updated: out.updated as u32,
            evicted: out.evicted as u32,
            unknown: out.unknown as u32,
        }))
    }

    async fn info(
        &self,
        _req: Request<pb::InfoRequest>,
    ) -> Result<Response<pb::InfoResponse>, Status> {
        let i = self.table.info();
        let up = self.started.elapsed().as_secs_f64().max(1e-9);
        Ok(Response::new(pb::InfoResponse {
            size: i.size as u64,
            capacity: i.capacity as u64,
            episodes: i.episodes as u64,
            inserts: i.inserts,
            samples: i.samples,
            evictions: i.evictions,
            ratio: i.ratio,
            insert_wait_s: i.insert_wait_s,
            sample_wait_s: i.sample_wait_s,
            bytes: i.bytes,
            rejected: i.rejected,
            inserts_per_s: i.inserts as f64 / up,
            samples_per_s: i.samples as f64 / up,
        }))
    }

    async fn checkpoint(
        &self,
        _req: Request<pb::CheckpointRequest>,
    ) -> Result<Response<pb::CheckpointResponse>, Status> {
        let Some(dir) = self.cfg.checkpoint_dir.clone() else {
            return Err(Status::failed_precondition(
                "this server has no checkpoint directory",
            ));
        };
        let table = self.table.clone();
        let keep = self.cfg.keep_checkpoints;
        let path = tokio::task::spawn_blocking(move || checkpoint::save(&table, &dir, keep))
            .await
            .map_err(|e| Status::internal(e.to_string()))?
            .map_err(|e| to_status(&e))?;
        Ok(Response::new(pb::CheckpointResponse {
            path: path.display().to_string(),
        }))
    }

    async fn reset(
        &self,
        _req: Request<pb::ResetRequest>,
    ) -> Result<Response<pb::ResetResponse>, Status> {
        match self.cfg.checkpoint_dir.clone() {
            // Record the new key incarnation first (a small fsynced write).
            Some(dir) => {
                let table = self.table.clone();
                tokio::task::spawn_blocking(move || checkpoint::reset(&dir, &table))
                    .await
                    .map_err(|e| Status::internal(e.to_string()))?
                    .map_err(|e| to_status(&e))?
            }
            None => self.table.reset(),
        }
        Ok(Response::new(pb::ResetResponse {}))
    }
}

/// Serves `service` on `listener` (with the gRPC health service reporting
/// SERVING and server reflection) until `shutdown` completes.
pub async fn serve(
    service: ReplayService,
    listener: TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    let max = service.cfg.max_message_bytes;
    let opts = svc::grpc::ServerOptions {
        tls: service.cfg.tls.clone(),
        token: service.cfg.token.clone(),
        descriptors: proto::FILE_DESCRIPTOR_SET,
        // HTTP/2's default 64 KiB stream window is smaller than one
        // observation (about 82 KB); larger windows avoid a flow-control
        // round trip per message.
        stream_window: Some(8 << 20),
        connection_window: Some(32 << 20),
    };
    let replay = ReplayServer::new(service)
        .max_decoding_message_size(max)
        .max_encoding_message_size(max);
    svc::grpc::serve(replay, opts, listener, shutdown).await
}

pub use svc::grpc::{check_token, incoming, with_shutdown_grace};
