//! The Franka Emika Panda: kinematics (Franka's published modified-DH
//! parameters), damped-least-squares inverse kinematics, a suction tool, and
//! the arm's bodies in a rapier world.
//!
//! # How the arm is driven in rapier
//! Each link is a *kinematic position-based* body whose next pose is set from
//! forward kinematics every physics step. A real Panda under position control
//! tracks its joint trajectory almost perfectly regardless of light contacts,
//! and that is what a kinematic body does: it pushes objects with unbounded
//! force, follows the commanded joint path exactly and deterministically, and
//! costs nothing to solve. A multibody with motors would add a stiff
//! articulated solve per step (slower) and tracking error we would then have
//! to tune away. Contacts between the arm and the objects are still resolved
//! by rapier, so the arm disturbs the pile exactly where it hits it.

use rapier3d::na::{Isometry3, Matrix6, Matrix6x1, Translation3, UnitQuaternion, Vector3};
use rapier3d::prelude::*;

use crate::world::PhysicsWorld;

/// Degrees of freedom.
pub const DOF: usize = 7;

/// Joint configuration (rad).
pub type Joints = [f64; DOF];

/// Modified (Craig) DH rows `(a_{i-1}, d_i, alpha_{i-1})` for joints 1..7 and the flange.
pub const DH: [(f64, f64, f64); 8] = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -std::f64::consts::FRAC_PI_2),
    (0.0, 0.316, std::f64::consts::FRAC_PI_2),
    (0.0825, 0.0, std::f64::consts::FRAC_PI_2),
    (-0.0825, 0.384, -std::f64::consts::FRAC_PI_2),
    (0.0, 0.0, std::f64::consts::FRAC_PI_2),
    (0.088, 0.0, std::f64::consts::FRAC_PI_2),
    (0.0, 0.107, 0.0),
];

/// Franka's joint limits (rad).
pub const JOINT_LIMITS: [(f64, f64); DOF] = [
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
];

/// The reset ("home") configuration.
pub const HOME: Joints = [
    0.0,
    -std::f64::consts::FRAC_PI_4,
    0.0,
    -std::f64::consts::FRAC_PI_2,
    0.0,
    std::f64::consts::FRAC_PI_4,
    std::f64::consts::FRAC_PI_4,
];

/// Length of the suction tool from the flange to the cup's tip (m).
pub const TOOL_LENGTH: f64 = 0.10;
/// Radius of the suction tool (m).
pub const TOOL_RADIUS: f32 = 0.015;

/// Link capsule radii (m), links 0..7; link 7 includes the flange.
const LINK_RADII: [f32; 8] = [0.06, 0.06, 0.06, 0.055, 0.055, 0.05, 0.045, 0.04];

/// Kinematic model with the (shrunk) joint limits used for IK and motion,
/// and the flange-to-tool-tip transform. The link geometry is Franka's
/// published one, shared by the Panda (FER) and the FR3; their joint limits
/// differ (`robot::ArmModel` carries both).
#[derive(Clone, Debug)]
pub struct Panda {
    /// Joint limits after shrinking.
    pub limits: [(f64, f64); DOF],
    /// Flange to tool tip (TCP); the tip's z axis is the suction axis.
    /// Default: [`TOOL_LENGTH`] along the flange's z.
    pub tool: Isometry3<f64>,
}

impl Default for Panda {
    fn default() -> Self {
        Self::new(0.96)
    }
}

/// Settings of [`Panda::ik`].
#[derive(Clone, Copy, Debug)]
pub struct IkParams {
    pub max_iterations: usize,
    /// Position tolerance (m).
    pub tol_position: f64,
    /// Orientation tolerance (rad).
    pub tol_rotation: f64,
    /// Damping factor lambda.
    pub damping: f64,
}

impl Default for IkParams {
    fn default() -> Self {
        Self {
            max_iterations: 200,
            tol_position: 1e-4,
            tol_rotation: 1e-3,
            damping: 0.05,
        }
    }
}

