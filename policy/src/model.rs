//! The network a policy server answers with, and the inference worker that
//! batches concurrent queries into one forward pass and swaps parameter
//! versions between batches.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::mpsc;
use std::sync::{Arc, RwLock};

use qnet::{blob, NetConfig, QNet};
use sim::Observation;
use tch::Device;

use crate::error::{PolicyError, Result};

/// What the server currently answers with (readable by request handlers).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ModelInfo {
    /// `None` until the first parameters arrive (follow mode).
    pub net: Option<NetConfig>,
    pub num_actions: usize,
    pub version: u64,
    /// Checkpoint directory or learner address.
    pub source: String,
}

/// The network of a learner checkpoint directory (`ckpt-*` with `DONE`), or
/// of the newest complete checkpoint when `path` is a checkpoint root.
/// Returns the network and its version (the checkpoint's iteration).
pub fn load_checkpoint(path: &Path, device: Device) -> Result<(QNet, u64)> {
    let dir = if ckptdir_is_checkpoint(path) {
        path.to_path_buf()
    } else {
        learner::checkpoint::latest(path)
            .map_err(|e| PolicyError::Load(format!("{}: {e}", path.display())))?
            .ok_or_else(|| {
                PolicyError::Load(format!(
                    "{}: no complete checkpoint (a ckpt-* directory with DONE) here",
                    path.display()
                ))
            })?
    };
    let dqn = learner::checkpoint::load(&dir, device)
        .map_err(|e| PolicyError::Load(format!("{}: {e}", dir.display())))?;
    Ok((dqn.online, dqn.iteration))
}

fn ckptdir_is_checkpoint(path: &Path) -> bool {
    path.join("state.json").is_file()
}

/// One query for the worker: an observation (already checked) and where the
/// Q-values (with the version that computed them) go.
pub struct Job {
    pub obs: Observation,
    pub reply: tokio::sync::oneshot::Sender<Result<(Vec<f32>, u64)>>,
}

/// Forward passes and the Act requests they answered.
#[derive(Default)]
struct BatchCounts {
    passes: AtomicU64,
    requests: AtomicU64,
}

enum Msg {
    Job(Job),
    Params(Vec<u8>),
}

/// Sends work to the inference thread. Cheap to clone; thread-safe.
#[derive(Clone)]
pub struct Worker {
    tx: mpsc::Sender<Msg>,
    info: Arc<RwLock<ModelInfo>>,
    batches: Arc<BatchCounts>,
    ready: svc::telemetry::Readiness,
}

impl Worker {
    /// Starts the inference thread with `net` (or none yet) at `version`.
    /// At most `max_batch` queries go into one forward pass.
    pub fn start(
        net: Option<QNet>,
        version: u64,
        source: String,
        max_batch: usize,
        device: Device,
    ) -> Self {
        let info = Arc::new(RwLock::new(ModelInfo {
            net: net.as_ref().map(|n| *n.config()),
            num_actions: net.as_ref().map_or(0, |n| n.num_actions()),
            version,
            source,
        }));
        crate::telemetry::describe();
        crate::telemetry::set_version(version);
        let batches = Arc::new(BatchCounts::default());
        let ready = svc::telemetry::Readiness::default();
        ready.set(net.is_some());
        let (tx, rx) = mpsc::channel();
        {
            let (info, batches, ready) = (info.clone(), batches.clone(), ready.clone());
            std::thread::Builder::new()
                .name("policy-inference".into())
                .spawn(move || run(net, rx, info, batches, ready, max_batch.max(1), device))
                .expect("spawning the inference thread");
        }
        Self {
            tx,
            info,
            batches,
            ready,
        }
    }

