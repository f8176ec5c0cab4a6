//! The gRPC server plumbing that the replay and policy services share: one
//! builder with the health service (SERVING), server reflection limited to
//! the served service, optional TLS, an optional bearer token compared in
//! constant time (`subtle`), Nagle off on every connection, and a graceful
//! shutdown that gives up after a grace period.

use std::convert::Infallible;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio_stream::wrappers::TcpListenerStream;
use tokio_stream::{Stream, StreamExt};
use tonic::body::Body;
use tonic::codegen::http::{Request as HttpRequest, Response as HttpResponse};
use tonic::codegen::Service;
use tonic::server::NamedService;
use tonic::{Request, Status};

/// A server's TLS certificate chain and key (PEM).
#[derive(Clone)]
pub struct TlsIdentity {
    pub cert_pem: Vec<u8>,
    pub key_pem: Vec<u8>,
}

impl std::fmt::Debug for TlsIdentity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the key.
        write!(
            f,
            "TlsIdentity({} bytes of certificate)",
            self.cert_pem.len()
        )
    }
}

/// How [`serve`] sets up the server.
#[derive(Clone, Debug, Default)]
pub struct ServerOptions {
    pub tls: Option<TlsIdentity>,
    /// The bearer token every call must carry, if any.
    pub token: Option<String>,
    /// The encoded file descriptor set that reflection answers from.
    pub descriptors: &'static [u8],
    /// HTTP/2 flow-control windows (bytes); None keeps tonic's defaults.
    pub stream_window: Option<u32>,
    pub connection_window: Option<u32>,
}

/// Refuses a request without the expected bearer token `want` (the whole
/// `authorization` value, e.g. "Bearer s3cret"); constant time in the
/// token's content (its length is not secret).
#[allow(clippy::result_large_err)]
pub fn check_token(want: Option<&str>, req: &Request<()>) -> Result<(), Status> {
    let Some(want) = want else { return Ok(()) };
    let got = req
        .metadata()
        .get("authorization")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    if bool::from(subtle::ConstantTimeEq::ct_eq(
        got.as_bytes(),
        want.as_bytes(),
    )) {
        Ok(())
    } else {
        Err(Status::unauthenticated("missing or wrong bearer token"))
    }
}

/// Accepted connections with Nagle's algorithm off: acks are small writes
/// that must not wait for the peer's delayed TCP acknowledgement.
pub fn incoming(
    listener: TcpListener,
) -> impl Stream<Item = std::io::Result<tokio::net::TcpStream>> {
    TcpListenerStream::new(listener).map(|conn| {
        let conn = conn?;
        conn.set_nodelay(true)?;
        Ok(conn)
    })
}

/// Serves `service` (a generated tonic server, its message limits already
/// set) on `listener` with the health service reporting SERVING and
/// reflection of that service only, until `shutdown` completes.
pub async fn serve<S>(
    service: S,
    opts: ServerOptions,
    listener: TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error>
where
    S: Service<HttpRequest<Body>, Response = HttpResponse<Body>, Error = Infallible>
        + NamedService
        + Clone
        + Send
        + Sync
        + 'static,
    S::Future: Send + 'static,
{
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<S>().await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(opts.descriptors)
        .with_service_name(S::NAME)
        .build_v1()
        .expect("descriptor set is valid");
    let token = opts.token.map(|t| format!("Bearer {t}"));
    #[allow(clippy::result_large_err)]
    let service =
        tonic::service::interceptor::InterceptedService::new(service, move |req: Request<()>| {
            check_token(token.as_deref(), &req)?;
            Ok(req)
        });
    let mut builder = tonic::transport::Server::builder()
        .initial_stream_window_size(opts.stream_window)
        .initial_connection_window_size(opts.connection_window);
    if let Some(t) = opts.tls {
        builder = builder.tls_config(
            tonic::transport::ServerTlsConfig::new()
                .identity(tonic::transport::Identity::from_pem(t.cert_pem, t.key_pem)),
        )?;
    }
    builder
        .add_service(health_service)
        .add_service(reflection)
        .add_service(service)
        .serve_with_incoming_shutdown(incoming(listener), shutdown)
        .await
}

/// Drives `server` (a gRPC server future) to its end, or until `grace`
/// after `stopping` fires (its graceful shutdown began): clients that keep
/// idle connections open would otherwise hold a graceful shutdown forever,
/// so after the grace period the server is dropped with a warning and
/// `Ok(())` returned.
pub async fn with_shutdown_grace<E>(
    server: impl std::future::Future<Output = Result<(), E>>,
    stopping: tokio::sync::oneshot::Receiver<()>,
    grace: Duration,
) -> Result<(), E> {
    tokio::pin!(server);
    tokio::select! {
        r = &mut server => r,
        _ = async {
            let _ = stopping.await;
            tokio::time::sleep(grace).await;
        } => {
            tracing::warn!("connections still open after {grace:?}; stopping anyway");
            Ok(())
        }
    }
}
