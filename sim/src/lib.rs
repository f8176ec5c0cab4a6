//! The SafePicking pile environment on rapier3d.
//!
//! Piles of objects in a bin ([`pile`]), a Panda arm with a suction tool
//! ([`panda`]), top-down heightmap and pose observations ([`observation`]),
//! the paper's and the reference code's action sets ([`actions`]), reward and
//! safety metrics, the [`Environment`] trait that actors drive and its
//! implementation [`PickingEnv`], the Naive and Heuristic baselines, and
//! parallel evaluation and benchmarks.

pub mod actions;
pub mod baselines;
pub mod env;
pub mod error;
pub mod eval;
pub mod grasp;
pub mod objects;
pub mod observation;
pub mod panda;
pub mod pile;
pub mod raycast;
pub mod rrt;
pub mod world;

pub use env::{EnvConfig, Environment, EpisodeInfo, Finish, PickingEnv, PileSource, StepOutcome};
pub use error::{Result, SimError};
pub use observation::Observation;
