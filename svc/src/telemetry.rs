//! The process's metrics recorder and its admin endpoint.
//!
//! One recorder per process ([`install`]), holding two Prometheus registries:
//! the replay service's families (`safepicking_replay_*`) and everything
//! else. A replay service that runs inside another process (`safepicking
//! train`) thus keeps its own endpoint, and each endpoint serves exactly the
//! families it served when each process rendered its own text.
//!
//! The admin endpoint ([`serve`]) answers `GET /metrics` (Prometheus text
//! format 0.0.4), `GET /live` (200 while the process runs) and `GET /ready`
//! (200 once the service said it is ready, 503 before); the deployment's
//! health checks use the last two. The model is linkerd2-proxy's admin
//! server.

use std::convert::Infallible;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use bytes::Bytes;
use http_body_util::{BodyExt, Empty, Full};
use hyper::body::Incoming;
use hyper::{Method, Request, Response, StatusCode};
use hyper_util::rt::{TokioIo, TokioTimer};
use metrics_exporter_prometheus::{PrometheusBuilder, PrometheusHandle};
use metrics_util::layers::RouterBuilder;
use metrics_util::MetricKindMask;

/// Upper bounds (s) of the buckets of every histogram of the project (all
/// of them are latencies in seconds).
pub const LATENCY_BUCKETS: [f64; 12] = [
    0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0,
];

/// Name prefix of the families that [`Scope::Replay`] serves.
pub const REPLAY_PREFIX: &str = "safepicking_replay_";

/// The content type of the Prometheus text format.
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4";

/// How often histograms are drained into their buckets when nobody scrapes.
const UPKEEP: Duration = Duration::from_secs(5);

/// Failures of the telemetry plumbing.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("building the Prometheus recorder")]
    Build(#[from] metrics_exporter_prometheus::BuildError),
    #[error("another metrics recorder is installed in this process")]
    Taken,
    #[error("{0}: expected http://host:port/path")]
    Url(String),
    #[error("{what}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    #[error("HTTP exchange with {url}")]
    Http {
        url: String,
        #[source]
        source: hyper::Error,
    },
    #[error("{url} did not answer within {timeout:?}")]
    Timeout { url: String, timeout: Duration },
}

/// Which registry an endpoint serves.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scope {
    /// Every family but the replay service's.
    Process,
    /// The replay service's families (`safepicking_replay_*`).
    Replay,
}

/// The installed recorder's registries. Thread-safe.
pub struct Telemetry {
    process: PrometheusHandle,
    replay: PrometheusHandle,
}

impl Telemetry {
    /// The Prometheus text of `scope` now.
    pub fn render(&self, scope: Scope) -> String {
        self.handle(scope).render()
    }

    fn handle(&self, scope: Scope) -> &PrometheusHandle {
        match scope {
            Scope::Process => &self.process,
            Scope::Replay => &self.replay,
        }
    }
}

static INSTALLED: OnceLock<Telemetry> = OnceLock::new();

/// Installs the process's recorder (the first call; later calls return the
/// same one, so libraries and tests may call it freely) and starts a thread
/// that drains histograms every few seconds.
///
/// Call it before anything is recorded: values recorded earlier went
/// nowhere. Errors when a recorder from elsewhere is installed already.
pub fn install() -> Result<&'static Telemetry, Error> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _g = LOCK.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(t) = INSTALLED.get() {
        return Ok(t);
    }
    let build = || PrometheusBuilder::new().set_buckets(&LATENCY_BUCKETS);
    let process = build()?.build_recorder();
    let replay = build()?.build_recorder();
    let t = Telemetry {
        process: process.handle(),
        replay: replay.handle(),
    };
    let mut router = RouterBuilder::from_recorder(process);
    router.add_route(MetricKindMask::ALL, REPLAY_PREFIX, replay);
    let router = router.build();
    metrics::set_global_recorder(router).map_err(|_| Error::Taken)?;
    let (p, r) = (t.process.clone(), t.replay.clone());
    std::thread::Builder::new()
        .name("metrics-upkeep".into())
        .spawn(move || loop {
            std::thread::sleep(UPKEEP);
            p.run_upkeep();
            r.run_upkeep();
        })
        .map_err(|source| Error::Io {
            what: "spawning the metrics upkeep thread".into(),
            source,
        })?;
    Ok(INSTALLED.get_or_init(|| t))
}

