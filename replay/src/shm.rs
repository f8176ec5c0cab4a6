//! Same-host ingest over iceoryx2 publish-subscribe shared memory: actors
//! on the replay service's host publish steps ([`ShmWriter`]), each on an
//! iceoryx2 service of its own (`{service}/w/{random id}`); the service
//! finds the writers' services, subscribes to each ([`ShmIngest`]) and
//! stores their steps in its table, one step of each writer in turn.
//!
//! Promises:
//! - Nothing is dropped silently. The service's queue never overwrites
//!   (safe overflow off), and [`ShmWriter::insert`] returns only once the
//!   step is in a subscriber's queue. The handshake: a writer delivers only
//!   to a connected subscriber; a step that reached none (no service yet, or
//!   it is restarting) waits for one, up to the send timeout, and is then
//!   reported as [`ReplayError::ShmUndelivered`] so that the caller can retry
//!   or fall back to gRPC.
//! - A crashed peer never blocks the other forever. A full queue makes the
//!   writer wait (backpressure) at most the send timeout; then the writer
//!   removes the resources of dead nodes (a crashed service's queue) and
//!   reports the step undelivered. The service removes dead nodes (crashed
//!   writers) at start and every cleanup interval, and a crashed writer's
//!   half-sent episode leaves only whole, valid transitions in the table.
//! - Writers are served fairly: while the rate limiter holds the ingest
//!   back, each waiting writer gets one step stored in turn (one shared
//!   service with many publishers would always hand out the first writer's
//!   steps first and starve the rest).
//! - Steps of one writer arrive in order. Steps the table refuses (bad
//!   values, unknown episodes) are counted and logged; a step the rate
//!   limiter holds back stays in hand (and the queue fills, which is the
//!   backpressure on writers) until it is stored.
//!
//! The wire format of a step is [`crate::codec::encode_step`]. iceoryx2
//! handles are not `Send`: a [`ShmWriter`] lives on the thread that made it,
//! and [`ShmIngest`] runs its subscriber on a thread of its own.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::config::Config;
use iceoryx2::node::Node;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo, SendError};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::codec::{decode_step, encode_step, encoded_step_len, UninitCursor};
use crate::error::{ReplayError, Result};
use crate::table::{InsertStep, Table};
use types::check;

/// Settings shared by the writers and the service of one table; both sides
/// must agree on them (the service is opened with the same settings).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ShmConfig {
    /// iceoryx2 service name prefix, one per replay table on a host (each
    /// writer publishes on `{service}/w/{random id}`).
    pub service: String,
    /// Writers the ingest serves at once (more are logged and wait).
    pub max_publishers: usize,
    /// Steps the service's queue holds per writer before writers wait.
    pub queue: usize,
    /// Longest a writer waits for queue space or for a subscriber (seconds).
    pub send_timeout_s: f64,
    /// How often the service removes the resources of dead nodes (seconds).
    pub cleanup_interval_s: f64,
    /// Object classes C (sizes the shared-memory slots; larger steps still fit).
    pub num_classes: usize,
}

impl Default for ShmConfig {
    fn default() -> Self {
        Self {
            service: "safepicking/replay".into(),
            max_publishers: 32,
            queue: 32,
            send_timeout_s: 10.0,
            cleanup_interval_s: 1.0,
            num_classes: 7,
        }
    }
}

impl ShmConfig {
    /// Checks the values.
    pub fn validate(&self) -> Result<()> {
        let named = |m: String| ReplayError::Config(format!("shm: {m}"));
        if self.service.is_empty() {
            return Err(named("service name is empty".into()));
        }
        check::at_least_one("max_publishers", self.max_publishers as u64).map_err(named)?;
        check::at_least_one("queue", self.queue as u64).map_err(named)?;
        check::positive("send_timeout_s", self.send_timeout_s).map_err(named)?;
        check::positive("cleanup_interval_s", self.cleanup_interval_s).map_err(named)?;
        Ok(())
    }

    fn send_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.send_timeout_s)
    }

    /// Bytes of the largest step with both observations, for the slot size.
    fn step_bytes(&self) -> usize {
        let o = crate::packed::PackedObservation {
            num_classes: self.num_classes.min(255) as u8,
            grasp_xy: [0.0; 2],
            heights: vec![0u8; 4 * crate::packed::PIXELS].into(),
            target_mask: vec![0u8; crate::packed::PIXELS].into(),
            objects: vec![0.0; 8 * (1 + self.num_classes + 7)].into(),
            object_mask: vec![0; 8].into(),
            ee_history: vec![0.0; 35],
        };
        encoded_step_len(&InsertStep {
            episode: 0,
            step: 0,
            observation: Some(o.clone()),
            action: 0,
            reward: 0.0,
            terminal: false,
            next_observation: Some(o),
            policy_version: 0,
        })
    }
}

