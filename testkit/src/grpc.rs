//! A gRPC service under test, served in the test's own process.

use std::future::Future;
use std::pin::Pin;

use tokio::net::TcpListener;
use tonic::transport::Channel;

/// The future a served service waits on to shut down.
pub type Shutdown = Pin<Box<dyn Future<Output = ()> + Send>>;

/// A service served on 127.0.0.1:0 by its own two-thread runtime; it shuts
/// down when this is dropped.
pub struct InProcess {
    /// `http://` or `https://` and the bound address.
    pub addr: String,
    /// The runtime serving it (tests run their async clients on it too).
    pub rt: tokio::runtime::Runtime,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
}

impl InProcess {
    /// Binds 127.0.0.1:0 and spawns `serve(listener, shutdown)` on a new
    /// runtime; `tls` picks the address's scheme. A `serve` that fails
    /// panics on the runtime (the test's calls then fail).
    pub fn start<F, Fut, E>(tls: bool, serve: F) -> Self
    where
        F: FnOnce(TcpListener, Shutdown) -> Fut,
        Fut: Future<Output = Result<(), E>> + Send + 'static,
        E: std::fmt::Debug,
    {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let listener = rt.block_on(TcpListener::bind("127.0.0.1:0")).unwrap();
        let scheme = if tls { "https" } else { "http" };
        let addr = format!("{scheme}://{}", listener.local_addr().unwrap());
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let served = {
            let _guard = rt.enter();
            serve(
                listener,
                Box::pin(async {
                    let _ = rx.await;
                }),
            )
        };
        rt.spawn(async move { served.await.expect("serve") });
        Self {
            addr,
            rt,
            stop: Some(tx),
        }
    }
}

impl Drop for InProcess {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
    }
}

/// A plaintext channel to `addr`.
pub async fn channel(addr: &str) -> Channel {
    Channel::from_shared(addr.to_string())
        .unwrap()
        .connect()
        .await
        .unwrap()
}

/// The services a server's reflection lists, sorted.
pub async fn list_services(ch: Channel) -> Vec<String> {
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = ServerReflectionClient::new(ch)
        .server_reflection_info(tokio_stream::iter([req]))
        .await
        .unwrap()
        .into_inner();
    let r = stream.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(l)) = r.message_response else {
        panic!("{r:?}")
    };
    let mut names: Vec<String> = l.service.into_iter().map(|s| s.name).collect();
    names.sort();
    names
}

/// Asserts that `code` is how tonic refuses an oversized message (either
/// side's limit: OUT_OF_RANGE or RESOURCE_EXHAUSTED).
pub fn assert_too_large(code: tonic::Code, message: &str) {
    assert!(
        matches!(
            code,
            tonic::Code::OutOfRange | tonic::Code::ResourceExhausted
        ),
        "{code:?}: {message}"
    );
}
