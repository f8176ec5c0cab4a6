//! What the policy sees (DESIGN.md section 2, "Observations"): a top-down
//! heightmap around the grasp point, the object-level pose observation, the
//! end-effector history, and the pose noise model.

use rand::Rng;
use rand_distr::{Distribution, Normal};
use rapier3d::prelude::*;

use crate::raycast::RayScene;
use crate::world::PhysicsWorld;

pub use types::{
    Observation, EE_HISTORY, HEIGHTMAP_RESOLUTION, HEIGHTMAP_SIZE, MAX_OBJECTS, POSE_DIM,
};

/// Height of the virtual camera's ray origins (m).
const RAY_TOP: f32 = 1.5;

/// Pose noise ranges; per episode the scale and the miss threshold are drawn
/// uniformly from these ranges (equal ends mean a fixed value).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NoiseConfig {
    /// Noise scale range: sigma = 0.01 * scale m (position), 0.03 * scale (quaternion).
    pub scale: [f32; 2],
    /// Objects with visibility below this (drawn from the range) are missed.
    pub miss_threshold: [f32; 2],
}

impl NoiseConfig {
    /// Training-time noise of the reference code's released models.
    pub const TRAINING: NoiseConfig = NoiseConfig {
        scale: [0.0, 2.0],
        miss_threshold: [0.2, 0.4],
    };
    /// The reference evaluation with noise.
    pub const EVALUATION: NoiseConfig = NoiseConfig {
        scale: [0.3, 0.3],
        miss_threshold: [0.2, 0.5],
    };

    /// Draws one episode's noise.
    pub fn sample<R: Rng>(&self, rng: &mut R) -> EpisodeNoise {
        let draw = |r: [f32; 2], rng: &mut R| {
            if r[1] > r[0] {
                rng.gen_range(r[0]..r[1])
            } else {
                r[0]
            }
        };
        EpisodeNoise {
            scale: draw(self.scale, rng),
            miss_threshold: draw(self.miss_threshold, rng),
        }
    }
}

/// The noise drawn for one episode.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeNoise {
    pub scale: f32,
    pub miss_threshold: f32,
}

/// One object as the pose observation is built from it.
#[derive(Clone, Copy, Debug)]
pub struct ObjectState {
    pub class: usize,
    pub pose: Isometry<f32>,
    pub visibility: f32,
}

/// Builds the pose observation rows and mask. With noise, objects whose
/// visibility is below the miss threshold are left out (the target too, as
/// in the reference: its row is then missing and no row carries the target
/// flag), and Gaussian noise is added to positions and raw quaternions (then
/// renormalised). Deterministic for a given `rng` state. The environment
/// calls it once per episode (open loop).
pub fn pose_observation<R: Rng>(
    objects: &[ObjectState],
    target: usize,
    grasp_xy: [f32; 2],
    num_classes: usize,
    noise: Option<(EpisodeNoise, &mut R)>,
) -> (Vec<f32>, Vec<bool>) {
    let row = 1 + num_classes + POSE_DIM;
    let mut rows = vec![0.0f32; MAX_OBJECTS * row];
    let mut mask = vec![false; MAX_OBJECTS];
    let mut noise = noise;
    let mut k = 0;
    for (i, o) in objects.iter().enumerate() {
        if k == MAX_OBJECTS {
            break;
        }
        if let Some((n, _)) = &noise {
            if o.visibility < n.miss_threshold {
                continue;
            }
        }
        let mut p = o.pose.translation.vector;
        let q = o.pose.rotation.quaternion();
        let mut q = [q.i, q.j, q.k, q.w];
        if let Some((n, rng)) = noise.as_mut() {
            if n.scale > 0.0 {
                let pn = Normal::new(0.0f32, 0.01 * n.scale).expect("positive sigma");
                let qn = Normal::new(0.0f32, 0.03 * n.scale).expect("positive sigma");
                for v in p.iter_mut() {
                    *v += pn.sample(*rng);
                }
                for v in q.iter_mut() {
                    *v += qn.sample(*rng);
                }
                let norm = q.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-6);
                q.iter_mut().for_each(|v| *v /= norm);
            }
        }
        let r = &mut rows[k * row..(k + 1) * row];
        r[0] = if i == target { 1.0 } else { 0.0 };
        r[1 + o.class.min(num_classes - 1)] = 1.0;
        r[1 + num_classes] = p.x - grasp_xy[0];
        r[2 + num_classes] = p.y - grasp_xy[1];
        r[3 + num_classes] = p.z;
        r[4 + num_classes..8 + num_classes].copy_from_slice(&q);
        mask[k] = true;
        k += 1;
    }
    (rows, mask)
}