fn dh_transform(a: f64, d: f64, alpha: f64, theta: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_euler_angles(alpha, 0.0, 0.0),
    ) * Isometry3::translation(a, 0.0, 0.0)
        * Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_euler_angles(0.0, 0.0, theta),
        )
        * Isometry3::translation(0.0, 0.0, d)
}

impl Panda {
    /// Model with joint ranges shrunk about their centres to `fraction` (0.96 in the spec).
    pub fn new(fraction: f64) -> Self {
        Self::with_limits(
            &JOINT_LIMITS,
            fraction,
            Isometry3::translation(0.0, 0.0, TOOL_LENGTH),
        )
    }

    /// A model with the joint ranges `limits` (rad) shrunk about their
    /// centres to `fraction`, and the flange-to-tip transform `tool`.
    pub fn with_limits(limits: &[(f64, f64); DOF], fraction: f64, tool: Isometry3<f64>) -> Self {
        let mut limits = *limits;
        for l in &mut limits {
            let mid = 0.5 * (l.0 + l.1);
            let half = 0.5 * (l.1 - l.0) * fraction;
            *l = (mid - half, mid + half);
        }
        Self { limits, tool }
    }

    /// The tool's tip in link 7's frame (the flange is 0.107 m along its z).
    fn tool_tip_in_link7(&self) -> Point<f32> {
        let t = self.tool.translation.vector.cast::<f32>();
        Point::new(t.x, t.y, 0.107 + t.z)
    }

    /// Whether `q` is within the limits.
    pub fn within_limits(&self, q: &Joints) -> bool {
        q.iter()
            .zip(&self.limits)
            .all(|(v, (lo, hi))| *v >= *lo - 1e-9 && *v <= *hi + 1e-9)
    }

    /// World poses of link frames 1..7 and of the flange (index 7).
    pub fn frames(&self, q: &Joints) -> [Isometry3<f64>; 8] {
        let mut out = [Isometry3::identity(); 8];
        let mut t = Isometry3::identity();
        for (i, (a, d, alpha)) in DH.iter().enumerate() {
            let theta = if i < DOF { q[i] } else { 0.0 };
            t *= dh_transform(*a, *d, *alpha, theta);
            out[i] = t;
        }
        out
    }

    /// Pose of the suction tool's tip (TCP); its z axis is the suction axis,
    /// pointing out of the cup.
    pub fn tool_pose(&self, q: &Joints) -> Isometry3<f64> {
        self.frames(q)[7] * self.tool
    }