fn shm_err(what: &str, e: impl std::fmt::Debug) -> ReplayError {
    ReplayError::Shm(format!("{what}: {e:?}"))
}

/// A node without iceoryx2's own SIGINT/SIGTERM handlers (the processes
/// handle their signals themselves).
fn node() -> Result<Node<ipc::Service>> {
    NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| shm_err("creating an iceoryx2 node", e))
}

/// The prefix of the writers' services: writer `k` publishes on
/// `{service}/w/{random id}`, a service of its own, so that the ingest can
/// take one step from each writer in turn (one service with many publishers
/// would always hand out the first writer's steps first).
fn writer_prefix(service: &str) -> String {
    format!("{service}/w/")
}

/// Opens (or creates) one writer's service `name`.
fn open_service(
    node: &Node<ipc::Service>,
    name: &str,
    cfg: &ShmConfig,
) -> Result<PubSubFactory<ipc::Service, [u8], ()>> {
    let sname: ServiceName = name
        .try_into()
        .map_err(|e| ReplayError::Config(format!("shm service name {name:?}: {e:?}")))?;
    node.service_builder(&sname)
        .publish_subscribe::<[u8]>()
        .enable_safe_overflow(false)
        .history_size(0)
        .subscriber_max_buffer_size(cfg.queue)
        .max_publishers(1)
        .max_subscribers(2)
        .max_nodes(4)
        .open_or_create()
        .map_err(|e| {
            shm_err(
                &format!(
                    "opening service {name:?} (do writer and service use the same shm settings?)"
                ),
                e,
            )
        })
}

/// The writer side, for an actor on the service's host. Not `Send`.
pub struct ShmWriter {
    node: Node<ipc::Service>,
    service: PubSubFactory<ipc::Service, [u8], ()>,
    publisher: Publisher<ipc::Service, [u8], ()>,
    timeout: Duration,
}

impl ShmWriter {
    /// Opens (or creates) the service and a publisher; does not wait for
    /// the replay service to be up.
    pub fn connect(cfg: &ShmConfig) -> Result<Self> {
        cfg.validate()?;
        let node = node()?;
        let name = format!(
            "{}{:016x}",
            writer_prefix(&cfg.service),
            rand::random::<u64>()
        );
        let service = open_service(&node, &name, cfg)?;
        let timeout = cfg.send_timeout();
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(cfg.step_bytes())
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(2)
            .set_backpressure_handler(move |info: &BackpressureInfo| {
                if info.elapsed_time < timeout {
                    std::thread::sleep(Duration::from_micros(50));
                    BackpressureAction::Retry
                } else {
                    BackpressureAction::DiscardDataAndFail
                }
            })
            .create()
            .map_err(|e| shm_err("creating a publisher", e))?;
        Ok(Self {
            node,
            service,
            publisher,
            timeout,
        })
    }

    /// Whether a replay service is subscribed now.
    pub fn has_subscriber(&self) -> bool {
        self.service.dynamic_config().number_of_subscribers() > 0
    }

