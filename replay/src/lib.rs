//! The SafePicking replay buffer core, in the spirit of DeepMind Reverb:
//! episode-shaped storage (each observation stored once, transitions refer
//! to (episode, step)), selectors ([`selectors`]), the samples-per-insert
//! rate limiter ([`limiter`]), and the thread-safe [`table::Table`] with
//! blocking, time-limited insert and sample.
//!
//! The loop around it (writers are actors, the sampler is the learner):
//!
//! ```no_run
//! # use replay::table::{Table, TableConfig, InsertStep};
//! # use std::time::Duration;
//! # fn step() -> InsertStep { unimplemented!() }
//! let table = Table::new(TableConfig::default())?;
//! table.insert(step(), Duration::from_secs(10))?;         // actor side; may wait
//! let batch = table.sample(128, Duration::from_secs(10))?; // learner side; may wait
//! let prios: Vec<(u64, f64)> = batch.iter().map(|s| (s.key, 0.5)).collect();
//! table.update_priorities(&prios)?;
//! # Ok::<(), replay::ReplayError>(())
//! ```

pub mod checkpoint;
pub mod codec;
pub mod error;
pub mod grpc;
pub mod limiter;
pub mod packed;
pub mod selectors;
pub mod shm;
pub mod step;
pub mod table;
pub mod telemetry;

pub use error::{ReplayError, Result, Side};
pub use packed::PackedObservation;