/// One series of a status snapshot (a learner's, an actor's, a table's):
/// name, help text and value. A status type lists its series once, and
/// describes and records them from that one list, so that a name and its
/// help cannot drift apart.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Series {
    pub name: &'static str,
    pub help: &'static str,
    pub value: Value,
}

/// The value of a [`Series`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Value {
    /// A total (set as is: the snapshot holds the total, not an increment).
    Counter(u64),
    Gauge(f64),
}

impl Series {
    pub const fn counter(name: &'static str, help: &'static str, v: u64) -> Self {
        Self {
            name,
            help,
            value: Value::Counter(v),
        }
    }

    pub const fn gauge(name: &'static str, help: &'static str, v: f64) -> Self {
        Self {
            name,
            help,
            value: Value::Gauge(v),
        }
    }

    /// Gives the recorder the series' type and help text.
    pub fn describe(&self) {
        match self.value {
            Value::Counter(_) => metrics::describe_counter!(self.name, self.help),
            Value::Gauge(_) => metrics::describe_gauge!(self.name, self.help),
        }
    }

    /// Sets the series to its value.
    pub fn record(&self) {
        match self.value {
            Value::Counter(v) => metrics::counter!(self.name).absolute(v),
            Value::Gauge(v) => metrics::gauge!(self.name).set(v),
        }
    }
}

/// A status snapshot (an actor's, a learner's, an evaluation point) that
/// exports itself as a fixed list of [`Series`].
pub trait Snapshot: Default {
    /// Every series of this snapshot: the one list of their names.
    fn series(&self) -> Vec<Series>;

    /// Describes the families (once the process's recorder is installed).
    fn describe() {
        Self::default().series().iter().for_each(Series::describe);
    }

    /// Sets the families to this snapshot's values.
    fn record(&self) {
        self.series().iter().for_each(Series::record);
    }
}

/// Whether a service is ready for work (its `/ready` answer). Cheap to
/// clone; clones share the flag; thread-safe.
#[derive(Clone, Debug, Default)]
pub struct Readiness(Arc<AtomicBool>);

impl Readiness {
    /// A flag that is set already (services that are ready once they serve).
    pub fn ready() -> Self {
        let r = Self::default();
        r.set(true);
        r
    }

    pub fn set(&self, ready: bool) {
        self.0.store(ready, Ordering::Release);
    }

    pub fn is_ready(&self) -> bool {
        self.0.load(Ordering::Acquire)
    }
}

/// Runs just before each `/metrics` answer: for state that is read rather
/// than recorded (a table's size, counters a checkpoint restored).
pub type Collect = Arc<dyn Fn() + Send + Sync>;

/// What one admin endpoint serves.
#[derive(Clone)]
pub struct Endpoint {
    pub scope: Scope,
    pub ready: Readiness,
    pub collect: Option<Collect>,
}

impl Endpoint {
    /// `scope`, ready at once, nothing to collect.
    pub fn new(scope: Scope) -> Self {
        Self {
            scope,
            ready: Readiness::ready(),
            collect: None,
        }
    }

    pub fn readiness(mut self, ready: Readiness) -> Self {
        self.ready = ready;
        self
    }

    pub fn collect(mut self, f: impl Fn() + Send + Sync + 'static) -> Self {
        self.collect = Some(Arc::new(f));
        self
    }
}

fn text(status: StatusCode, body: impl Into<Bytes>) -> Response<Full<Bytes>> {
    let mut r = Response::new(Full::new(body.into()));
    *r.status_mut() = status;
    r.headers_mut().insert(
        hyper::header::CONTENT_TYPE,
        hyper::header::HeaderValue::from_static(CONTENT_TYPE),
    );
    r
}