/// The 7 numbers of a tool pose in the history (grasp xy subtracted).
pub fn ee_pose_row(pose: &Isometry<f32>, grasp_xy: [f32; 2]) -> [f32; POSE_DIM] {
    let t = pose.translation.vector;
    let q = pose.rotation.quaternion();
    [
        t.x - grasp_xy[0],
        t.y - grasp_xy[1],
        t.z,
        q.i,
        q.j,
        q.k,
        q.w,
    ]
}

/// Renders the `2 x size x size` heightmap centred at `center` by casting
/// rays straight down against `colliders` (the arm is not among them, so it
/// never occludes the pile). Pixels that hit nothing are ground: height 0.
pub fn render_heightmap(
    world: &PhysicsWorld,
    colliders: &[ColliderHandle],
    target: Option<usize>,
    center: [f32; 2],
    size: usize,
    resolution: f32,
) -> Vec<f32> {
    let mut out = vec![0.0f32; 2 * size * size];
    let scene = RayScene::new(world, colliders);
    let dir = vector![0.0, 0.0, -1.0];
    let half = size as f32 / 2.0;
    let mut candidates: Vec<usize> = Vec::with_capacity(colliders.len());
    for r in 0..size {
        let y = center[1] - (r as f32 + 0.5 - half) * resolution;
        for c in 0..size {
            let x = center[0] + (c as f32 + 0.5 - half) * resolution;
            candidates.clear();
            for k in 0..colliders.len() {
                let a = scene.aabb(k);
                if x >= a.mins.x && x <= a.maxs.x && y >= a.mins.y && y <= a.maxs.y {
                    candidates.push(k);
                }
            }
            if candidates.is_empty() {
                continue;
            }
            let ray = Ray::new(Point::new(x, y, RAY_TOP), dir);
            if let Some((k, hit)) = scene.cast(candidates.iter().copied(), &ray, RAY_TOP + 1.0) {
                out[r * size + c] = (RAY_TOP - hit.time_of_impact).max(0.0);
                if Some(k) == target {
                    out[size * size + r * size + c] = 1.0;
                }
            }
        }
    }
    out
}

/// A visible surface point of one collider from straight above.
#[derive(Clone, Copy, Debug)]
pub struct SurfacePoint {
    pub point: Point<f32>,
    /// Outward surface normal, pointing up (z >= 0).
    pub normal: Vector<f32>,
    /// Every raster point within the clearance radius is also visible
    /// surface of the same collider, no higher than 1 cm above this one.
    pub clear: bool,
}

