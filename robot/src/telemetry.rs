//! `safepicking_robot_*` metrics, through the `metrics` facade (rendered by
//! whichever recorder the process installed; none: no cost).

use crate::attempt::{AttemptRecord, Outcome};

/// Counts `rec` in the robot's families: attempts by outcome, robot
/// errors, waypoints run, the attempt's wall time and parameter version.
pub fn record_attempt(rec: &AttemptRecord) {
    let outcome = match rec.outcome {
        Outcome::Planned => "planned",
        Outcome::Refused => "refused",
        Outcome::Completed => "completed",
        Outcome::RobotError => "robot-error",
        Outcome::Stopped => "stopped",
    };
    metrics::counter!("safepicking_robot_attempts_total", "outcome" => outcome).increment(1);
    if rec.outcome == Outcome::RobotError {
        metrics::counter!("safepicking_robot_errors_total").increment(1);
    }
    let reached: usize = rec
        .stages
        .iter()
        .filter_map(|s| s.executed.as_ref())
        .map(|e| e.reached.len())
        .sum();
    metrics::counter!("safepicking_robot_waypoints_total").increment(reached as u64);
    metrics::histogram!("safepicking_robot_attempt_seconds").record(rec.wall_s);
    if let Some(p) = &rec.plan {
        metrics::gauge!("safepicking_robot_parameter_version").set(p.version as f64);
    }
    if let Some(a) = rec.heightmap_difference.predicted_area {
        metrics::gauge!("safepicking_robot_predicted_heightmap_change_m2").set(a as f64);
    }
}

/// Describes the families (once per process, before the first scrape).
pub fn describe() {
    metrics::describe_counter!(
        "safepicking_robot_attempts_total",
        "Extraction attempts by outcome (planned = dry run)"
    );
    metrics::describe_counter!(
        "safepicking_robot_errors_total",
        "Attempts that ended with a robot error"
    );
    metrics::describe_counter!(
        "safepicking_robot_waypoints_total",
        "Joint waypoints the arm reached"
    );
    metrics::describe_histogram!(
        "safepicking_robot_attempt_seconds",
        metrics::Unit::Seconds,
        "Wall time of an attempt, planning included"
    );
    metrics::describe_gauge!(
        "safepicking_robot_parameter_version",
        "Parameter version of the last attempt's plan"
    );
    metrics::describe_gauge!(
        "safepicking_robot_predicted_heightmap_change_m2",
        "Simulated heightmap change (m^2) of the last attempt's plan on its scene"
    );
}
