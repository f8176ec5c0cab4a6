//! Pieces of `safepicking bench replay`: a server on a loopback port, the
//! writer loop that each writer process runs, and the sampler loop.

use std::sync::Arc;
use std::time::{Duration, Instant};

use sim::Observation;

use crate::grpc::client::{BlockingClient, ClientConfig};
use crate::grpc::server::{serve, ReplayService, ServiceConfig};
use crate::limiter::RateLimiterConfig;
use crate::table::{InsertStep, Table, TableConfig};
use crate::Result;

/// Observations the size the issue fixes: a 128 x 128 float heightmap, a
/// 128 x 128 mask, 8 x 15 object values and 35 end-effector values. `k`
/// varies the heightmap so consecutive steps never share it (the worst case
/// for storage; real episodes share one heightmap).
pub fn observation(k: u64) -> Observation {
    let n = 128 * 128;
    let mut hm: Vec<f32> = (0..n)
        .map(|i| ((i as u64 * 2654435761 + k * 40503) % 1000) as f32 * 1e-4)
        .collect();
    hm.extend((0..n).map(|i| f32::from((i as u64 + k) % 7 == 0)));
    let mut objects = vec![0.0f32; 8 * 15];
    let mut mask = vec![false; 8];
    for r in 0..8 {
        objects[r * 15] = f32::from(r == 0);
        objects[r * 15 + 1 + r % 7] = 1.0;
        objects[r * 15 + 8] = 0.01 * (k % 13) as f32;
        mask[r] = true;
    }
    Observation {
        heightmap: Arc::from(hm),
        objects,
        object_mask: mask,
        ee_history: vec![0.01; 35],
        num_classes: 7,
        grasp_xy: [0.5, 0.0],
    }
}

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
        .map_err(|e| crate::ReplayError::Io {
            path: "tokio runtime".into(),
            source: e,
        })?;
    let listener = rt
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .map_err(|e| crate::ReplayError::Io {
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

/// The writer loop: `episodes` episodes of 5 steps under ids from `id * 1e9`,
/// sent 100 steps per insert stream with 64 in flight. Returns the steps inserted.
pub fn writer(addr: &str, id: u64, episodes: u64) -> Result<u64> {
    let cfg = ClientConfig {
        window: 64,
        ..ClientConfig::default()
    };
    let mut c = BlockingClient::connect(addr, cfg)?;
    let mut total = 0;
    let mut buf = Vec::new();
    for e in 0..episodes {
        let ep = id * 1_000_000_000 + e;
        for t in 0..5u32 {
            let k = ep * 8 + t as u64;
            buf.push(InsertStep {
                episode: ep,
                step: t,
                observation: (t == 0).then(|| observation(k)),
                action: t,
                reward: -0.01,
                terminal: t == 4,
                next_observation: (t < 4).then(|| observation(k + 1)),
                policy_version: 0,
            });
        }
        if buf.len() >= 100 || e + 1 == episodes {
            let out = c.insert(&buf)?;
            total += out.iter().filter(|r| r.is_ok()).count() as u64;
            buf.clear();
        }
    }
    Ok(total)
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
