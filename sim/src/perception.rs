//! Where the policy's observation of a pile comes from (issue 17): the
//! simulator's ground truth with the pose noise model (the default), or a
//! perception stack run on the pile before the grasp, such as the
//! object-level map of a wrist-camera scan (`fleet::perception`). The
//! environment asks it once per episode, as the reference estimates the
//! poses once at reset.

use std::sync::Arc;

use rapier3d::prelude::ColliderHandle;

use crate::error::Result;
use crate::world::PhysicsWorld;

/// A pile as it lies before the grasp, for a perception stack to look at.
pub struct Scene<'a> {
    pub world: &'a PhysicsWorld,
    /// The pile's objects (not the arm).
    pub colliders: &'a [ColliderHandle],
    /// Each object's class.
    pub classes: &'a [usize],
    /// The object the episode picks (the stack decides which of its own
    /// objects that is).
    pub target: usize,
    /// The pile's seed: perception noise is drawn from it.
    pub seed: u64,
}

/// What a perception stack made of one pile.
pub trait PerceivedPile: Send {
    /// The target's grasp point (world frame, m): the environment grasps
    /// the target's visible surface point nearest to it. `None`: the stack
    /// did not find the target, and the pile gives no episode.
    fn grasp_point(&self) -> Option<[f32; 3]>;
    /// The `2 x size x size` heightmap and target mask centred at `center`,
    /// laid out as [`crate::observation::render_heightmap`]'s.
    fn heightmap(&self, center: [f32; 2], size: usize, resolution: f32) -> Vec<f32>;
    /// The pose rows and mask, laid out as
    /// [`crate::observation::pose_observation`]'s.
    fn pose_rows(&self, grasp_xy: [f32; 2], num_classes: usize) -> (Vec<f32>, Vec<bool>);
}

/// A perception stack. Called from the evaluation's worker threads, so it
/// must be `Sync`; deterministic for a given scene.
pub trait Perceiver: Send + Sync {
    /// Perceives `scene`.
    fn perceive(&self, scene: &Scene<'_>) -> Result<Box<dyn PerceivedPile>>;
}

/// Which observations an environment builds: the ground truth (with
/// [`crate::EnvConfig::noise`] when set), or those of a [`Perceiver`]. Not
/// part of a configuration file (code sets it, as `safepicking eval
/// --perception mapped` does); two values are equal when they are the same
/// stack.
#[derive(Clone, Default)]
pub struct Perception(pub Option<Arc<dyn Perceiver>>);

impl Perception {
    /// Observations from `p`.
    pub fn by(p: impl Perceiver + 'static) -> Self {
        Self(Some(Arc::new(p)))
    }
}

impl std::fmt::Debug for Perception {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() {
            "Perception(stack)"
        } else {
            "Perception(ground truth)"
        })
    }
}

impl PartialEq for Perception {
    fn eq(&self, other: &Self) -> bool {
        match (&self.0, &other.0) {
            (None, None) => true,
            (Some(a), Some(b)) => Arc::ptr_eq(a, b),
            _ => false,
        }
    }
}
