//! The SafePicking learner core: the DQN update over the `qnet` networks.
//!
//! * [`loss`]: TD targets, importance-weighted Huber loss, priorities, as
//!   plain functions over tensors.
//! * [`dqn::Dqn`]: online and target networks, Adam ([`adam`]), one update
//!   per batch, soft or hard target updates.
//! * [`checkpoint`]: atomic, complete checkpoints (networks, optimizer,
//!   iteration, configuration), loaded back bit for bit.
//! * [`bench`]: the `safepicking bench learner` measurement.
//!
//! The loop that drives it (the learner process, issue "fleet"):
//!
//! ```no_run
//! # use learner::dqn::{Batch, Dqn};
//! # fn sample() -> Batch { unimplemented!() }
//! # fn write_priorities(_: &[f32]) {}
//! # fn run(dqn: &mut Dqn, dir: &std::path::Path) -> learner::Result<()> {
//! loop {
//!     let batch = sample();                 // from the replay service
//!     let stats = dqn.update(&batch)?;      // NonFiniteLoss stops here, unchanged
//!     write_priorities(&stats.priorities);
//!     if stats.iteration % 1000 == 0 {
//!         learner::checkpoint::save(dir, dqn, 3)?;
//!     }
//! }
//! # }
//! ```

pub mod adam;
pub mod checkpoint;
pub mod dqn;
pub mod error;
pub mod loss;
pub mod worker;

pub use error::{LearnerError, Result};