    /// What the worker answers with now.
    pub fn info(&self) -> ModelInfo {
        self.info.read().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Queues a query; the reply comes on the job's channel.
    pub fn submit(&self, job: Job) -> Result<()> {
        self.tx
            .send(Msg::Job(job))
            .map_err(|_| PolicyError::Stopped)
    }

    /// Queues new parameters (a `qnet::blob`): they take effect after the
    /// queries queued before them are answered.
    pub fn load(&self, blob: Vec<u8>) -> Result<()> {
        self.tx
            .send(Msg::Params(blob))
            .map_err(|_| PolicyError::Stopped)
    }

    /// Set once the worker has parameters to answer with (the `/ready`
    /// answer of the metrics endpoint).
    pub fn readiness(&self) -> svc::telemetry::Readiness {
        self.ready.clone()
    }

    /// (forward passes, Act requests they answered) so far, for the
    /// mean batch size of a benchmark.
    pub fn batch_counts(&self) -> (u64, u64) {
        (
            self.batches.passes.load(Relaxed),
            self.batches.requests.load(Relaxed),
        )
    }
}

fn run(
    mut net: Option<QNet>,
    rx: mpsc::Receiver<Msg>,
    info: Arc<RwLock<ModelInfo>>,
    batches: Arc<BatchCounts>,
    ready: svc::telemetry::Readiness,
    max_batch: usize,
    device: Device,
) {
    let mut pending: Option<Msg> = None;
    let mut batching = Batching::default();
    loop {
        let first = match pending.take() {
            Some(m) => m,
            None => match rx.recv() {
                Ok(m) => m,
                Err(_) => return, // every sender is gone
            },
        };
        match first {
            Msg::Params(bytes) => {
                swap(&mut net, &bytes, &info, device);
                ready.set(net.is_some());
                // Another network may batch differently: measure again.
                batching = Batching::default();
            }
            Msg::Job(job) => {
                // Queries queued right now join this forward pass, while
                // batching is measured to be faster per query.
                let limit = batching.limit(max_batch);
                let mut jobs = vec![job];
                while jobs.len() < limit {
                    match rx.try_recv() {
                        Ok(Msg::Job(j)) => jobs.push(j),
                        Ok(p @ Msg::Params(_)) => {
                            pending = Some(p);
                            break;
                        }
                        Err(_) => break,
                    }
                }
                let n = jobs.len();
                let t = std::time::Instant::now();
                answer(net.as_ref(), jobs, &info, &batches);
                batching.observe(n, t.elapsed().as_secs_f64());
            }
        }
    }
}

/// Whether batching pays: moving averages of the seconds per query of single
/// and of batched forward passes. Batching is used while it is not slower
/// per query (for `fusion-lite` it halves the cost; for `fusion`, which
/// scores every action with the observation, a batch costs as much per query
/// as single passes plus overhead); a batched pass is tried again every 64
/// passes so the choice follows the load.
#[derive(Default)]
struct Batching {
    single: Option<f64>,
    batched: Option<f64>,
    since_probe: u32,
}

impl Batching {
    fn limit(&mut self, max_batch: usize) -> usize {
        match (self.single, self.batched) {
            (Some(s), Some(b)) if b >= s => {
                self.since_probe += 1;
                if self.since_probe >= 64 {
                    self.since_probe = 0;
                    max_batch
                } else {
                    1
                }
            }
            _ => max_batch,
        }
    }

    fn observe(&mut self, n: usize, secs: f64) {
        let per = secs / n as f64;
        let slot = if n == 1 {
            &mut self.single
        } else {
            &mut self.batched
        };
        *slot = Some(slot.map_or(per, |old| 0.8 * old + 0.2 * per));
    }
}

fn swap(net: &mut Option<QNet>, bytes: &[u8], info: &RwLock<ModelInfo>, device: Device) {
    // Same network: load in place; another network: build it from the blob.
    let loaded = match net.as_mut() {
        Some(n) if same_network(n, bytes) => blob::load_into(n, bytes)
            .map(|v| (None, v))
            .map_err(PolicyError::Network),
        _ => blob::build(bytes, device)
            .map(|(n, v)| (Some(n), v))
            .map_err(PolicyError::Network),
    };
    match loaded {
        Ok((new, version)) => {
            if let Some(n) = new {
                *net = Some(n);
            }
            let n = net.as_ref().expect("loaded");
            let mut i = info.write().unwrap_or_else(|p| p.into_inner());
            i.net = Some(*n.config());
            i.num_actions = n.num_actions();
            i.version = version;
            crate::telemetry::set_version(version);
            tracing::info!(version, "policy parameters updated");
        }
        Err(e) => {
            crate::telemetry::count_bad_parameters();
            tracing::error!(error = %e, "new parameters refused; keeping the current ones");
        }
    }
}

fn same_network(net: &QNet, bytes: &[u8]) -> bool {
    let Ok(b) = blob::config(bytes) else {
        return false;
    };
    let c = net.config();
    (b.kind, b.action_set, b.num_classes) == (c.kind, c.action_set, c.num_classes)
}

fn answer(net: Option<&QNet>, jobs: Vec<Job>, info: &RwLock<ModelInfo>, batches: &BatchCounts) {
    let Some(net) = net else {
        for j in jobs {
            let _ = j.reply.send(Err(PolicyError::NoParameters));
        }
        return;
    };
    let version = info.read().unwrap_or_else(|p| p.into_inner()).version;
    crate::telemetry::observe_batch(jobs.len());
    batches.passes.fetch_add(1, Relaxed);
    batches.requests.fetch_add(jobs.len() as u64, Relaxed);
    let obs: Vec<&Observation> = jobs.iter().map(|j| &j.obs).collect();
    let result = qnet::ObsBatch::from_observations(&obs, net.config().num_classes, net.device())
        .map_err(PolicyError::Batch)
        .and_then(|b| {
            let q = net.q_values(&b).to_device(Device::Cpu).contiguous();
            Ok(Vec::<f32>::try_from(q.view([-1]))?)
        });
    match result {
        Ok(all) => {
            let n = net.num_actions();
            for (i, j) in jobs.into_iter().enumerate() {
                let _ = j
                    .reply
                    .send(Ok((all[i * n..(i + 1) * n].to_vec(), version)));
            }
        }
        Err(e) => {
            // One failure answers every query of the batch: each gets its text.
            tracing::error!(error = %e, queries = jobs.len(), "inference failed");
            let msg = e.to_string();
            for j in jobs {
                let _ = j.reply.send(Err(PolicyError::Inference(msg.clone())));
            }
        }
    }
}
