//! Perception in the loop (issue 17): a pile scanned by the simulated
//! wrist camera along its scan trajectory, detections from the simulated
//! detector, fused into an object-level map ([`mapping::ObjectMap`]).

use std::collections::BTreeSet;
use std::time::Instant;

use mapping::{Assignment, DetectorNoise, Frame, MapConfig, ObjectMap};
use rand::Rng;
use rapier3d::na::Point3;
use rapier3d::prelude::ColliderHandle;
use sim::camera::{render, scan_trajectory, DepthNoise, Intrinsics};
use sim::world::PhysicsWorld;

/// How a pile is scanned.
#[derive(Clone, Copy, Debug)]
pub struct ScanConfig {
    /// Views: the first straight above the bin, the rest around it.
    pub views: usize,
    /// Radius of the circle around the bin (m) and the camera's height.
    pub radius: f64,
    pub height: f64,
    /// The camera (a D435 at a reduced resolution, for speed).
    pub intrinsics: Intrinsics,
    pub depth_noise: Option<DepthNoise>,
    pub detector: DetectorNoise,
    pub map: MapConfig,
}

impl Default for ScanConfig {
    /// 25 views 4 cm apart at 0.7 m, 160 x 120 pixels, a noisy camera and
    /// an imperfect detector.
    fn default() -> Self {
        Self {
            views: 25,
            radius: 0.15,
            height: 0.7,
            intrinsics: Intrinsics::d435(160, 120),
            depth_noise: Some(DepthNoise::default()),
            detector: DetectorNoise::default(),
            map: MapConfig::default(),
        }
    }
}

/// A scanned pile.
pub struct Scan {
    pub map: ObjectMap,
    /// The map identities each pile object was given (more than one: the
    /// tracking lost it; none: never detected away from the image border).
    pub identities: Vec<BTreeSet<u32>>,
    /// Seconds spent rendering the views and fusing them into the map.
    pub render_s: f64,
    pub map_s: f64,
    /// Rays fused (pixels that returned).
    pub rays: usize,
}

/// Scans the objects `colliders` of `world` (object `k` of class
/// `classes[k]`) around the bin at (0.5, 0) with the noise drawn from `rng`.
pub fn scan_pile(
    world: &PhysicsWorld,
    colliders: &[ColliderHandle],
    classes: &[usize],
    cfg: &ScanConfig,
    rng: &mut impl Rng,
) -> Scan {
    let k = cfg.intrinsics;
    let mut map = ObjectMap::new(cfg.map);
    let mut identities = vec![BTreeSet::new(); colliders.len()];
    let (mut render_s, mut map_s, mut rays) = (0.0, 0.0, 0);
    let at = Point3::new(0.5, 0.0, 0.05);
    for pose in scan_trajectory(at, cfg.radius, cfg.height, cfg.views) {
        let t = Instant::now();
        let mut view = render(world, colliders, &pose, k, cfg.map.max_range);
        if let Some(noise) = cfg.depth_noise {
            noise.apply(&mut view, rng);
        }
        let points: Vec<_> = (0..view.range.len()).map(|i| view.point(i)).collect();
        let (objects, detections): (Vec<usize>, Vec<_>) = cfg
            .detector
            .detect(&view.instance, k.width, classes, rng)
            .into_iter()
            .unzip();
        render_s += t.elapsed().as_secs_f64();
        rays += points.iter().flatten().count();
        let frame = Frame {
            intrinsics: k,
            pose,
            points: &points,
            detections: &detections,
        };
        let t = Instant::now();
        let assigned = map.integrate(&frame);
        map_s += t.elapsed().as_secs_f64();
        for (obj, a) in objects.iter().zip(assigned) {
            if let Assignment::Existing(id) | Assignment::New(id) = a {
                identities[*obj].insert(id);
            }
        }
    }
    Scan {
        map,
        identities,
        render_s,
        map_s,
        rays,
    }
}