/// The surface points of `colliders[which]` that are the first hit from
/// straight above, on a raster of `resolution` m over its bounding box, with
/// their clearance (see [`SurfacePoint::clear`]) for radius `clearance` m.
pub fn visible_surface(
    world: &PhysicsWorld,
    colliders: &[ColliderHandle],
    which: usize,
    resolution: f32,
    clearance: f32,
) -> Vec<SurfacePoint> {
    let aabb = world.colliders[colliders[which]].compute_aabb();
    let pad = (clearance / resolution).ceil() as usize;
    let nx = ((aabb.maxs.x - aabb.mins.x) / resolution).ceil().max(1.0) as usize + 2 * pad;
    let ny = ((aabb.maxs.y - aabb.mins.y) / resolution).ceil().max(1.0) as usize + 2 * pad;
    let x0 = aabb.mins.x - pad as f32 * resolution;
    let y0 = aabb.mins.y - pad as f32 * resolution;
    let dir = vector![0.0, 0.0, -1.0];
    let scene = RayScene::new(world, colliders);
    // Per raster cell: Some(height) where `which` is the visible surface.
    let mut grid: Vec<Option<f32>> = vec![None; nx * ny];
    let mut hits = Vec::new();
    for ix in 0..nx {
        let x = x0 + (ix as f32 + 0.5) * resolution;
        for iy in 0..ny {
            let y = y0 + (iy as f32 + 0.5) * resolution;
            let ray = Ray::new(Point::new(x, y, RAY_TOP), dir);
            if let Some((k, hit)) = scene.cast(0..colliders.len(), &ray, RAY_TOP + 1.0) {
                if k == which {
                    let mut n = hit.normal;
                    if n.z < 0.0 {
                        n = -n;
                    }
                    let p = ray.point_at(hit.time_of_impact);
                    grid[ix * ny + iy] = Some(p.z);
                    hits.push((ix, iy, p, n));
                }
            }
        }
    }
    let r = clearance / resolution;
    let r2 = r * r;
    hits.into_iter()
        .map(|(ix, iy, point, normal)| {
            let mut clear = true;
            'scan: for dx in -(pad as isize)..=pad as isize {
                for dy in -(pad as isize)..=pad as isize {
                    if (dx * dx + dy * dy) as f32 > r2 {
                        continue;
                    }
                    let (jx, jy) = (ix as isize + dx, iy as isize + dy);
                    let cell = if jx < 0 || jy < 0 || jx >= nx as isize || jy >= ny as isize {
                        None
                    } else {
                        grid[jx as usize * ny + jy as usize]
                    };
                    if !matches!(cell, Some(z) if z < point.z + 0.01) {
                        clear = false;
                        break 'scan;
                    }
                }
            }
            SurfacePoint {
                point,
                normal,
                clear,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn heightmap_of_a_known_box() {
        // A 0.1 x 0.2 x 0.05 box centred at (0.521, -0.011) on the ground
        // (edges between pixel centres).
        let mut w = PhysicsWorld::new();
        let b = w
            .bodies
            .insert(RigidBodyBuilder::fixed().translation(vector![0.521, -0.011, 0.025]));
        let co = w.colliders.insert_with_parent(
            ColliderBuilder::cuboid(0.05, 0.1, 0.025),
            b,
            &mut w.bodies,
        );
        let n = HEIGHTMAP_SIZE;
        let res = HEIGHTMAP_RESOLUTION;
        let hm = render_heightmap(&w, &[co], Some(0), [0.5, 0.0], n, res);
        let mut area = 0usize;
        for r in 0..n {
            for c in 0..n {
                let x = 0.5 + (c as f32 + 0.5 - 64.0) * res;
                let y = 0.0 - (r as f32 + 0.5 - 64.0) * res;
                let inside = (x - 0.521).abs() < 0.05 && (y + 0.011).abs() < 0.1;
                let h = hm[r * n + c];
                let m = hm[n * n + r * n + c];
                if inside {
                    assert!((h - 0.05).abs() < 1e-4, "height {h} at ({x}, {y})");
                    assert_eq!(m, 1.0);
                    area += 1;
                } else {
                    assert_eq!((h, m), (0.0, 0.0), "outside at ({x}, {y})");
                }
            }
        }
        // 25 x 50 pixels of 4 mm.
        assert_eq!(area, 25 * 50);
    }

    #[test]
    fn pose_rows_masking_and_noise() {
        let objs = [
            ObjectState {
                class: 2,
                pose: Isometry::translation(0.6, 0.1, 0.05),
                visibility: 0.5,
            },
            ObjectState {
                class: 0,
                pose: Isometry::translation(0.4, 0.0, 0.02),
                visibility: 0.1,
            },
        ];
        let (rows, mask) =
            pose_observation::<rand_chacha::ChaCha8Rng>(&objs, 0, [0.5, 0.0], 7, None);
        assert_eq!(rows.len(), 8 * 15);
        assert_eq!(mask, [true, true, false, false, false, false, false, false]);
        let want = [
            1., 0., 0., 1., 0., 0., 0., 0., 0.1, 0.1, 0.05, 0., 0., 0., 1.,
        ];
        for (g, w) in rows[..15].iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{:?}", &rows[..15]);
        }
        assert!(rows[30..].iter().all(|v| *v == 0.0));
        // With noise: the low-visibility non-target object is missed.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let n = EpisodeNoise {
            scale: 1.0,
            miss_threshold: 0.2,
        };
        let (rows, mask) = pose_observation(&objs, 0, [0.5, 0.0], 7, Some((n, &mut rng)));
        assert_eq!(mask.iter().filter(|m| **m).count(), 1);
        assert!((rows[8] - 0.1).abs() < 0.05 && (rows[8] - 0.1).abs() > 1e-6);
        let qn: f32 = rows[11..15].iter().map(|v| v * v).sum();
        assert!((qn - 1.0).abs() < 1e-5);
    }
}
