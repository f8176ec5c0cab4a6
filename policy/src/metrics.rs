//! Prometheus metrics of the policy server (`safepicking_policy_*`).

use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::Mutex;
use std::time::Duration;

/// Upper bounds (s) of the latency histogram buckets.
pub const LATENCY_BUCKETS: [f64; 12] = [
    0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0,
];

#[derive(Default)]
struct Histogram {
    counts: [u64; LATENCY_BUCKETS.len()],
    sum: f64,
    count: u64,
}

/// Counters and histograms; thread-safe.
#[derive(Default)]
pub struct Metrics {
    act: AtomicU64,
    plan: AtomicU64,
    info: AtomicU64,
    rejected: AtomicU64,
    plans_over_time: AtomicU64,
    plans_cancelled: AtomicU64,
    plans_running: AtomicU64,
    bad_parameters: AtomicU64,
    batches: AtomicU64,
    batched_requests: AtomicU64,
    version: AtomicU64,
    latency: Mutex<Histogram>,
}

impl Metrics {
    pub fn count_request(&self, rpc: &str) {
        match rpc {
            "act" => &self.act,
            "plan" => &self.plan,
            _ => &self.info,
        }
        .fetch_add(1, Relaxed);
    }

    pub fn count_rejected(&self) {
        self.rejected.fetch_add(1, Relaxed);
    }

    /// Counts a Plan stopped at the time limit (`cancelled` false) or
    /// because its client went away.
    pub fn count_plan_stopped(&self, cancelled: bool) {
        if cancelled {
            &self.plans_cancelled
        } else {
            &self.plans_over_time
        }
        .fetch_add(1, Relaxed);
    }

    /// Marks a Plan as running until the returned guard is dropped.
    pub fn plan_running(&self) -> PlanRunning<'_> {
        self.plans_running.fetch_add(1, Relaxed);
        PlanRunning(&self.plans_running)
    }

    /// Plans whose simulation is running now.
    pub fn plans_running(&self) -> u64 {
        self.plans_running.load(Relaxed)
    }

    /// (stopped at the time limit, cancelled by their client) so far.
    pub fn plans_stopped(&self) -> (u64, u64) {
        (
            self.plans_over_time.load(Relaxed),
            self.plans_cancelled.load(Relaxed),
        )
    }

    pub fn count_bad_parameters(&self) {
        self.bad_parameters.fetch_add(1, Relaxed);
    }

    pub fn observe_batch(&self, size: usize) {
        self.batches.fetch_add(1, Relaxed);
        self.batched_requests.fetch_add(size as u64, Relaxed);
    }

    pub fn set_version(&self, v: u64) {
        self.version.store(v, Relaxed);
    }

    /// Records the latency of one Act.
    pub fn observe_latency(&self, d: Duration) {
        let s = d.as_secs_f64();
        let mut h = self.latency.lock().unwrap_or_else(|p| p.into_inner());
        for (i, b) in LATENCY_BUCKETS.iter().enumerate() {
            if s <= *b {
                h.counts[i] += 1;
            }
        }
        h.sum += s;
        h.count += 1;
    }

    /// (forward passes, Act requests they answered) so far.
    pub fn batch_counts(&self) -> (u64, u64) {
        (
            self.batches.load(Relaxed),
            self.batched_requests.load(Relaxed),
        )
    }

    /// Requests refused as malformed.
    pub fn rejected(&self) -> u64 {
        self.rejected.load(Relaxed)
    }

    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        let mut s = String::new();
        s.push_str("# HELP safepicking_policy_requests_total Requests served, by RPC.\n");
        s.push_str("# TYPE safepicking_policy_requests_total counter\n");
        for (rpc, c) in [
            ("act", &self.act),
            ("plan", &self.plan),
            ("info", &self.info),
        ] {
            s.push_str(&format!(
                "safepicking_policy_requests_total{{rpc=\"{rpc}\"}} {}\n",
                c.load(Relaxed)
            ));
        }
        s.push_str("# HELP safepicking_policy_plans_stopped_total Plans stopped before their end, by reason.\n# TYPE safepicking_policy_plans_stopped_total counter\n");
        for (reason, c) in [
            ("time_limit", &self.plans_over_time),
            ("cancelled", &self.plans_cancelled),
        ] {
            s.push_str(&format!(
                "safepicking_policy_plans_stopped_total{{reason=\"{reason}\"}} {}\n",
                c.load(Relaxed)
            ));
        }
        let mut one = |name: &str, kind: &str, help: &str, v: f64| {
            s.push_str(&format!(
                "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {v}\n"
            ));
        };
        one(
            "safepicking_policy_rejected_total",
            "counter",
            "Malformed requests refused.",
            self.rejected.load(Relaxed) as f64,
        );
        one(
            "safepicking_policy_plans_running",
            "gauge",
            "Plans whose simulation is running now.",
            self.plans_running.load(Relaxed) as f64,
        );
        one(
            "safepicking_policy_bad_parameters_total",
            "counter",
            "Parameter versions that could not be loaded.",
            self.bad_parameters.load(Relaxed) as f64,
        );
        one(
            "safepicking_policy_batches_total",
            "counter",
            "Forward passes.",
            self.batches.load(Relaxed) as f64,
        );
        one(
            "safepicking_policy_batched_requests_total",
            "counter",
            "Act requests answered by the forward passes (divide by batches for the mean batch size).",
            self.batched_requests.load(Relaxed) as f64,
        );
        one(
            "safepicking_policy_parameter_version",
            "gauge",
            "Parameter version being served.",
            self.version.load(Relaxed) as f64,
        );
        let h = self.latency.lock().unwrap_or_else(|p| p.into_inner());
        s.push_str("# HELP safepicking_policy_act_latency_seconds Act latency.\n");
        s.push_str("# TYPE safepicking_policy_act_latency_seconds histogram\n");
        for (i, b) in LATENCY_BUCKETS.iter().enumerate() {
            s.push_str(&format!(
                "safepicking_policy_act_latency_seconds_bucket{{le=\"{b}\"}} {}\n",
                h.counts[i]
            ));
        }
        s.push_str(&format!(
            "safepicking_policy_act_latency_seconds_bucket{{le=\"+Inf\"}} {}\n",
            h.count
        ));
        s.push_str(&format!(
            "safepicking_policy_act_latency_seconds_sum {}\nsafepicking_policy_act_latency_seconds_count {}\n",
            h.sum, h.count
        ));
        s
    }
}

/// Holds one Plan in [`Metrics::plans_running`] until dropped.
pub struct PlanRunning<'a>(&'a AtomicU64);

impl Drop for PlanRunning<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Relaxed);
    }
}
