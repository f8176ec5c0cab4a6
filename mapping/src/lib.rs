//! Object-level mapping from depth views, the first half of the paper's
//! system (section III, after MoreFusion): per-object occupancy maps fused
//! over several views. Synchronous and pure Rust.
//!
//! - [`octree`]: an occupancy octree with OctoMap's log-odds sensor model
//!   (hit 0.7, miss 0.4, clamped to 0.12-0.97, 0.01 m cells by default):
//!   free space along each ray, occupied at its end.

pub mod octree;

pub use octree::{Key, OccupancyOctree, SensorModel};
