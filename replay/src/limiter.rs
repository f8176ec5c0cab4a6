//! The samples-per-insert rate limiter (DeepMind Reverb's
//! `SampleToInsertRatio`): the ratio as plain state ([`RateLimiter`]), and
//! the waits of blocked writers and samplers ([`Waits`], Reverb's
//! `AwaitCanInsert` / `AwaitCanSample`) on the table's own lock.
//!
//! With `diff = inserts * samples_per_insert - samples`, inserts are allowed
//! while the table is below `min_size_to_sample` or while `diff` stays at or
//! below `spi * min_size + error_buffer`; samples are allowed once
//! `min_size_to_sample` items were inserted and while `diff` stays at or
//! above `spi * min_size - error_buffer`. So over a run, samples stay within
//! `error_buffer` of `samples_per_insert` times the inserts.

use std::sync::{Condvar, MutexGuard};
use std::time::{Duration, Instant};

use crate::error::{ReplayError, Result, Side};

/// Where the table's writers and samplers wait until the limiter lets them
/// go: one condition variable, used with the lock of the table's state and
/// woken ([`Waits::notify`]) after every change of it. Thread-safe.
#[derive(Debug, Default)]
pub struct Waits {
    changed: Condvar,
}

impl Waits {
    /// Wakes every waiter to look again.
    pub fn notify(&self) {
        self.changed.notify_all();
    }

    /// Blocks on `guard` (the table's state) until `allowed` holds, for up
    /// to `timeout`. Before each look `stop` may end the wait with an error
    /// (the table closed, the caller cancelled, its episode evicted
    /// meanwhile); past `timeout`, `timed_out` makes the error. Both get the
    /// state and the time waited so far. Returns the guard, and the time
    /// waited or the error.
    pub fn await_allowed<'a, T>(
        &self,
        mut guard: MutexGuard<'a, T>,
        timeout: Duration,
        allowed: impl Fn(&T) -> bool,
        mut stop: impl FnMut(&mut T, Duration) -> Option<ReplayError>,
        timed_out: impl FnOnce(&mut T, Duration) -> ReplayError,
    ) -> (MutexGuard<'a, T>, Result<Duration>) {
        let start = Instant::now();
        loop {
            let waited = start.elapsed();
            if let Some(e) = stop(&mut guard, waited) {
                return (guard, Err(e));
            }
            if allowed(&guard) {
                return (guard, Ok(waited));
            }
            if waited >= timeout {
                let e = timed_out(&mut guard, waited);
                return (guard, Err(e));
            }
            guard = self
                .changed
                .wait_timeout(guard, timeout - waited)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }
}

/// Rate limiter settings; the defaults are DESIGN.md's replay ratio.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RateLimiterConfig {
    /// Samples per inserted item (the replay ratio).
    pub samples_per_insert: f64,
    /// Items that must have been inserted before the first sample.
    pub min_size_to_sample: u64,
    /// Allowed deviation, in samples, either side of the target.
    pub error_buffer: f64,
}

impl Default for RateLimiterConfig {
    fn default() -> Self {
        Self {
            samples_per_insert: 16.0,
            min_size_to_sample: 1000,
            // 8 batches of 128: wide enough that neither side stalls on a
            // single batch, narrow enough to hold the ratio within 0.1 %.
            error_buffer: 1024.0,
        }
    }
}

impl RateLimiterConfig {
    /// Rejects settings that cannot work, with the reason: non-positive
    /// values, a band too narrow for one sample batch plus one insert (both
    /// sides could then block each other forever), or a minimum size the
    /// table can never hold.
    pub fn validate(&self, sample_batch: usize, capacity: usize) -> Result<()> {
        let bad = |m: String| Err(ReplayError::Config(m));
        if !(self.samples_per_insert > 0.0 && self.samples_per_insert.is_finite()) {
            return bad(format!(
                "samples_per_insert {} must be positive",
                self.samples_per_insert
            ));
        }
        if self.min_size_to_sample == 0 {
            return bad("min_size_to_sample must be at least 1".into());
        }
        if self.min_size_to_sample as usize > capacity {
            return bad(format!(
                "min_size_to_sample {} exceeds the capacity {capacity}: sampling could never start",
                self.min_size_to_sample
            ));
        }
        let need = (self.samples_per_insert + sample_batch as f64) / 2.0;
        if self.error_buffer.is_nan() || self.error_buffer < need {
            return bad(format!(
                "error_buffer {} can deadlock: with batches of {sample_batch} and {} samples per insert \
                 the band (2 x error_buffer) must be at least {} samples wide, so error_buffer >= {need}",
                self.error_buffer,
                self.samples_per_insert,
                2.0 * need
            ));
        }
        Ok(())
    }
}