    /// Geometric Jacobian of the TCP (rows: linear x y z, angular x y z).
    pub fn jacobian(&self, q: &Joints) -> rapier3d::na::Matrix6xX<f64> {
        let frames = self.frames(q);
        let pe = (frames[7] * self.tool).translation.vector;
        let mut j = rapier3d::na::Matrix6xX::<f64>::zeros(DOF);
        for (i, f) in frames.iter().take(DOF).enumerate() {
            let z = f.rotation * Vector3::z();
            let p = f.translation.vector;
            let lin = z.cross(&(pe - p));
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&lin);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
        }
        j
    }

    /// Damped-least-squares IK for the TCP pose `target`, starting at `seed`.
    /// Returns a configuration within the limits whose TCP is within the
    /// tolerances of `target`, or `None`. Pure function; never panics.
    pub fn ik(&self, target: &Isometry3<f64>, seed: &Joints, params: &IkParams) -> Option<Joints> {
        let mut q = *seed;
        self.clamp(&mut q);
        let lambda2 = params.damping * params.damping;
        for _ in 0..params.max_iterations {
            let t = self.tool_pose(&q);
            let ep = target.translation.vector - t.translation.vector;
            let er = (target.rotation * t.rotation.inverse()).scaled_axis();
            if ep.norm() < params.tol_position && er.norm() < params.tol_rotation {
                return Some(q);
            }
            let j = self.jacobian(&q);
            let mut e = Matrix6x1::<f64>::zeros();
            e.fixed_view_mut::<3, 1>(0, 0).copy_from(&ep);
            e.fixed_view_mut::<3, 1>(3, 0).copy_from(&er);
            let jjt: Matrix6<f64> = &j * j.transpose() + Matrix6::identity() * lambda2;
            let y = jjt.cholesky()?.solve(&e);
            let dq = j.transpose() * y;
            let max = dq.amax();
            let scale = if max > 0.3 { 0.3 / max } else { 1.0 };
            for k in 0..DOF {
                q[k] += dq[k] * scale;
            }
            self.clamp(&mut q);
        }
        None
    }

    /// [`Panda::ik`] from `seed`, then from a fixed sequence of perturbed
    /// seeds (deterministic) when that fails, to escape local minima.
    pub fn ik_with_restarts(
        &self,
        target: &Isometry3<f64>,
        seed: &Joints,
        params: &IkParams,
    ) -> Option<Joints> {
        if let Some(q) = self.ik(target, seed, params) {
            return Some(q);
        }
        // A fixed low-discrepancy set of offsets (golden-ratio sequence), so
        // that results never depend on a random number generator.
        const RESTARTS: usize = 8;
        let phi = 0.618_033_988_749_895_f64;
        for r in 1..=RESTARTS {
            let mut q = *seed;
            for (k, v) in q.iter_mut().enumerate() {
                let u = ((r * (k + 3)) as f64 * phi).fract() * 2.0 - 1.0;
                *v += 0.5 * u;
            }
            self.clamp(&mut q);
            if let Some(q) = self.ik(target, &q, params) {
                return Some(q);
            }
        }
        None
    }

    fn clamp(&self, q: &mut Joints) {
        for (v, (lo, hi)) in q.iter_mut().zip(&self.limits) {
            *v = v.clamp(*lo, *hi);
        }
    }
}

/// Converts a double-precision pose to rapier's single precision.
pub fn to_f32(p: &Isometry3<f64>) -> Isometry<f32> {
    p.cast::<f32>()
}

/// Converts a rapier pose to double precision.
pub fn to_f64(p: &Isometry<f32>) -> Isometry3<f64> {
    p.cast::<f64>()
}

/// The arm's bodies in a world: a fixed base and seven kinematic links; the
/// suction tool is a collider on link 7 (so a fixed joint to link 7 is the
/// suction).
#[derive(Clone, Debug)]
pub struct ArmBodies {
    pub base: RigidBodyHandle,
    pub links: [RigidBodyHandle; DOF],
    /// Every collider of the arm, tool included.
    pub colliders: Vec<ColliderHandle>,
    /// The suction tool's collider (on link 7).
    pub tool: ColliderHandle,
}

/// Capsule segments of link `i` (0 = base) in its own frame.
fn link_segments(i: usize) -> Vec<(Point<f32>, Point<f32>)> {
    let o = Point::origin();
    match i {
        0 => vec![(o, Point::new(0.0, 0.0, 0.333))],
        1 => vec![(o, o)],
        2 => vec![(o, Point::new(0.0, -0.316, 0.0))],
        3 => vec![(o, Point::new(0.0825, 0.0, 0.0))],
        4 => vec![
            (o, Point::new(-0.0825, 0.0, 0.0)),
            (
                Point::new(-0.0825, 0.0, 0.0),
                Point::new(-0.0825, 0.384, 0.0),
            ),
        ],
        5 => vec![(o, o)],
        6 => vec![(o, Point::new(0.088, 0.0, 0.0))],
        _ => vec![(o, Point::new(0.0, 0.0, 0.107))],
    }
}

