//! The client library: the replay writer that actors use and the sampler
//! that the learner uses, as one blocking client for the synchronous actor
//! and learner loops (it owns a small tokio runtime). Connection failures
//! are retried with exponential backoff; a call that fails because the
//! service is unavailable is retried once the connection is back.

use std::time::Duration;

use proto::replay as pb;
use proto::replay::replay_client::ReplayClient;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{Channel, Endpoint};

use super::convert::{step_to_proto, transition_from_proto};
use crate::error::{ReplayError, Result};
use crate::table::{InsertStep, Sampled};

/// Client settings.
#[derive(Clone, Debug)]
pub struct ClientConfig {
    /// Unacknowledged inserts in flight on one stream.
    pub window: usize,
    /// Connection attempts before giving up (each after a longer wait).
    pub max_retries: u32,
    /// First backoff; doubled each attempt up to `max_backoff`.
    pub backoff: Duration,
    pub max_backoff: Duration,
    pub connect_timeout: Duration,
    pub max_message_bytes: usize,
    /// Bearer token the server requires, if any.
    pub token: Option<String>,
    /// TLS settings for `https://` addresses.
    pub tls: Option<ClientTls>,
}

/// How a client checks a TLS server.
#[derive(Clone, Debug, Default)]
pub struct ClientTls {
    /// PEM certificate(s) of the authority that signed the server's certificate.
    pub ca_pem: Vec<u8>,
    /// The name the certificate must carry (default: the address's host).
    pub domain: Option<String>,
}

impl Default for ClientConfig {
    fn default() -> Self {
        Self {
            window: 64,
            max_retries: 8,
            backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(5),
            connect_timeout: Duration::from_secs(5),
            max_message_bytes: 64 << 20,
            token: None,
            tls: None,
        }
    }
}

fn rpc(s: tonic::Status) -> ReplayError {
    ReplayError::Rpc {
        code: s.code(),
        message: s.message().to_string(),
    }
}

fn retryable(e: &ReplayError) -> bool {
    matches!(
        e,
        ReplayError::Rpc {
            code: tonic::Code::Unavailable | tonic::Code::Unknown,
            ..
        }
    )
}

/// A blocking replay client. Not `Sync`; one per thread.
pub struct BlockingClient {
    rt: tokio::runtime::Runtime,
    addr: String,
    cfg: ClientConfig,
    client: Option<ReplayClient<Channel>>,
    /// The open sample stream: (batch size, timeout, stream).
    sampling: Option<(u32, Duration, tonic::Streaming<pb::SampleBatch>)>,
}

/// Wraps a message with the bearer token, if configured.
fn authed<T>(token: &Option<String>, msg: T) -> tonic::Request<T> {
    let mut req = tonic::Request::new(msg);
    if let Some(t) = token {
        if let Ok(v) = format!("Bearer {t}").parse() {
            req.metadata_mut().insert("authorization", v);
        }
    }
    req
}

/// The outcome of one step in [`BlockingClient::insert`].
pub type InsertOutcome = std::result::Result<u64, String>;

