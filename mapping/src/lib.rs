//! Object-level mapping from depth views, the first half of the paper's
//! system (section III, after MoreFusion): per-object occupancy maps fused
//! over several views. Synchronous and pure Rust.
//!
//! - [`detector`]: a simulated instance detector (missed objects, eroded
//!   masks, confidence scores) over the simulator's instance images.
//! - [`octree`]: an occupancy octree with OctoMap's log-odds sensor model
//!   (hit 0.7, miss 0.4, clamped to 0.12-0.97, 0.01 m cells by default):
//!   free space along each ray, occupied at its end.
//! - [`tracking`]: object identities across views, by matching each view's
//!   detections with the mapped objects rendered into it (IoU >= 0.4 or
//!   coverage >= 0.9, confidence >= 0.75, nothing new from the image's
//!   outer 10 %).
//! - [`map`]: the object-level map that fuses views (free space in the
//!   background's octree, each ray's end in its object's), renders itself
//!   into a view for tracking, and gives the planner its heightmap.
//! - [`metric`]: the paper's real-world safety metric, the change between
//!   heightmaps scanned before and after an extraction.

pub mod detector;
pub mod map;
pub mod metric;
pub mod octree;
pub mod tracking;

pub use detector::DetectorNoise;
pub use map::{Frame, MapConfig, MappedObject, ObjectMap};
pub use octree::{Key, OccupancyOctree, SensorModel};
pub use tracking::{Assignment, Detection, Mask, Tracker, TrackingConfig};
