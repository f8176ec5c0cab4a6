//! `safepicking bench serve`: Act requests/s and latency percentiles of an
//! in-process server on 127.0.0.1:0, with 1 and 8 concurrent clients.

use std::time::{Duration, Instant};

use qnet::{ModelKind, NetConfig, QNet};
use rand::SeedableRng;
use sim::actions::ActionSetKind;

use policy::client::PolicyClient;
use policy::error::{PolicyError, Result};
use policy::model::Worker;
use policy::server::{serve, PolicyConfig, PolicyService};

/// One concurrency level.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Level {
    pub clients: usize,
    pub act_rps: f64,
    pub p50_s: f64,
    pub p99_s: f64,
    /// Act requests per forward pass.
    pub mean_batch: f64,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Runs the benchmark with a randomly initialised `kind` network on the CPU.
pub fn run(kind: ModelKind, per_level: Duration) -> Result<Vec<Level>> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| PolicyError::Load(e.to_string()))?;
    let net = QNet::new(NetConfig::new(kind, ActionSetKind::Paper), tch::Device::Cpu);
    let worker = Worker::start(Some(net), 1, "bench".into(), 32, tch::Device::Cpu);
    let objects = sim::objects::ObjectSetSpec::Ycb7
        .load()
        .map_err(|e| PolicyError::Load(e.to_string()))?;
    let service = PolicyService::new(
        worker.clone(),
        PolicyConfig {
            token: None,
            tls: None,
            max_message_bytes: 16 << 20,
            objects,
            env: sim::EnvConfig::default(),
            plan_time_limit: policy::server::DEFAULT_PLAN_TIME_LIMIT,
        },
    );
    let listener = rt
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .map_err(|e| PolicyError::Load(e.to_string()))?;
    let addr = format!("http://{}", listener.local_addr().expect("bound"));
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    rt.spawn(serve(service, listener, async {
        let _ = stop_rx.await;
    }));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let obs = qnet::batch::synthetic_observation(&mut rng, 8, 7);
    let mut out = Vec::new();
    for clients in [1usize, 8] {
        let before = worker.batch_counts();
        let start = Instant::now();
        let threads: Vec<_> = (0..clients)
            .map(|_| {
                let (addr, obs) = (addr.clone(), obs.clone());
                std::thread::spawn(move || -> Result<Vec<f64>> {
                    let mut c = PolicyClient::connect(&addr, None, None)?;
                    c.act(&obs, &[], false)?; // warm-up
                    let mut lat = Vec::new();
                    let t0 = Instant::now();
                    while t0.elapsed() < per_level {
                        let t = Instant::now();
                        c.act(&obs, &[], false)?;
                        lat.push(t.elapsed().as_secs_f64());
                    }
                    Ok(lat)
                })
            })
            .collect();
        let mut lat = Vec::new();
        for t in threads {
            lat.extend(t.join().map_err(|_| PolicyError::Stopped)??);
        }
        let secs = start.elapsed().as_secs_f64();
        lat.sort_by(f64::total_cmp);
        let after = worker.batch_counts();
        let (batches, requests) = (after.0 - before.0, after.1 - before.1);
        out.push(Level {
            clients,
            act_rps: lat.len() as f64 / secs,
            p50_s: percentile(&lat, 0.5),
            p99_s: percentile(&lat, 0.99),
            mean_batch: requests as f64 / batches.max(1) as f64,
        });
    }
    let _ = stop_tx.send(());
    Ok(out)
}