/// The arm's collision shapes at `q` in the world frame, as [`ArmBodies`]
/// builds them: `(body index, pose, shape)` with body 0 the fixed base,
/// 1..=7 the links, and the suction tool last (on body 7, `is_tool`).
/// For planners that check configurations without a physics world.
pub fn arm_shapes(panda: &Panda, q: &Joints) -> Vec<ArmShape> {
    let frames = panda.frames(q);
    let mut out = Vec::new();
    for i in 0..=DOF {
        // As in ArmBodies::spawn: the base at the origin, link i at frames[i - 1].
        let pose = if i == 0 {
            Isometry::identity()
        } else {
            to_f32(&frames[i - 1])
        };
        for (a, b) in link_segments(i) {
            let shape = if (b - a).norm() < 1e-6 {
                SharedShape::ball(LINK_RADII[i])
            } else {
                SharedShape::capsule(a, b, LINK_RADII[i])
            };
            let pose = if (b - a).norm() < 1e-6 {
                pose * Isometry::translation(a.x, a.y, a.z)
            } else {
                pose
            };
            out.push(ArmShape {
                body: i,
                pose,
                shape,
                is_tool: false,
            });
        }
    }
    let (a, b) = tool_segment(panda);
    out.push(ArmShape {
        body: DOF,
        pose: to_f32(&frames[DOF - 1]),
        shape: SharedShape::capsule(a, b, TOOL_RADIUS),
        is_tool: true,
    });
    out
}

/// The tool capsule's axis in link 7's frame: from the flange towards the
/// tip, inset by the radius so that the capsule ends exactly at the tip.
fn tool_segment(panda: &Panda) -> (Point<f32>, Point<f32>) {
    let flange = Point::new(0.0, 0.0, 0.107);
    let tip = panda.tool_tip_in_link7();
    let axis = (tip - flange).try_normalize(1e-9).unwrap_or_else(Vector::z);
    (flange + axis * TOOL_RADIUS, tip - axis * TOOL_RADIUS)
}

/// One collision shape of the arm (see [`arm_shapes`]).
#[derive(Clone)]
pub struct ArmShape {
    /// 0 = the fixed base, 1..=7 the links.
    pub body: usize,
    pub pose: Isometry<f32>,
    pub shape: SharedShape,
    pub is_tool: bool,
}

impl ArmBodies {
    /// Adds the arm at configuration `q`.
    pub fn spawn(world: &mut PhysicsWorld, panda: &Panda, q: &Joints) -> Self {
        let frames = panda.frames(q);
        let mut colliders = Vec::new();
        let mut add = |world: &mut PhysicsWorld, body: RigidBodyHandle, i: usize| {
            for (a, b) in link_segments(i) {
                let co = if (b - a).norm() < 1e-6 {
                    ColliderBuilder::ball(LINK_RADII[i]).translation(a.coords)
                } else {
                    ColliderBuilder::capsule_from_endpoints(a, b, LINK_RADII[i])
                };
                let co = co.density(0.0).friction(0.5);
                colliders.push(
                    world
                        .colliders
                        .insert_with_parent(co, body, &mut world.bodies),
                );
            }
        };
        let base = world.bodies.insert(RigidBodyBuilder::fixed());
        add(world, base, 0);
        let mut links = [RigidBodyHandle::invalid(); DOF];
        for i in 0..DOF {
            let body = world
                .bodies
                .insert(RigidBodyBuilder::kinematic_position_based().position(to_f32(&frames[i])));
            add(world, body, i + 1);
            links[i] = body;
        }
        // The suction tool: a capsule from the flange to the tip, the tip's
        // sphere ending exactly at the tool tip.
        let (a, b) = tool_segment(panda);
        let tool = ColliderBuilder::capsule_from_endpoints(a, b, TOOL_RADIUS)
            .density(0.0)
            .friction(1.0);
        let tool = world
            .colliders
            .insert_with_parent(tool, links[DOF - 1], &mut world.bodies);
        colliders.push(tool);
        Self {
            base,
            links,
            colliders,
            tool,
        }
    }

