//! Parameter distribution (Acme's VariableSource and VariableClient): the
//! learner publishes versioned parameter blobs ([`ParamSource`]); actors and
//! policy servers follow them ([`follow`]). A subscriber gets the latest
//! version at once and then every newer one; one that falls behind skips to
//! the newest (versions are snapshots, not a log).
//!
//! ```no_run
//! # async fn demo(listener: tokio::net::TcpListener, blob: Vec<u8>) {
//! let source = params::ParamSource::new();
//! tokio::spawn(source.clone().serve(listener, std::future::pending()));
//! source.publish(100, blob); // learner, every 100 iterations
//! # }
//! ```

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

pub mod shm;

use bytes::Bytes;
use proto::policy as pb;
use proto::policy::parameter_source_client::ParameterSourceClient;
use proto::policy::parameter_source_server::{ParameterSource, ParameterSourceServer};
use tokio::sync::watch;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status};

/// Errors of parameter distribution.
#[derive(Debug, thiserror::Error)]
pub enum ParamsError {
    #[error("bad address {addr}: {msg}")]
    Address { addr: String, msg: String },
    #[error("parameter server: {0}")]
    Transport(#[from] tonic::transport::Error),
}

/// One published version.
#[derive(Clone, Debug, PartialEq)]
pub struct Published {
    pub version: u64,
    /// A `qnet::blob`.
    pub blob: Bytes,
}

/// The publishing side. Cheap to clone (all clones publish to the same
/// subscribers); thread-safe.
#[derive(Clone)]
pub struct ParamSource {
    tx: Arc<watch::Sender<Option<Published>>>,
}

impl Default for ParamSource {
    fn default() -> Self {
        Self::new()
    }
}

impl ParamSource {
    /// A source with nothing published yet.
    pub fn new() -> Self {
        Self {
            tx: Arc::new(watch::channel(None).0),
        }
    }

    /// Makes `blob` the current version; subscribers receive it next.
    pub fn publish(&self, version: u64, blob: impl Into<Bytes>) {
        self.tx.send_replace(Some(Published {
            version,
            blob: blob.into(),
        }));
    }

    /// The current version, if any.
    pub fn latest(&self) -> Option<Published> {
        self.tx.borrow().clone()
    }

    /// The gRPC service, to add to a server.
    pub fn service(&self) -> ParameterSourceServer<Self> {
        ParameterSourceServer::new(self.clone())
            .max_encoding_message_size(256 << 20)
            .max_decoding_message_size(1 << 20)
    }

    /// Serves this service on `listener` until `shutdown`, with the health
    /// service and reflection (`svc::grpc::serve`).
    pub async fn serve(
        self,
        listener: tokio::net::TcpListener,
        shutdown: impl Future<Output = ()> + Send,
    ) -> Result<(), ParamsError> {
        let opts = svc::grpc::ServerOptions {
            descriptors: proto::FILE_DESCRIPTOR_SET,
            ..svc::grpc::ServerOptions::default()
        };
        svc::grpc::serve(self.service(), opts, listener, shutdown).await?;
        Ok(())
    }
}

type ParamStream = Pin<Box<dyn Stream<Item = Result<pb::Parameters, Status>> + Send>>;

#[tonic::async_trait]
impl ParameterSource for ParamSource {
    type SubscribeStream = ParamStream;

    async fn subscribe(
        &self,
        _req: Request<pb::SubscribeRequest>,
    ) -> Result<Response<Self::SubscribeStream>, Status> {
        let mut rx = self.tx.subscribe();
        // The current version (if any) counts as new for this subscriber.
        rx.mark_changed();
        let stream = async_stream(rx);
        Ok(Response::new(Box::pin(stream)))
    }
}

/// Every value of `rx` from now on that is `Some`, newest first when behind.
// The stream item type is tonic's (`Result<_, Status>`).
#[allow(clippy::result_large_err)]
fn async_stream(
    rx: watch::Receiver<Option<Published>>,
) -> impl Stream<Item = Result<pb::Parameters, Status>> {
    tokio_stream::wrappers::WatchStream::from_changes(rx).filter_map(|p| {
        p.map(|p| {
            Ok(pb::Parameters {
                version: p.version,
                blob: p.blob,
            })
        })
    })
}

/// How [`follow`] connects.
#[derive(Clone, Debug)]
pub struct FollowConfig {
    /// First wait after a failure; doubled up to `max_backoff`.
    pub backoff: Duration,
    pub max_backoff: Duration,
    pub connect_timeout: Duration,
}

impl Default for FollowConfig {
    fn default() -> Self {
        Self {
            backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(5),
            connect_timeout: Duration::from_secs(5),
        }
    }
}

/// Follows the source at `addr` (`http://host:port`) until `on_new` returns
/// false: every version it publishes (the latest at once on connecting) is
/// passed to `on_new`. Reconnects with backoff when the source goes away
/// (logged); a version already seen is not passed again.
pub async fn follow(
    addr: &str,
    cfg: FollowConfig,
    mut on_new: impl FnMut(Published) -> bool,
) -> Result<(), ParamsError> {
    let endpoint = tonic::transport::Endpoint::from_shared(addr.to_string())
        .map_err(|e| ParamsError::Address {
            addr: addr.into(),
            msg: e.to_string(),
        })?
        .connect_timeout(cfg.connect_timeout);
    let mut waits = svc::retry::exponential(cfg.backoff, cfg.max_backoff, None);
    let mut last: Option<u64> = None;
    loop {
        match endpoint.connect().await {
            Ok(ch) => {
                let mut client =
                    ParameterSourceClient::new(ch).max_decoding_message_size(256 << 20);
                match client.subscribe(pb::SubscribeRequest {}).await {
                    Ok(resp) => {
                        waits = svc::retry::exponential(cfg.backoff, cfg.max_backoff, None);
                        let mut stream = resp.into_inner();
                        loop {
                            match stream.message().await {
                                Ok(Some(p)) => {
                                    if last == Some(p.version) {
                                        continue;
                                    }
                                    last = Some(p.version);
                                    let keep_going = on_new(Published {
                                        version: p.version,
                                        blob: p.blob,
                                    });
                                    if !keep_going {
                                        return Ok(());
                                    }
                                }
                                Ok(None) => {
                                    tracing::warn!(%addr, "parameter stream ended; reconnecting");
                                    break;
                                }
                                Err(s) => {
                                    tracing::warn!(%addr, status = %s, "parameter stream failed; reconnecting");
                                    break;
                                }
                            }
                        }
                    }
                    Err(s) => tracing::warn!(%addr, status = %s, "subscribe failed"),
                }
            }
            Err(e) => tracing::debug!(%addr, error = %e, "parameter source unreachable"),
        }
        let wait = waits.next().unwrap_or(cfg.max_backoff);
        tokio::time::sleep(wait).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_late_joiner_gets_the_latest_then_new_versions() {
        let source = ParamSource::new();
        source.publish(1, vec![1u8]);
        source.publish(2, vec![2u8]);
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = format!("http://{}", listener.local_addr().unwrap());
        tokio::spawn(source.clone().serve(listener, std::future::pending()));
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        tokio::spawn(async move {
            follow(&addr, FollowConfig::default(), |p| tx.send(p).is_ok()).await
        });
        let first = rx.recv().await.unwrap();
        assert_eq!((first.version, &first.blob[..]), (2, &[2u8][..]));
        source.publish(3, vec![3u8]);
        let next = rx.recv().await.unwrap();
        assert_eq!(next.version, 3);
        assert_eq!(source.latest().unwrap().version, 3);
    }
}