    /// Puts `s` into the service's queue. Blocks while no service is
    /// subscribed or its queue is full, each at most the send timeout; then
    /// fails with [`ReplayError::ShmUndelivered`] (after removing dead
    /// nodes, so that a restarted service is found on the next call). The
    /// table checks the step when it stores it; refusals are counted there.
    pub fn insert(&mut self, s: &InsertStep) -> Result<()> {
        let len = encoded_step_len(s);
        let start = Instant::now();
        loop {
            if !self.has_subscriber() {
                if start.elapsed() >= self.timeout {
                    self.node.try_cleanup_dead_nodes();
                    return Err(ReplayError::ShmUndelivered(self.timeout));
                }
                std::thread::sleep(Duration::from_millis(1));
                continue;
            }
            let mut sample = self
                .publisher
                .loan_slice_uninit(len)
                .map_err(|e| shm_err("loaning shared memory", e))?;
            // Encoded straight into shared memory: one copy of the data.
            let mut cursor = UninitCursor::new(sample.payload_mut());
            encode_step(&mut cursor, s);
            assert_eq!(
                cursor.written(),
                len,
                "encoded_step_len and encode_step disagree"
            );
            // SAFETY: all `len` bytes of the payload were written just above.
            let sample = unsafe { sample.assume_init() };
            match sample.send() {
                Ok(0) => {
                    // The subscriber left between the check and the send:
                    // nothing was delivered; wait for one again.
                    if start.elapsed() >= self.timeout {
                        return Err(ReplayError::ShmUndelivered(self.timeout));
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
                Ok(_) => return Ok(()),
                Err(SendError::UnableToDeliver) => {
                    // The queue stayed full for the whole timeout: the
                    // service is overloaded or dead. Remove dead nodes so a
                    // crashed service's queue does not hold the next step.
                    self.node.try_cleanup_dead_nodes();
                    return Err(ReplayError::ShmUndelivered(self.timeout));
                }
                Err(e) => return Err(shm_err("sending a step", e)),
            }
        }
    }
}

/// Counters of the ingest thread.
#[derive(Debug, Default)]
pub struct ShmStats {
    /// Steps taken from the queue.
    pub received: AtomicU64,
    /// Steps the table stored.
    pub stored: AtomicU64,
    /// Steps refused (undecodable, or refused by the table).
    pub rejected: AtomicU64,
    /// Dead nodes whose resources this service removed (other processes
    /// remove dead nodes too, when they create theirs).
    pub dead_nodes_removed: AtomicU64,
    /// Writers served (their services subscribed), as of the last discovery.
    pub publishers: AtomicU64,
}

/// The service side: a thread that takes steps from shared memory and
/// stores them in a table. Stops (and joins) on [`ShmIngest::stop`] or drop.
pub struct ShmIngest {
    stop: Arc<AtomicBool>,
    stats: Arc<ShmStats>,
    thread: Option<JoinHandle<()>>,
}

impl ShmIngest {
    /// Removes dead nodes, subscribes to the service of `cfg` and starts
    /// storing into `table`. Fails if the subscriber cannot be created.
    pub fn start(table: Arc<Table>, cfg: ShmConfig) -> Result<Self> {
        cfg.validate()?;
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(ShmStats::default());
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let thread = {
            let (stop, stats) = (stop.clone(), stats.clone());
            std::thread::Builder::new()
                .name("replay-shm-ingest".into())
                .spawn(move || ingest(table, cfg, stop, stats, ready_tx))
                .map_err(|e| ReplayError::Shm(format!("spawning the ingest thread: {e}")))?
        };
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(Self {
                stop,
                stats,
                thread: Some(thread),
            }),
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(e)
            }
            Err(_) => {
                let _ = thread.join();
                Err(ReplayError::Shm("the ingest thread died at start".into()))
            }
        }
    }

    /// The thread's counters (shared; they keep counting).
    pub fn stats(&self) -> Arc<ShmStats> {
        self.stats.clone()
    }

    /// Stops the thread after the step in hand (waits for it).
    pub fn stop(mut self) {
        self.halt();
    }