    /// Commands configuration `q` for the end of the next physics step
    /// (kinematic motion: touched objects are pushed). With `teleport`, the
    /// links jump there at once without imparting velocity.
    pub fn set_joints(&self, world: &mut PhysicsWorld, panda: &Panda, q: &Joints, teleport: bool) {
        let frames = panda.frames(q);
        for (i, h) in self.links.iter().enumerate() {
            let pose = to_f32(&frames[i]);
            let body = &mut world.bodies[*h];
            if teleport {
                body.set_position(pose, true);
                body.set_next_kinematic_position(pose);
            } else {
                body.set_next_kinematic_position(pose);
            }
        }
    }

    /// Pose of link 7's body frame (where the suction joint is anchored).
    pub fn link7_pose(&self, world: &PhysicsWorld) -> Isometry<f32> {
        *world.bodies[self.links[DOF - 1]].position()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn arm_shapes_match_the_bodies_in_a_world() {
        let p = Panda::default();
        let q = [0.3, -0.2, 0.1, -2.2, 0.4, 1.9, 0.2];
        let mut world = PhysicsWorld::new();
        let arm = ArmBodies::spawn(&mut world, &p, &q);
        let shapes = arm_shapes(&p, &q);
        assert_eq!(shapes.len(), arm.colliders.len());
        for (s, h) in shapes.iter().zip(&arm.colliders) {
            let co = &world.colliders[*h];
            let a = s.shape.compute_aabb(&s.pose);
            let b = co.compute_aabb();
            assert!((a.mins - b.mins).norm() < 1e-4 && (a.maxs - b.maxs).norm() < 1e-4);
            assert_eq!(s.is_tool, *h == arm.tool);
        }
    }

    #[test]
    fn limits_are_shrunk_to_96_percent() {
        let p = Panda::default();
        for (l, r) in p.limits.iter().zip(JOINT_LIMITS) {
            assert!(((l.1 - l.0) - 0.96 * (r.1 - r.0)).abs() < 1e-12);
            assert!((l.0 + l.1 - r.0 - r.1).abs() < 1e-12);
        }
        assert!(p.within_limits(&HOME));
    }

    #[test]
    fn zero_configuration_matches_published_geometry() {
        // At q = 0 with q4 = 0 the flange is at x = 0.088, z = 0.333+0.316+0.384-0.107.
        let p = Panda::new(1.0);
        let f = p.frames(&[0.0; 7])[7];
        let t = f.translation.vector;
        assert!((t.x - 0.088).abs() < 1e-9 && t.y.abs() < 1e-9, "{t}");
        assert!((t.z - (0.333 + 0.316 + 0.384 - 0.107)).abs() < 1e-9, "{t}");
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let p = Panda::default();
        let q = [0.1, -0.5, 0.2, -2.0, 0.3, 1.5, 0.4];
        let j = p.jacobian(&q);
        let h = 1e-6;
        let base = p.tool_pose(&q);
        for i in 0..DOF {
            let mut q2 = q;
            q2[i] += h;
            let d = (p.tool_pose(&q2).translation.vector - base.translation.vector) / h;
            for r in 0..3 {
                assert!((j[(r, i)] - d[r]).abs() < 1e-4, "joint {i} row {r}");
            }
        }
    }

    #[test]
    fn ik_round_trip_within_1mm() {
        let p = Panda::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut solved = 0;
        for _ in 0..50 {
            // Targets near home, like the poses an episode visits.
            let mut q = HOME;
            for (k, v) in q.iter_mut().enumerate() {
                let (lo, hi) = p.limits[k];
                *v = (*v + rng.gen_range(-0.6..0.6)).clamp(lo, hi);
            }
            let target = p.tool_pose(&q);
            let Some(sol) = p.ik(&target, &HOME, &IkParams::default()) else {
                continue;
            };
            solved += 1;
            let got = p.tool_pose(&sol);
            let err = (got.translation.vector - target.translation.vector).norm();
            assert!(err < 1e-3, "position error {err}");
            assert!(got.rotation.angle_to(&target.rotation) < 1e-2);
            assert!(p.within_limits(&sol));
        }
        assert!(solved >= 45, "only {solved}/50 reachable targets solved");
    }
}
