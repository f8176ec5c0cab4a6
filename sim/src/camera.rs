//! A simulated RGB-D wrist camera (issue 17): depth and instance
//! segmentation rendered from the scene by exact ray casts ([`RayScene`]),
//! with a pinhole model of a RealSense D435 and a depth-noise model.
//!
//! Frames: the camera's optical frame has x right, y down and z forward
//! (ROS's `camera_color_optical_frame`); `pose` maps it into the world.
//! Pixels whose ray leaves the scene see the ground plane z = 0 (instance
//! `None`), or nothing beyond `max_range` (depth NaN).

use rand::Rng;
use rand_distr::{Distribution, Normal};
use rapier3d::na::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rapier3d::prelude::*;

use crate::raycast::RayScene;
use crate::world::PhysicsWorld;

pub use types::Intrinsics;

/// One rendered view.
#[derive(Clone, Debug)]
pub struct DepthView {
    pub intrinsics: Intrinsics,
    /// Optical frame to world.
    pub pose: Isometry3<f64>,
    /// Distance along each pixel's ray (m), row-major; NaN: no return.
    pub range: Vec<f32>,
    /// Which of the rendered colliders (an index into the list given to
    /// [`render`]) each pixel sees; `None`: the ground, or nothing.
    pub instance: Vec<Option<usize>>,
}

impl DepthView {
    /// The world point of pixel `i` (row-major), if it returned.
    pub fn point(&self, i: usize) -> Option<Point3<f64>> {
        let r = self.range[i];
        if !r.is_finite() {
            return None;
        }
        let w = self.intrinsics.width;
        let d = Vector3::from(self.intrinsics.ray(i % w, i / w)) * r as f64;
        Some(self.pose * Point3::from(d))
    }
}

