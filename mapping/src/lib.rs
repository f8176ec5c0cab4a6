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
//! - [`pose`]: pose estimation of a mapped object against its class's
//!   model (ICP from several starts, scored by inliers and by model points
//!   in known-free space) and the agreement rule for replacing it by the
//!   model (ADD < 0.02 m, ADD-S < 0.01 m for symmetric classes, and no
//!   disagreeing hypothesis scoring nearly as well).
//! - [`metric`]: the paper's real-world safety metric, the change between
//!   heightmaps scanned before and after an extraction.

pub mod detector;
pub mod map;
pub mod metric;
pub mod octree;
pub mod pose;
pub mod tracking;

pub use detector::DetectorNoise;
pub use map::{Frame, MapConfig, MappedObject, ObjectMap};
pub use octree::{Key, Limits, OccupancyOctree, SensorModel};
pub use pose::{Agreement, Model, PoseConfig, PoseEstimate};
pub use tracking::{Assignment, Detection, Mask, Tracker, TrackingConfig};