/// Counters and waiting statistics.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RateLimiter {
    pub cfg: RateLimiterConfig,
    pub inserts: u64,
    pub samples: u64,
    /// Total time inserters and samplers spent blocked.
    pub insert_wait: Duration,
    pub sample_wait: Duration,
}

impl RateLimiter {
    /// A limiter with zero counts.
    pub fn new(cfg: RateLimiterConfig) -> Self {
        Self {
            cfg,
            ..Self::default()
        }
    }

    fn diff(&self, inserts: u64, samples: u64) -> f64 {
        inserts as f64 * self.cfg.samples_per_insert - samples as f64
    }

    fn centre(&self) -> f64 {
        self.cfg.samples_per_insert * self.cfg.min_size_to_sample as f64
    }

    /// Whether `n` more inserts are allowed now.
    pub fn can_insert(&self, n: u64) -> bool {
        self.inserts + n <= self.cfg.min_size_to_sample
            || self.diff(self.inserts + n, self.samples) <= self.centre() + self.cfg.error_buffer
    }

    /// Whether `n` more samples are allowed now.
    pub fn can_sample(&self, n: u64) -> bool {
        self.inserts >= self.cfg.min_size_to_sample
            && self.diff(self.inserts, self.samples + n) >= self.centre() - self.cfg.error_buffer
    }

    /// The largest batch that can ever be sampled at once, once sampling has
    /// started: the band is 2 x error_buffer samples wide, and inserts stop
    /// at its top. `None` when there is no limit (an infinite buffer).
    pub fn max_sample_batch(&self) -> Option<u64> {
        let w = 2.0 * self.cfg.error_buffer;
        (w.is_finite() && w < u64::MAX as f64).then(|| w.floor() as u64)
    }

    /// Counts a wait of `waited` on `side` that ran out, and returns the
    /// timeout error saying why that side had to wait.
    pub fn timed_out(&mut self, side: Side, waited: Duration) -> ReplayError {
        let reason = match side {
            Side::Insert => {
                self.insert_wait += waited;
                self.insert_block_reason()
            }
            Side::Sample => {
                self.sample_wait += waited;
                self.sample_block_reason()
            }
        };
        ReplayError::Timeout {
            side,
            waited,
            reason,
        }
    }

    /// Why an insert has to wait (for error messages).
    pub fn insert_block_reason(&self) -> String {
        format!(
            "samplers are behind: {} samples for {} inserts, the ratio {} allows at most {:.0} more inserts than sampled",
            self.samples,
            self.inserts,
            self.cfg.samples_per_insert,
            self.cfg.error_buffer / self.cfg.samples_per_insert
        )
    }

    /// Why a sample has to wait.
    pub fn sample_block_reason(&self) -> String {
        if self.inserts < self.cfg.min_size_to_sample {
            format!(
                "not enough data: {} of the {} items needed before sampling",
                self.inserts, self.cfg.min_size_to_sample
            )
        } else {
            format!(
                "inserters are behind: {} samples for {} inserts at ratio {}",
                self.samples, self.inserts, self.cfg.samples_per_insert
            )
        }
    }

    /// The achieved samples-per-insert ratio so far (0 before any insert).
    pub fn ratio(&self) -> f64 {
        if self.inserts == 0 {
            0.0
        } else {
            self.samples as f64 / self.inserts as f64
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn band_and_minimum_size() {
        let cfg = RateLimiterConfig {
            samples_per_insert: 16.0,
            min_size_to_sample: 10,
            error_buffer: 100.0,
        };
        cfg.validate(256, 50).unwrap_err();
        cfg.validate(64, 50).unwrap();
        let mut r = RateLimiter::new(cfg);
        assert!(!r.can_sample(1));
        r.inserts = 10;
        assert!(r.can_sample(1));
        // diff = 160 - samples must stay >= 60.
        assert!(r.can_sample(100) && !r.can_sample(101));
        // Inserts: diff <= 260 -> at most 16 inserts ahead at 0 samples.
        assert!(r.can_insert(6) && !r.can_insert(7));
        r.samples = 100;
        assert!(r.can_insert(12) && !r.can_insert(13));
    }

    #[test]
    fn deadlocking_configs_are_explained() {
        let e = RateLimiterConfig {
            error_buffer: 10.0,
            ..Default::default()
        }
        .validate(128, 50_000)
        .unwrap_err()
        .to_string();
        assert!(e.contains("deadlock") && e.contains("72"), "{e}");
        let e = RateLimiterConfig::default()
            .validate(128, 500)
            .unwrap_err()
            .to_string();
        assert!(e.contains("capacity 500"), "{e}");
    }
}