/// A camera at `eye` looking at `at`, image rows pointing down along the
/// world's -z as far as possible (`eye` not straight above `at` is not
/// needed: a vertical view uses the world y axis as the image's up).
pub fn look_at(eye: Point3<f64>, at: Point3<f64>) -> Isometry3<f64> {
    let z = (at - eye).normalize();
    let up = if z.cross(&Vector3::z()).norm() < 1e-6 {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let x = z.cross(&up).normalize();
    let y = z.cross(&x);
    let r = Rotation3::from_basis_unchecked(&[x, y, z]);
    Isometry3::from_parts(
        Translation3::from(eye.coords),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// The scan trajectory over a pile: the first view straight above `at`
/// from `height`, then `views - 1` views around a circle at that height,
/// spiralling out to `radius` over the first quarter turn, all looking at
/// `at`. The reference camera looks from about
/// (0.5, 0, 0.7) m at the bin; steps of a few centimetres between views keep
/// the map's identities easy to follow, as in a continuous scan.
pub fn scan_trajectory(
    at: Point3<f64>,
    radius: f64,
    height: f64,
    views: usize,
) -> Vec<Isometry3<f64>> {
    let top = Point3::new(at.x, at.y, height);
    let around = views.saturating_sub(1);
    std::iter::once(look_at(top, at))
        .chain((0..around).map(|i| {
            let a = std::f64::consts::TAU * i as f64 / around as f64;
            look_at(
                Point3::new(at.x + radius * a.cos(), at.y + radius * a.sin(), height),
                at,
            )
        }))
        .take(views)
        .collect()
}

/// Where the wrist camera sits on the arm: its optical frame in the tool
/// tip's frame (the hand-eye calibration). The default puts a D435 beside
/// the suction tool as on the reference robot: 6 cm off the tool axis and
/// 5 cm back from the tip, looking along the tool axis.
pub fn default_hand_eye() -> Isometry3<f64> {
    Isometry3::translation(0.06, 0.0, -0.05)
}

/// The scan as the arm makes it: for each wanted camera pose of `views`,
/// the joint configuration whose forward kinematics with `hand_eye` puts
/// the camera there (IK seeded by the previous view's solution, from
/// home), and the camera pose those joints give. Views the arm cannot
/// reach are left out.
pub fn arm_views(
    panda: &crate::panda::Panda,
    hand_eye: &Isometry3<f64>,
    views: &[Isometry3<f64>],
) -> Vec<(crate::panda::Joints, Isometry3<f64>)> {
    let params = crate::panda::IkParams::default();
    let mut seed = crate::panda::HOME;
    let to_tool = hand_eye.inverse();
    let mut out = Vec::with_capacity(views.len());
    // The image's roll about the optical axis does not matter to the map:
    // quarter turns of it are tried where the wrist cannot reach the first.
    let rolls = [0.0, 0.5, -0.5, 1.0]
        .map(|t: f64| Isometry3::rotation(Vector3::z() * t * std::f64::consts::PI));
    for v in views {
        let reached = rolls
            .iter()
            .find_map(|roll| panda.ik_with_restarts(&(v * roll * to_tool), &seed, &params));
        if let Some(q) = reached {
            seed = q;
            out.push((q, panda.tool_pose(&q) * hand_eye));
        }
    }
    out
}

/// Renders `colliders` of `world` (the arm is not among them) from `pose`,
/// up to `max_range` m.
pub fn render(
    world: &PhysicsWorld,
    colliders: &[ColliderHandle],
    pose: &Isometry3<f64>,
    intrinsics: Intrinsics,
    max_range: f64,
) -> DepthView {
    let scene = RayScene::new(world, colliders);
    let n = intrinsics.width * intrinsics.height;
    let (mut range, mut instance) = (vec![f32::NAN; n], vec![None; n]);
    let origin = pose.translation.vector;
    for v in 0..intrinsics.height {
        for u in 0..intrinsics.width {
            let d = pose.rotation * Vector3::from(intrinsics.ray(u, v));
            let ray = Ray::new(
                Point::new(origin.x as f32, origin.y as f32, origin.z as f32),
                vector![d.x as f32, d.y as f32, d.z as f32],
            );
            let i = v * intrinsics.width + u;
            let ground = (d.z < 0.0).then(|| -origin.z / d.z);
            let limit = ground.unwrap_or(max_range).min(max_range) as f32;
            match scene.cast(0..colliders.len(), &ray, limit) {
                Some((k, hit)) => {
                    range[i] = hit.time_of_impact;
                    instance[i] = Some(k);
                }
                None => {
                    if let Some(t) = ground.filter(|t| *t <= max_range) {
                        range[i] = t as f32;
                    }
                }
            }
        }
    }
    DepthView {
        intrinsics,
        pose: *pose,
        range,
        instance,
    }
}

/// Depth noise and drop-outs of a stereo depth camera: the range error grows
/// with the square of the distance (`sigma = base + quadratic * z^2`, m),
/// and each pixel returns nothing with probability `dropout`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DepthNoise {
    pub base: f64,
    pub quadratic: f64,
    pub dropout: f64,
}

impl Default for DepthNoise {
    /// About the D435's RMS error at 0.5-0.7 m (2 mm at 0.6 m) and a few
    /// per cent of invalid pixels.
    fn default() -> Self {
        Self {
            base: 0.0005,
            quadratic: 0.004,
            dropout: 0.02,
        }
    }
}

impl DepthNoise {
    /// Perturbs `view` in place with draws from `rng`.
    pub fn apply<R: Rng>(&self, view: &mut DepthView, rng: &mut R) {
        for r in view.range.iter_mut().filter(|r| r.is_finite()) {
            if rng.gen::<f64>() < self.dropout {
                *r = f32::NAN;
                continue;
            }
            let z = *r as f64;
            let sigma = self.base + self.quadratic * z * z;
            let e = Normal::new(0.0, sigma).expect("finite sigma").sample(rng);
            *r = (z + e).max(0.0) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn pixels_and_projection_agree() {
        let k = Intrinsics::d435(160, 120);
        assert!((k.fx - 153.75).abs() < 1e-9 && (k.fy - 153.75).abs() < 1e-9);
        for (u, v) in [(0, 0), (80, 60), (159, 119), (17, 101)] {
            let p = Vector3::from(k.ray(u, v)) * 0.8;
            assert_eq!(k.project([p.x, p.y, p.z]), Some((u, v)));
        }
        assert_eq!(k.project([0.0, 0.0, -1.0]), None);
    }

    #[test]
    fn a_box_below_a_camera_is_seen_at_its_distance_with_its_instance() {
        let mut world = PhysicsWorld::new();
        world.add_ground(0.5);
        let body = world
            .bodies
            .insert(RigidBodyBuilder::fixed().translation(vector![0.5, 0.0, 0.05]));
        let co = ColliderBuilder::cuboid(0.05, 0.05, 0.05).build();
        let h = world
            .colliders
            .insert_with_parent(co, body, &mut world.bodies);
        let pose = look_at(Point3::new(0.5, 0.0, 0.7), Point3::new(0.5, 0.0, 0.0));
        let k = Intrinsics::d435(64, 48);
        let view = render(&world, &[h], &pose, k, 2.0);
        let centre = 24 * 64 + 32;
        // The box's top is at z = 0.1, 0.6 m below the camera.
        assert_eq!(view.instance[centre], Some(0));
        assert!(
            (view.range[centre] - 0.6).abs() < 0.002,
            "{}",
            view.range[centre]
        );
        let p = view.point(centre).unwrap();
        assert!((p.z - 0.1).abs() < 1e-3 && (p.x - 0.5).abs() < 0.01, "{p}");
        // A corner pixel sees the ground, about 0.7 m down along its ray.
        assert_eq!(view.instance[0], None);
        let g = view.point(0).unwrap();
        assert!(g.z.abs() < 1e-4, "{g}");
        // The box covers the pixels whose rays pass within 5 cm of its axis.
        let seen = view.instance.iter().filter(|i| i.is_some()).count();
        let side = 0.1 / 0.6 * k.fx; // pixels across the top face
        assert!(
            (seen as f64 - side * side).abs() < 4.0 * side,
            "{seen} vs {}",
            side * side
        );
        // Beyond the range: nothing.
        let short = render(&world, &[h], &pose, k, 0.5);
        assert!(short.range.iter().all(|r| r.is_nan()));
    }

    #[test]
    fn depth_noise_grows_with_distance_and_drops_pixels() {
        let k = Intrinsics::d435(100, 100);
        let mut view = DepthView {
            intrinsics: k,
            pose: Isometry3::identity(),
            range: vec![0.6; 10_000],
            instance: vec![None; 10_000],
        };
        let noise = DepthNoise::default();
        noise.apply(&mut view, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
        let ok: Vec<f64> = view
            .range
            .iter()
            .filter(|r| r.is_finite())
            .map(|r| *r as f64)
            .collect();
        let dropped = 1.0 - ok.len() as f64 / 10_000.0;
        assert!((dropped - 0.02).abs() < 0.006, "{dropped}");
        let mean = ok.iter().sum::<f64>() / ok.len() as f64;
        let sd = (ok.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / ok.len() as f64).sqrt();
        let want = 0.0005 + 0.004 * 0.36;
        assert!(
            (mean - 0.6).abs() < 1e-4 && (sd / want - 1.0).abs() < 0.05,
            "{mean} {sd}"
        );
    }
}