fn answer(t: &Telemetry, e: &Endpoint, req: &Request<Incoming>) -> Response<Full<Bytes>> {
    if req.method() != Method::GET && req.method() != Method::HEAD {
        return text(StatusCode::METHOD_NOT_ALLOWED, "GET only\n");
    }
    match req.uri().path() {
        "/metrics" => {
            if let Some(c) = &e.collect {
                c();
            }
            text(StatusCode::OK, t.render(e.scope))
        }
        "/live" => text(StatusCode::OK, "live\n"),
        "/ready" if e.ready.is_ready() => text(StatusCode::OK, "ready\n"),
        "/ready" => text(StatusCode::SERVICE_UNAVAILABLE, "not ready\n"),
        _ => text(StatusCode::NOT_FOUND, "try /metrics, /live or /ready\n"),
    }
}

/// Serves `endpoint` on `listener` until the future is dropped (each
/// connection on a task of its own; a client gets 5 s to send its request
/// head). Installs the recorder if nobody did; errors only then.
pub async fn serve(listener: tokio::net::TcpListener, endpoint: Endpoint) -> Result<(), Error> {
    let t = install()?;
    loop {
        let stream = match listener.accept().await {
            Ok((s, _)) => s,
            Err(e) => {
                // Out of descriptors and the like: wait, do not spin.
                tracing::warn!(error = %e, "metrics endpoint: accept failed");
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        let e = endpoint.clone();
        tokio::spawn(async move {
            let svc = hyper::service::service_fn(move |req: Request<Incoming>| {
                let r = answer(t, &e, &req);
                async move { Ok::<_, Infallible>(r) }
            });
            let _ = hyper::server::conn::http1::Builder::new()
                .timer(TokioTimer::new())
                .header_read_timeout(Duration::from_secs(5))
                .serve_connection(TokioIo::new(stream), svc)
                .await;
        });
    }
}

/// [`serve`] for synchronous processes: on a thread of its own with a
/// one-thread runtime, for as long as the process runs.
pub fn serve_on_thread(listener: std::net::TcpListener, endpoint: Endpoint) -> Result<(), Error> {
    install()?;
    let io = |what: &str| {
        let what = what.to_string();
        move |source| Error::Io { what, source }
    };
    listener
        .set_nonblocking(true)
        .map_err(io("metrics listener"))?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(io("metrics runtime"))?;
    std::thread::Builder::new()
        .name("metrics".into())
        .spawn(move || {
            rt.block_on(async move {
                match tokio::net::TcpListener::from_std(listener) {
                    Ok(l) => {
                        if let Err(e) = serve(l, endpoint).await {
                            tracing::error!(error = %e, "metrics endpoint stopped");
                        }
                    }
                    Err(e) => tracing::error!(error = %e, "metrics listener"),
                }
            })
        })
        .map_err(io("spawning the metrics thread"))?;
    Ok(())
}

/// Binds `listen` (`host:port`; "" for none) and serves `endpoint` there
/// with [`serve_on_thread`]; prints `{what} metrics on http://ADDR/metrics`
/// to standard error (tests and scripts read the address from it).
pub fn serve_at(listen: &str, what: &str, endpoint: Endpoint) -> Result<(), Error> {
    if listen.is_empty() {
        return Ok(());
    }
    let l = std::net::TcpListener::bind(listen).map_err(|source| Error::Io {
        what: format!("binding {listen}"),
        source,
    })?;
    if let Ok(a) = l.local_addr() {
        eprintln!("{what} metrics on http://{a}/metrics");
    }
    serve_on_thread(l, endpoint)
}

/// `GET url` (`http://host:port/path`) within `timeout`: the status code
/// and the body. Blocks; must not be called from inside a tokio runtime.
pub fn get(url: &str, timeout: Duration) -> Result<(u16, String), Error> {
    let uri: hyper::Uri = url.parse().map_err(|_| Error::Url(url.into()))?;
    if uri.scheme_str() != Some("http") {
        return Err(Error::Url(url.into()));
    }
    let authority = uri
        .authority()
        .ok_or_else(|| Error::Url(url.into()))?
        .to_string();
    let path = uri
        .path_and_query()
        .map_or("/".to_string(), |p| p.to_string());
    let io = |what: String| move |source| Error::Io { what, source };
    let http = |source| Error::Http {
        url: url.into(),
        source,
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(io("probe runtime".into()))?;
    rt.block_on(async {
        let exchange = async {
            let stream = tokio::net::TcpStream::connect(&authority)
                .await
                .map_err(io(format!("connecting to {authority}")))?;
            let (mut sender, conn) = hyper::client::conn::http1::handshake(TokioIo::new(stream))
                .await
                .map_err(http)?;
            tokio::spawn(conn);
            let req = Request::builder()
                .uri(path)
                .header(hyper::header::HOST, &authority)
                .body(Empty::<Bytes>::new())
                .map_err(|_| Error::Url(url.into()))?;
            let resp = sender.send_request(req).await.map_err(http)?;
            let status = resp.status().as_u16();
            let body = resp.into_body().collect().await.map_err(http)?.to_bytes();
            Ok((status, String::from_utf8_lossy(&body).into_owned()))
        };
        tokio::time::timeout(timeout, exchange)
            .await
            .map_err(|_| Error::Timeout {
                url: url.into(),
                timeout,
            })?
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_endpoint_serves_its_scope_and_answers_health_checks() {
        install().unwrap();
        metrics::counter!("safepicking_test_things_total").increment(3);
        metrics::gauge!("safepicking_replay_test_size_items").set(2.0);
        metrics::histogram!("safepicking_test_latency_seconds").record(0.003);
        // A status list: described and recorded from the same entries.
        for x in [
            Series::counter("safepicking_test_steps_total", "Steps.", 7),
            Series::gauge("safepicking_test_rate", "A rate.", 0.5),
        ] {
            x.describe();
            x.record();
        }
        // Registered, nothing recorded: shown with zero counts.
        let _ = metrics::histogram!("safepicking_test_idle_seconds");
        let ready = Readiness::default();
        let bind = || std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let (lp, lr) = (bind(), bind());
        let (ap, ar) = (lp.local_addr().unwrap(), lr.local_addr().unwrap());
        let collected = Arc::new(AtomicBool::new(false));
        let c2 = collected.clone();
        serve_on_thread(
            lp,
            Endpoint::new(Scope::Process)
                .readiness(ready.clone())
                .collect(move || c2.store(true, Ordering::SeqCst)),
        )
        .unwrap();
        serve_on_thread(lr, Endpoint::new(Scope::Replay)).unwrap();
        let t = Duration::from_secs(5);
        let (s, body) = get(&format!("http://{ap}/metrics"), t).unwrap();
        assert_eq!(s, 200);
        assert!(collected.load(Ordering::SeqCst));
        assert!(body.contains("safepicking_test_things_total 3"), "{body}");
        assert!(
            body.contains("safepicking_test_latency_seconds_bucket{le=\"0.005\"} 1"),
            "{body}"
        );
        assert!(
            body.contains("safepicking_test_idle_seconds_count 0"),
            "{body}"
        );
        for line in [
            "# HELP safepicking_test_steps_total Steps.",
            "# TYPE safepicking_test_steps_total counter",
            "safepicking_test_steps_total 7",
            "# TYPE safepicking_test_rate gauge",
            "safepicking_test_rate 0.5",
        ] {
            assert!(body.lines().any(|l| l == line), "{line}:\n{body}");
        }
        assert!(!body.contains("safepicking_replay_"), "{body}");
        let (_, body) = get(&format!("http://{ar}/metrics"), t).unwrap();
        assert!(
            body.contains("safepicking_replay_test_size_items 2"),
            "{body}"
        );
        assert!(!body.contains("safepicking_test_things_total"), "{body}");
        assert_eq!(get(&format!("http://{ap}/live"), t).unwrap().0, 200);
        assert_eq!(get(&format!("http://{ap}/ready"), t).unwrap().0, 503);
        ready.set(true);
        assert_eq!(get(&format!("http://{ap}/ready"), t).unwrap().0, 200);
        assert_eq!(get(&format!("http://{ap}/nothing"), t).unwrap().0, 404);
        assert!(matches!(get("ftp://x/y", t), Err(Error::Url(_))));
    }
}
