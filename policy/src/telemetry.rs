//! The policy server's Prometheus families (`safepicking_policy_*`),
//! recorded through the `metrics` facade into the process's recorder
//! (`svc::telemetry`). Every function is cheap and thread-safe.

use ::metrics::{counter, describe_counter, describe_gauge, describe_histogram, gauge, histogram};
use std::time::Duration;

const REQUESTS: &str = "safepicking_policy_requests_total";
const PLANS_STOPPED: &str = "safepicking_policy_plans_stopped_total";
const REJECTED: &str = "safepicking_policy_rejected_total";
const PLANS_RUNNING: &str = "safepicking_policy_plans_running";
const BAD_PARAMETERS: &str = "safepicking_policy_bad_parameters_total";
const BATCHES: &str = "safepicking_policy_batches_total";
const BATCHED_REQUESTS: &str = "safepicking_policy_batched_requests_total";
const VERSION: &str = "safepicking_policy_parameter_version";
const ACT_LATENCY: &str = "safepicking_policy_act_latency_seconds";

/// Installs the process's recorder if nobody did, describes every family
/// and registers each series (without changing its value), so that a scrape
/// shows all of them from the start. Idempotent.
pub fn describe() {
    if let Err(e) = svc::telemetry::install() {
        tracing::warn!(error = %e, "policy metrics are not recorded");
    }
    describe_counter!(REQUESTS, "Requests served, by RPC.");
    describe_counter!(PLANS_STOPPED, "Plans stopped before their end, by reason.");
    describe_counter!(REJECTED, "Malformed requests refused.");
    describe_gauge!(PLANS_RUNNING, "Plans whose simulation is running now.");
    describe_counter!(
        BAD_PARAMETERS,
        "Parameter versions that could not be loaded."
    );
    describe_counter!(BATCHES, "Forward passes.");
    describe_counter!(
        BATCHED_REQUESTS,
        "Act requests answered by the forward passes (divide by batches for the mean batch size)."
    );
    describe_gauge!(VERSION, "Parameter version being served.");
    describe_histogram!(ACT_LATENCY, ::metrics::Unit::Seconds, "Act latency.");
    for rpc in ["act", "plan", "info"] {
        counter!(REQUESTS, "rpc" => rpc).increment(0);
    }
    for reason in ["time_limit", "cancelled"] {
        counter!(PLANS_STOPPED, "reason" => reason).increment(0);
    }
    for c in [REJECTED, BAD_PARAMETERS, BATCHES, BATCHED_REQUESTS] {
        counter!(c).increment(0);
    }
    gauge!(PLANS_RUNNING).increment(0.0);
    let _ = histogram!(ACT_LATENCY);
}

/// Counts one request of `rpc` ("act", "plan" or "info").
pub fn count_request(rpc: &'static str) {
    counter!(REQUESTS, "rpc" => rpc).increment(1);
}

pub fn count_rejected() {
    counter!(REJECTED).increment(1);
}

/// Counts a Plan stopped at the time limit (`cancelled` false) or because
/// its client went away.
pub fn count_plan_stopped(cancelled: bool) {
    let reason = if cancelled { "cancelled" } else { "time_limit" };
    counter!(PLANS_STOPPED, "reason" => reason).increment(1);
}

/// Holds one Plan in `safepicking_policy_plans_running` until dropped.
pub struct PlanRunning(());

/// Marks a Plan as running until the returned guard is dropped.
pub fn plan_running() -> PlanRunning {
    gauge!(PLANS_RUNNING).increment(1.0);
    PlanRunning(())
}

impl Drop for PlanRunning {
    fn drop(&mut self) {
        gauge!(PLANS_RUNNING).decrement(1.0);
    }
}

pub fn count_bad_parameters() {
    counter!(BAD_PARAMETERS).increment(1);
}

/// Counts one forward pass that answered `size` Act requests.
pub fn observe_batch(size: usize) {
    counter!(BATCHES).increment(1);
    counter!(BATCHED_REQUESTS).increment(size as u64);
}

pub fn set_version(v: u64) {
    gauge!(VERSION).set(v as f64);
}

/// Records the latency of one Act.
pub fn observe_latency(d: Duration) {
    histogram!(ACT_LATENCY).record(d.as_secs_f64());
}
