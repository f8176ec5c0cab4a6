//! The replay service's Prometheus families (`safepicking_replay_*`),
//! recorded through the `metrics` facade. The table's state is read when
//! the endpoint is scraped ([`record`]): its counters survive restarts in
//! checkpoints, so they are set to the table's totals rather than counted
//! per process.

use std::sync::atomic::Ordering::Relaxed;

use svc::telemetry::Series;

use crate::shm::ShmStats;
use crate::table::TableInfo;

/// The table's series (and the shared-memory ingest's, when it runs): the
/// one list of their names.
fn series(i: &TableInfo, shm: Option<&ShmStats>) -> Vec<Series> {
    let mut s = vec![
        Series::gauge("safepicking_replay_size_items", "Transitions stored.", i.size as f64),
        Series::gauge(
            "safepicking_replay_capacity_items",
            "Capacity in transitions.",
            i.capacity as f64,
        ),
        Series::gauge(
            "safepicking_replay_episodes",
            "Episodes with stored transitions.",
            i.episodes as f64,
        ),
        Series::counter("safepicking_replay_inserts_total", "Transitions inserted.", i.inserts),
        Series::counter("safepicking_replay_samples_total", "Transitions sampled.", i.samples),
        Series::counter(
            "safepicking_replay_evictions_total",
            "Transitions evicted.",
            i.evictions,
        ),
        Series::counter(
            "safepicking_replay_rejected_total",
            "Malformed or refused requests.",
            i.rejected,
        ),
        Series::counter(
            "safepicking_replay_unknown_priority_keys_total",
            "Priority updates skipped: keys this service never issued (sampled before a restore or reset).",
            i.unknown_keys,
        ),
        Series::gauge(
            "safepicking_replay_samples_per_insert_ratio",
            "Achieved samples per insert.",
            i.ratio,
        ),
        // The facade's counters hold integers: the waits are exported in
        // whole seconds of their exact totals (a rate over a minute still
        // resolves 1/60 of the samplers' time).
        Series::counter(
            "safepicking_replay_insert_wait_seconds_total",
            "Time inserters waited for the rate limiter.",
            i.insert_wait_s as u64,
        ),
        Series::counter(
            "safepicking_replay_sample_wait_seconds_total",
            "Time samplers waited for the rate limiter.",
            i.sample_wait_s as u64,
        ),
        Series::gauge(
            "safepicking_replay_stored_bytes",
            "Bytes of stored observation data.",
            i.bytes as f64,
        ),
    ];
    if let Some(x) = shm {
        s.extend([
            Series::counter(
                "safepicking_replay_shm_received_total",
                "Steps taken from shared memory.",
                x.received.load(Relaxed),
            ),
            Series::counter(
                "safepicking_replay_shm_stored_total",
                "Steps from shared memory that the table stored.",
                x.stored.load(Relaxed),
            ),
            Series::counter(
                "safepicking_replay_shm_rejected_total",
                "Steps from shared memory that were refused.",
                x.rejected.load(Relaxed),
            ),
            Series::counter(
                "safepicking_replay_shm_dead_nodes_removed_total",
                "Dead iceoryx2 nodes whose resources were removed.",
                x.dead_nodes_removed.load(Relaxed),
            ),
            Series::gauge(
                "safepicking_replay_shm_writers",
                "Shared-memory writers connected.",
                x.publishers.load(Relaxed) as f64,
            ),
        ]);
    }
    s
}

/// Installs the process's recorder if nobody did and describes every
/// family. Idempotent.
pub fn describe() {
    if let Err(e) = svc::telemetry::install() {
        tracing::warn!(error = %e, "replay metrics are not recorded");
    }
    series(&TableInfo::default(), Some(&ShmStats::default()))
        .iter()
        .for_each(Series::describe);
}

/// Records the table's statistics `i` (and the shared-memory ingest's, when
/// it runs) as they are now.
pub fn record(i: &TableInfo, shm: Option<&ShmStats>) {
    series(i, shm).iter().for_each(Series::record);
}
