//! The replay service's Prometheus families (`safepicking_replay_*`),
//! recorded through the `metrics` facade. The table's state is read when
//! the endpoint is scraped ([`record`]): its counters survive restarts in
//! checkpoints, so they are set to the table's totals rather than counted
//! per process.

use std::sync::atomic::Ordering::Relaxed;

use ::metrics::{counter, describe_counter, describe_gauge, gauge};

use crate::shm::ShmStats;
use crate::table::TableInfo;

const GAUGES: [(&str, &str); 6] = [
    ("safepicking_replay_size_items", "Transitions stored."),
    (
        "safepicking_replay_capacity_items",
        "Capacity in transitions.",
    ),
    (
        "safepicking_replay_episodes",
        "Episodes with stored transitions.",
    ),
    (
        "safepicking_replay_samples_per_insert_ratio",
        "Achieved samples per insert.",
    ),
    (
        "safepicking_replay_stored_bytes",
        "Bytes of stored observation data.",
    ),
    (
        "safepicking_replay_shm_writers",
        "Shared-memory writers connected.",
    ),
];

const COUNTERS: [(&str, &str); 11] = [
    ("safepicking_replay_inserts_total", "Transitions inserted."),
    ("safepicking_replay_samples_total", "Transitions sampled."),
    ("safepicking_replay_evictions_total", "Transitions evicted."),
    ("safepicking_replay_rejected_total", "Malformed or refused requests."),
    (
        "safepicking_replay_unknown_priority_keys_total",
        "Priority updates skipped: keys this service never issued (sampled before a restore or reset).",
    ),
    ("safepicking_replay_insert_wait_seconds_total", "Time inserters waited for the rate limiter."),
    ("safepicking_replay_sample_wait_seconds_total", "Time samplers waited for the rate limiter."),
    ("safepicking_replay_shm_received_total", "Steps taken from shared memory."),
    ("safepicking_replay_shm_stored_total", "Steps from shared memory that the table stored."),
    ("safepicking_replay_shm_rejected_total", "Steps from shared memory that were refused."),
    (
        "safepicking_replay_shm_dead_nodes_removed_total",
        "Dead iceoryx2 nodes whose resources were removed.",
    ),
];

/// Installs the process's recorder if nobody did and describes every
/// family. Idempotent.
pub fn describe() {
    if let Err(e) = svc::telemetry::install() {
        tracing::warn!(error = %e, "replay metrics are not recorded");
    }
    for (name, help) in GAUGES {
        describe_gauge!(name, help);
    }
    for (name, help) in COUNTERS {
        describe_counter!(name, help);
    }
}

/// Records the table's statistics `i` (and the shared-memory ingest's, when
/// it runs) as they are now.
pub fn record(i: &TableInfo, shm: Option<&ShmStats>) {
    gauge!("safepicking_replay_size_items").set(i.size as f64);
    gauge!("safepicking_replay_capacity_items").set(i.capacity as f64);
    gauge!("safepicking_replay_episodes").set(i.episodes as f64);
    gauge!("safepicking_replay_samples_per_insert_ratio").set(i.ratio);
    gauge!("safepicking_replay_stored_bytes").set(i.bytes as f64);
    counter!("safepicking_replay_inserts_total").absolute(i.inserts);
    counter!("safepicking_replay_samples_total").absolute(i.samples);
    counter!("safepicking_replay_evictions_total").absolute(i.evictions);
    counter!("safepicking_replay_rejected_total").absolute(i.rejected);
    counter!("safepicking_replay_unknown_priority_keys_total").absolute(i.unknown_keys);
    // The facade's counters hold integers: the waits are exported in whole
    // seconds of their exact totals (a rate over a minute still resolves
    // 1/60 of the samplers' time).
    counter!("safepicking_replay_insert_wait_seconds_total").absolute(i.insert_wait_s as u64);
    counter!("safepicking_replay_sample_wait_seconds_total").absolute(i.sample_wait_s as u64);
    if let Some(x) = shm {
        counter!("safepicking_replay_shm_received_total").absolute(x.received.load(Relaxed));
        counter!("safepicking_replay_shm_stored_total").absolute(x.stored.load(Relaxed));
        counter!("safepicking_replay_shm_rejected_total").absolute(x.rejected.load(Relaxed));
        counter!("safepicking_replay_shm_dead_nodes_removed_total")
            .absolute(x.dead_nodes_removed.load(Relaxed));
        gauge!("safepicking_replay_shm_writers").set(x.publishers.load(Relaxed) as f64);
    }
}
