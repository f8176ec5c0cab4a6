//! The workloads of `safepicking bench` (the drivers and their argument
//! types are in `commands::bench`): kept in the binary, out of the library
//! crates, and built only on their public interfaces.

pub mod fleet;
pub mod learner;
pub mod policy;
pub mod replay;
pub mod sim;