    fn halt(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for ShmIngest {
    fn drop(&mut self) {
        self.halt();
    }
}

/// One writer's service, subscribed.
struct Source {
    name: String,
    service: PubSubFactory<ipc::Service, [u8], ()>,
    subscriber: Subscriber<ipc::Service, [u8], ()>,
}

/// Names of the writers' services now present (iceoryx2's service list).
fn writer_services(prefix: &str) -> Vec<String> {
    let mut names = Vec::new();
    let listed = ipc::Service::list(Config::global_config(), |d| {
        let n = d.static_details.name().as_str();
        if n.starts_with(prefix) {
            names.push(n.to_string());
        }
        CallbackProgression::Continue
    });
    if let Err(e) = listed {
        tracing::warn!("shm: listing services failed: {e:?}");
    }
    names
}

fn ingest(
    table: Arc<Table>,
    cfg: ShmConfig,
    stop: Arc<AtomicBool>,
    stats: Arc<ShmStats>,
    ready: std::sync::mpsc::Sender<Result<()>>,
) {
    let prefix = writer_prefix(&cfg.service);
    let node = match node() {
        Ok(n) => {
            // Stale queues of a crashed earlier service would otherwise keep
            // absorbing steps that nobody reads.
            let cleaned = n.try_cleanup_dead_nodes();
            stats
                .dead_nodes_removed
                .fetch_add(cleaned.cleanups, Ordering::Relaxed);
            let _ = ready.send(Ok(()));
            n
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    let interval = Duration::from_secs_f64(cfg.cleanup_interval_s);
    let discover_every = Duration::from_millis(50).min(interval);
    let mut last_cleanup = Instant::now();
    let mut last_discovery: Option<Instant> = None;
    let mut sources: Vec<Source> = Vec::new();
    let mut idle = 0u32;
    while !stop.load(Ordering::Relaxed) {
        if last_cleanup.elapsed() >= interval {
            let c = node.try_cleanup_dead_nodes();
            if c.cleanups > 0 {
                tracing::info!("shm: removed {} dead node(s)", c.cleanups);
            }
            if c.failed_cleanups > 0 {
                tracing::warn!(
                    "shm: could not remove {} dead node(s) yet",
                    c.failed_cleanups
                );
            }
            stats
                .dead_nodes_removed
                .fetch_add(c.cleanups, Ordering::Relaxed);
            last_cleanup = Instant::now();
        }
        if last_discovery.is_none_or(|t| t.elapsed() >= discover_every) {
            for name in writer_services(&prefix) {
                if sources.iter().any(|s| s.name == name) {
                    continue;
                }
                if sources.len() >= cfg.max_publishers {
                    tracing::warn!(
                        "shm: {} writers already (max_publishers); {name} is not served",
                        sources.len()
                    );
                    break;
                }
                let opened = open_service(&node, &name, &cfg).and_then(|service| {
                    let subscriber = service
                        .subscriber_builder()
                        .buffer_size(cfg.queue)
                        .create()
                        .map_err(|e| shm_err("creating a subscriber", e))?;
                    Ok(Source {
                        name: name.clone(),
                        service,
                        subscriber,
                    })
                });
                match opened {
                    Ok(src) => sources.push(src),
                    Err(e) => tracing::warn!("shm: cannot subscribe to {name}: {e}"),
                }
            }
            // A writer that is gone (dead nodes removed) and whose queue is
            // empty: let its service go.
            sources.retain(|s| {
                s.service.dynamic_config().number_of_publishers() > 0
                    || s.subscriber.has_samples().unwrap_or(false)
            });
            stats
                .publishers
                .store(sources.len() as u64, Ordering::Relaxed);
            last_discovery = Some(Instant::now());
        }
        // One step of each writer in turn.
        let mut got = false;
        for src in &sources {
            let sample = match src.subscriber.receive() {
                Ok(Some(s)) => s,
                Ok(None) => continue,
                Err(e) => {
                    tracing::warn!("shm: receive from {} failed: {e:?}", src.name);
                    continue;
                }
            };
            got = true;
            stats.received.fetch_add(1, Ordering::Relaxed);
            let decoded = decode_step(sample.payload());
            drop(sample);
            let step = match decoded {
                Ok(s) => s,
                Err(e) => {
                    stats.rejected.fetch_add(1, Ordering::Relaxed);
                    table.count_rejected();
                    tracing::warn!("shm: refused a step: {e}");
                    continue;
                }
            };
            match store(&table, step, &stop) {
                Some(Ok(_)) => {
                    stats.stored.fetch_add(1, Ordering::Relaxed);
                }
                Some(Err(ReplayError::Closed)) | None => return,
                Some(Err(e)) => {
                    stats.rejected.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("shm: the table refused a step: {e}");
                }
            }
        }
        if got {
            idle = 0;
        } else {
            // Spin briefly for the next step of a burst, then sleep.
            idle = idle.saturating_add(1);
            if idle < 64 {
                std::thread::yield_now();
            } else {
                std::thread::sleep(Duration::from_micros(200));
            }
        }
    }
}

/// Stores `step`, waiting as long as the rate limiter says (checking `stop`
/// every 100 ms). `None` when stopped first.
fn store(table: &Table, step: InsertStep, stop: &AtomicBool) -> Option<Result<u64>> {
    let step = match table.try_insert(step) {
        Ok(r) => return Some(r),
        Err(step) => *step,
    };
    loop {
        if stop.load(Ordering::Relaxed) {
            return None;
        }
        match table.insert(step.clone(), Duration::from_millis(100)) {
            Err(ReplayError::Timeout { .. }) => continue,
            r => return Some(r),
        }
    }
}