impl BlockingClient {
    /// Connects to `addr` (`http://host:port`), retrying with backoff.
    pub fn connect(addr: &str, cfg: ClientConfig) -> Result<Self> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| ReplayError::Io {
                path: "tokio runtime".into(),
                source: e,
            })?;
        let mut c = Self {
            rt,
            addr: addr.to_string(),
            cfg,
            client: None,
            sampling: None,
        };
        c.ensure()?;
        Ok(c)
    }

    fn ensure(&mut self) -> Result<&mut ReplayClient<Channel>> {
        if self.client.is_none() {
            let mut endpoint = Endpoint::from_shared(self.addr.clone())
                .map_err(|e| ReplayError::Config(format!("bad address {}: {e}", self.addr)))?
                .connect_timeout(self.cfg.connect_timeout)
                .initial_stream_window_size(8 << 20)
                .initial_connection_window_size(32 << 20);
            match (&self.cfg.tls, self.addr.starts_with("https://")) {
                (Some(t), true) => {
                    let mut c = tonic::transport::ClientTlsConfig::new()
                        .ca_certificate(tonic::transport::Certificate::from_pem(t.ca_pem.clone()));
                    if let Some(d) = &t.domain {
                        c = c.domain_name(d.clone());
                    }
                    endpoint = endpoint
                        .tls_config(c)
                        .map_err(|e| ReplayError::Config(format!("TLS settings: {e}")))?;
                }
                (None, true) => {
                    return Err(ReplayError::Config(format!(
                        "{} is https:// but no TLS settings (certificate authority) were given",
                        self.addr
                    )))
                }
                (Some(_), false) => {
                    return Err(ReplayError::Config(format!(
                        "TLS settings were given but {} is not an https:// address",
                        self.addr
                    )))
                }
                (None, false) => {}
            }
            let mut waits = svc::retry::exponential(
                self.cfg.backoff,
                self.cfg.max_backoff,
                Some(self.cfg.max_retries as usize),
            );
            loop {
                match self.rt.block_on(endpoint.connect()) {
                    Ok(ch) => {
                        let max = self.cfg.max_message_bytes;
                        self.client = Some(
                            ReplayClient::new(ch)
                                .max_decoding_message_size(max)
                                .max_encoding_message_size(max),
                        );
                        break;
                    }
                    Err(e) => match waits.next() {
                        Some(wait) => std::thread::sleep(wait),
                        None => {
                            return Err(ReplayError::Rpc {
                                code: tonic::Code::Unavailable,
                                message: format!(
                                    "cannot connect to {} after {} attempts: {e}",
                                    self.addr,
                                    self.cfg.max_retries + 1
                                ),
                            })
                        }
                    },
                }
            }
        }
        Ok(self.client.as_mut().expect("connected"))
    }

    /// Runs `f`; on an unavailable service, reconnects (with backoff) and retries once.
    fn call<T>(
        &mut self,
        f: impl Fn(&tokio::runtime::Runtime, ReplayClient<Channel>) -> Result<T>,
    ) -> Result<T> {
        let client = self.ensure()?.clone();
        match f(&self.rt, client) {
            Err(e) if retryable(&e) => {
                self.client = None;
                let client = self.ensure()?.clone();
                f(&self.rt, client)
            }
            r => r,
        }
    }

    /// Streams `steps` with at most `window` unacknowledged and returns, per
    /// step in order, its key or the server's reason for refusing it. Blocks
    /// until every step is acknowledged.
    pub fn insert(&mut self, steps: &[InsertStep]) -> Result<Vec<InsertOutcome>> {
        let window = self.cfg.window.max(1);
        let reqs: Vec<pb::InsertRequest> = steps
            .iter()
            .enumerate()
            .map(|(i, s)| pb::InsertRequest {
                seq: i as u64,
                step: Some(step_to_proto(s)),
            })
            .collect();
        let token = self.cfg.token.clone();
        self.call(|rt, mut client| {
            rt.block_on(async {
                let (tx, rx) = mpsc::channel(window);
                let send = {
                    let reqs = reqs.clone();
                    async move {
                        for r in reqs {
                            if tx.send(r).await.is_err() {
                                break;
                            }
                        }
                    }
                };
                let recv = async {
                    let mut acks = client
                        .insert(authed(&token, ReceiverStream::new(rx)))
                        .await
                        .map_err(rpc)?
                        .into_inner();
                    let mut out = Vec::with_capacity(reqs.len());
                    while let Some(a) = acks.message().await.map_err(rpc)? {
                        if a.seq != out.len() as u64 {
                            return Err(ReplayError::invalid(
                                "insert ack",
                                format!("seq {} out of order", a.seq),
                            ));
                        }
                        out.push(if a.error.is_empty() {
                            Ok(a.key)
                        } else {
                            Err(a.error)
                        });
                        if out.len() == reqs.len() {
                            break;
                        }
                    }
                    if out.len() != reqs.len() {
                        return Err(ReplayError::Rpc {
                            code: tonic::Code::Unavailable,
                            message: format!(
                                "stream closed after {} of {} acks",
                                out.len(),
                                reqs.len()
                            ),
                        });
                    }
                    Ok(out)
                };
                let ((), out) = tokio::join!(send, recv);
                out
            })
        })
    }

    /// One batch of `n` transitions (each waiting at most `timeout` for the
    /// rate limiter). Batches come from one open Sample stream, on which the
    /// server draws ahead of the caller (two batches queued in the server,
    /// plus what HTTP/2 flow control lets through: 8 MiB, less than one
    /// batch of 128), so the caller rarely waits on the network. Batches
    /// count toward the rate limiter when drawn.
    /// A failed stream is reopened once, after reconnecting if need be.
    pub fn sample(&mut self, n: u32, timeout: Duration) -> Result<Vec<Sampled>> {
        let mut attempt = 0;
        loop {
            attempt += 1;
            let open = self
                .sampling
                .as_ref()
                .is_some_and(|(k, t, _)| *k == n && *t == timeout);
            if !open {
                self.sampling = None;
                let req = pb::SampleRequest {
                    batch_size: n,
                    batches: 0,
                    timeout_ms: timeout.as_millis().clamp(1, u32::MAX as u128) as u32,
                };
                let req = authed(&self.cfg.token, req);
                let mut client = self.ensure()?.clone();
                match self.rt.block_on(client.sample(req)) {
                    Ok(r) => self.sampling = Some((n, timeout, r.into_inner())),
                    Err(s) => {
                        let e = rpc(s);
                        if retryable(&e) && attempt == 1 {
                            self.client = None;
                            continue;
                        }
                        return Err(e);
                    }
                }
            }
            let (_, _, stream) = self.sampling.as_mut().expect("opened above");
            let got = self.rt.block_on(stream.message());
            let e = match got {
                Ok(Some(batch)) => {
                    return batch
                        .transitions
                        .into_iter()
                        .map(transition_from_proto)
                        .collect()
                }
                Ok(None) => ReplayError::Rpc {
                    code: tonic::Code::Unavailable,
                    message: "sample stream closed by the server".into(),
                },
                Err(s) => rpc(s),
            };
            self.sampling = None;
            if retryable(&e) && attempt == 1 {
                self.client = None;
                continue;
            }
            return Err(e);
        }
    }

    /// New priorities; returns what the service did with them (keys of
    /// evicted items and keys it never issued are skipped and counted).
    pub fn update_priorities(
        &mut self,
        updates: &[(u64, f64)],
    ) -> Result<crate::table::UpdateOutcome> {
        let req = pb::UpdatePrioritiesRequest {
            updates: updates
                .iter()
                .map(|(k, p)| pb::PriorityUpdate {
                    key: *k,
                    priority: *p,
                })
                .collect(),
        };
        let token = self.cfg.token.clone();
        self.call(|rt, mut client| {
            let r = rt
                .block_on(client.update_priorities(authed(&token, req.clone())))
                .map_err(rpc)?
                .into_inner();
            Ok(crate::table::UpdateOutcome {
                updated: r.updated as usize,
                evicted: r.evicted as usize,
                unknown: r.unknown as usize,
            })
        })
    }

    /// Server statistics.
    pub fn info(&mut self) -> Result<pb::InfoResponse> {
        let token = self.cfg.token.clone();
        self.call(|rt, mut client| {
            Ok(rt
                .block_on(client.info(authed(&token, pb::InfoRequest {})))
                .map_err(rpc)?
                .into_inner())
        })
    }

    /// Asks the server for a checkpoint; returns its path.
    pub fn checkpoint(&mut self) -> Result<String> {
        let token = self.cfg.token.clone();
        self.call(|rt, mut client| {
            Ok(rt
                .block_on(client.checkpoint(authed(&token, pb::CheckpointRequest {})))
                .map_err(rpc)?
                .into_inner()
                .path)
        })
    }
}
