//! The one retry policy of the project's clients (the replay client's
//! connect, the actors' sends, the parameter subscription): exponential
//! backoff through `backon`, doubling from a first wait up to a cap.
//!
//! A policy is an iterator of waits; start a fresh one after a success.

use std::time::Duration;

pub use backon::{BackoffBuilder, ExponentialBackoff};

/// Waits of `first`, doubled after each failure up to `max`, without end
/// (or `retries` of them). No jitter: waits are as configured.
pub fn exponential(first: Duration, max: Duration, retries: Option<usize>) -> ExponentialBackoff {
    let b = backon::ExponentialBuilder::new()
        .with_min_delay(first)
        .with_max_delay(max.max(first))
        .with_factor(2.0);
    match retries {
        Some(n) => b.with_max_times(n),
        None => b.without_max_times(),
    }
    .build()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn waits_double_up_to_the_cap_and_stop_after_the_retries() {
        let ms = Duration::from_millis;
        // (backon multiplies by an f32 factor: whole milliseconds compared.)
        let w: Vec<u128> = exponential(ms(100), ms(500), Some(5))
            .map(|d| d.as_millis())
            .collect();
        assert_eq!(w, [100, 200, 400, 500, 500]);
        let mut endless = exponential(ms(100), ms(300), None);
        assert_eq!(endless.nth(1000), Some(ms(300)));
    }
}
