//! Pieces of `safepicking bench replay`: a server on a loopback port, the
//! writer loop that each writer process runs, and the sampler loop.

use std::sync::Arc;
use std::time::{Duration, Instant};

use replay::packed::PackedObservation;
use replay::shm::{ShmConfig, ShmWriter};

use replay::grpc::client::{BlockingClient, ClientConfig};
use replay::grpc::server::{serve, ReplayService, ServiceConfig};
use replay::limiter::RateLimiterConfig;
use replay::table::{InsertStep, Table, TableConfig};
use replay::Result;

pub use testkit::full_observation as observation;

/// A table configuration for throughput runs: the rate limiter never blocks.
pub fn throughput_table() -> TableConfig {
    TableConfig {
        capacity: 50_000,
        limiter: RateLimiterConfig {
            samples_per_insert: 16.0,
            min_size_to_sample: 1,
            error_buffer: 1e15,
        },
        ..TableConfig::default()
    }
}

/// A server on 127.0.0.1:0 in its own runtime; dropped, it stops.
pub struct BenchServer {
    pub addr: String,
    pub table: Arc<Table>,
    _rt: tokio::runtime::Runtime,
    _stop: tokio::sync::oneshot::Sender<()>,
}

/// Starts a server with `cfg`.
pub fn start_server(cfg: TableConfig) -> Result<BenchServer> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| replay::ReplayError::Io {
            path: "tokio runtime".into(),
            source: e,
        })?;
    let listener = rt
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .map_err(|e| replay::ReplayError::Io {
            path: "127.0.0.1:0".into(),
            source: e,
        })?;
    let addr = format!("http://{}", listener.local_addr().expect("bound"));
    let table = Arc::new(Table::new(cfg)?);
    let service = ReplayService::new(table.clone(), ServiceConfig::default());
    let (tx, rx) = tokio::sync::oneshot::channel();
    rt.spawn(async move {
        let _ = serve(service, listener, async {
            let _ = rx.await;
        })
        .await;
    });
    Ok(BenchServer {
        addr,
        table,
        _rt: rt,
        _stop: tx,
    })
}

/// Distinct packed observations the bench writers cycle through (made once,
/// as an actor packs each observation once).
pub fn observation_pool(n: u64) -> Vec<PackedObservation> {
    (0..n)
        .map(|k| PackedObservation::pack(&observation(k)))
        .collect()
}

/// What one writer did: steps stored, and when its first insert started and
/// its last ended (seconds since the Unix epoch; process start-up excluded).
#[derive(Clone, Copy, Debug)]
pub struct WriterReport {
    pub inserted: u64,
    pub start_s: f64,
    pub end_s: f64,
}

/// Seconds since the Unix epoch (comparable across processes).
pub fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// The writer loop: `episodes` episodes of 5 steps under ids from `id * 1e9`,
/// sent 100 steps per insert stream with 64 in flight.
pub fn writer(addr: &str, id: u64, episodes: u64) -> Result<WriterReport> {
    let pool = observation_pool(61);
    let cfg = ClientConfig {
        window: 64,
        ..ClientConfig::default()
    };
    let mut c = BlockingClient::connect(addr, cfg)?;
    let start_s = unix_now();
    let mut total = 0;
    let mut buf = Vec::new();
    for e in 0..episodes {
        buf.extend(episode_steps(&pool, id, e));
        if buf.len() >= 100 || e + 1 == episodes {
            let out = c.insert(&buf)?;
            total += out.iter().filter(|r| r.is_ok()).count() as u64;
            buf.clear();
        }
    }
    Ok(WriterReport {
        inserted: total,
        start_s,
        end_s: unix_now(),
    })
}

/// The episodes of writer `id` (5 steps each, ids from `id * 1e9`), cycling
/// through `pool`; every step has a different heightmap.
fn episode_steps(pool: &[PackedObservation], id: u64, e: u64) -> Vec<InsertStep> {
    let obs = |k: u64| pool[(k % pool.len() as u64) as usize].clone();
    let ep = id * 1_000_000_000 + e;
    InsertStep::episode(ep, 5, -0.01, 0, |t| obs(ep * 8 + t as u64))
}

/// The shared-memory writer loop: `episodes` episodes of 5 steps published
/// to the service of `cfg`. The clock starts once a subscriber is there.
pub fn shm_writer(cfg: &ShmConfig, id: u64, episodes: u64) -> Result<WriterReport> {
    let pool = observation_pool(61);
    let mut w = ShmWriter::connect(cfg)?;
    let wait = Instant::now();
    while !w.has_subscriber() {
        if wait.elapsed() > Duration::from_secs_f64(cfg.send_timeout_s) {
            return Err(replay::ReplayError::ShmUndelivered(wait.elapsed()));
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let start_s = unix_now();
    let mut total = 0;
    for e in 0..episodes {
        for s in episode_steps(&pool, id, e) {
            w.insert(&s)?;
            total += 1;
        }
    }
    Ok(WriterReport {
        inserted: total,
        start_s,
        end_s: unix_now(),
    })
}

/// Fills `table` to capacity with episodes of writer id 9, each observation
/// in memory of its own (as if received), so that the inserts measured next
/// evict old items and reuse their memory, as in a long training run.
/// Returns the steps inserted.
pub fn prefill(table: &Table) -> Result<u64> {
    let pool = observation_pool(61);
    let capacity = table.info().capacity;
    let (mut e, mut n) = (0, 0);
    while table.info().size < capacity {
        for mut s in episode_steps(&pool, 9, e) {
            for o in [&mut s.observation, &mut s.next_observation]
                .into_iter()
                .flatten()
            {
                o.heights = bytes::Bytes::copy_from_slice(&o.heights);
                o.target_mask = bytes::Bytes::copy_from_slice(&o.target_mask);
            }
            table.insert(s, Duration::from_secs(10))?;
            n += 1;
        }
        e += 1;
    }
    Ok(n)
}

/// Samples batches of `batch` for `duration`; returns transitions per second.
pub fn sampler(addr: &str, batch: u32, duration: Duration) -> Result<f64> {
    let mut c = BlockingClient::connect(addr, ClientConfig::default())?;
    c.sample(batch, Duration::from_secs(10))?; // warm-up
    let t = Instant::now();
    let mut n = 0u64;
    while t.elapsed() < duration {
        n += c.sample(batch, Duration::from_secs(10))?.len() as u64;
    }
    Ok(n as f64 / t.elapsed().as_secs_f64())
}
