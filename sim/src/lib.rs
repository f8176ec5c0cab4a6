//! The SafePicking pile environment on rapier3d.
//!
//! Piles of objects in a bin ([`pile`]), a Panda arm with a suction tool
//! ([`panda`]), top-down heightmap and pose observations ([`observation`]),
//! the paper's and the reference code's action sets ([`actions`]), reward and
//! safety metrics, the [`Environment`] trait that actors drive and its
//! implementation [`PickingEnv`], the Naive and Heuristic baselines, and
//! parallel evaluation and benchmarks.

/// `FromStr` and `Display` for a fieldless enum from one table of its
/// names (the names of its serde form too): `named!(Type, "what", Variant =
/// "name", ...)`. The parse error names `what` and lists the names.
macro_rules! named {
    ($ty:ident, $what:literal, $($variant:ident = $name:literal),+ $(,)?) => {
        impl std::str::FromStr for $ty {
            type Err = $crate::SimError;
            fn from_str(s: &str) -> $crate::Result<Self> {
                match s {
                    $($name => Ok(Self::$variant),)+
                    _ => Err($crate::SimError::Config(format!(
                        "unknown {} {s:?}: expected {}",
                        $what,
                        [$($name),+].join(", ")
                    ))),
                }
            }
        }

        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(match self {
                    $(Self::$variant => $name,)+
                })
            }
        }
    };
}

pub mod actions;
pub mod baselines;
pub mod camera;
pub mod env;
pub mod error;
pub mod eval;
pub mod grasp;
pub mod objects;
pub mod observation;
pub mod panda;
pub mod perception;
pub mod pile;
pub mod raycast;
pub mod rrt;
pub mod world;

pub use env::{
    EnvConfig, Environment, EpisodeInfo, Finish, JointSpeedNorm, PickingEnv, PileSource,
    StepOutcome, SuctionStiffness,
};
pub use error::{Result, SimError};
pub use observation::Observation;
