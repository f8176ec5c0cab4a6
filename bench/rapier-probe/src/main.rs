//! rapier3d 0.22 (the pinned release) against the newest release on the same
//! workload: settled piles (cached pile files) stepped for one second each,
//! every body awake, the simulator's settings (1/240 s, 3 solver iterations,
//! 90 Hz contacts), the same convex parts (dumped by `sim`'s `dump_classes`
//! example, with `sim`'s mass properties: uniform density and the URDF's
//! centre of mass, since 2026-12-24; before, the uniform centre). Alternates
//! the two engines ROUNDS times and prints steps/s and how far the piles
//! drift, for each. Piles settled by 0.22 are not at rest in 0.36's contact
//! model, so the drift here is the distance between the two equilibria, not
//! 0.36's stability (the `piles` mode measures that).
//! `rapier-probe CLASSES.json PILE_DIR [PILES] [ROUNDS]`
//!
//! With `piles` as second argument it instead generates piles with each
//! release from the same seeds by `sim::pile`'s procedure ([`pile`]) and
//! measures the time, the steps, and how well each release's own piles rest:
//! `rapier-probe CLASSES.json piles FIRST_SEED COUNT VARIANT...`, each
//! VARIANT `0.22` or `0.36` with optional `:key=value,...` settings
//! ([`engines`]); the variants alternate pile by pile. With `PROBE_DUMP`
//! set it also prints each pile's objects and its steps per phase (drops,
//! lowering, final settle), to compare with `sim`'s.
//!
//! With `episodes` it replays the Heuristic's end motion recorded by `sim`'s
//! `episode_trace` example on each release ([`episode`]):
//! `rapier-probe CLASSES.json episodes TRACE.json VARIANT...`.
use std::time::Instant;

mod engines;
mod episode;
mod pile;

#[derive(serde::Deserialize)]
pub struct Class {
    mass: f32,
    friction: f32,
    /// The URDF's centre of mass, which `sim` puts in place of the
    /// uniform-density one (the inertia stays the uniform one).
    com: [f32; 3],
    /// Convex parts (vertices in the class frame).
    parts: Vec<Vec<[f32; 3]>>,
    /// Boxes and cylinders (the built-in `ycb7` set).
    #[serde(default)]
    prims: Vec<Prim>,
}

/// A box (`cuboid`: half extents) or a cylinder along its local y
/// (`cylinder`: half height, radius) at `pose` (x y z, quaternion x y z w).
#[derive(serde::Deserialize)]
pub struct Prim {
    cuboid: Option<[f32; 3]>,
    cylinder: Option<[f32; 2]>,
    pose: [f32; 7],
}

struct Obj {
    class: usize,
    pos: [f32; 3],
    quat: [f32; 4], // x y z w
}

fn read_pile(path: &std::path::Path) -> Vec<Obj> {
    let b = std::fs::read(path).expect("pile");
    let n = b[28] as usize;
    let f = |o: usize| f32::from_le_bytes(b[o..o + 4].try_into().unwrap());
    (0..n)
        .map(|i| {
            let o = 32 + 36 * i;
            Obj {
                class: u16::from_le_bytes([b[o], b[o + 1]]) as usize,
                pos: [f(o + 4), f(o + 8), f(o + 12)],
                quat: [f(o + 16), f(o + 20), f(o + 24), f(o + 28)],
            }
        })
        .collect()
}

/// Inserts class `c` at `pose` as a dynamic body of its convex parts and
/// primitives, with `sim`'s mass properties (uniform density, the URDF's
/// centre of mass), and returns its handle: the same code for both
/// releases, whose point type (`$point`), identity pose, pose setter and
/// pose conversion (`$pose_of`, from `[f32; 7]`) differ.
#[macro_export]
macro_rules! insert_body {
    ($bodies:expr, $colliders:expr, $c:expr, $pose:expr, $point:ty, $identity:expr, $set_pose:ident, $pose_of:expr) => {{
        let mut parts: Vec<_> = $c
            .parts
            .iter()
            .map(|p| {
                let pts: Vec<$point> = p.iter().map(|v| <$point>::new(v[0], v[1], v[2])).collect();
                ($identity, SharedShape::convex_hull(&pts).expect("hull"))
            })
            .collect();
        for p in &$c.prims {
            let shape = match (p.cuboid, p.cylinder) {
                (Some(h), _) => SharedShape::cuboid(h[0], h[1], h[2]),
                (None, Some([hh, r])) => SharedShape::cylinder(hh, r),
                _ => panic!("a primitive that is neither a box nor a cylinder"),
            };
            parts.push(($pose_of(&p.pose), shape));
        }
        // One part at the class frame is that shape itself, as in `sim`.
        let at_frame = $c
            .prims
            .first()
            .is_none_or(|p| p.pose == [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let shape = if parts.len() == 1 && at_frame {
            parts[0].1.clone()
        } else {
            SharedShape::compound(parts)
        };
        let volume = shape.mass_properties(1.0).mass();
        let mut mass = shape.mass_properties($c.mass / volume);
        mass.local_com = <$point>::new($c.com[0], $c.com[1], $c.com[2]);
        let b = $bodies.insert(
            RigidBodyBuilder::dynamic()
                .$set_pose($pose)
                .additional_mass_properties(mass)
                .linear_damping(0.04)
                .angular_damping(0.04)
                .can_sleep(false),
        );
        $colliders.insert_with_parent(
            ColliderBuilder::new(shape)
                .density(0.0)
                .friction($c.friction),
            b,
            &mut $bodies,
        );
        b
    }};
}

/// Returns (seconds, largest drift in m).
fn run22(classes: &[Class], pile: &[Obj]) -> (f64, f32) {
    use r22::prelude::*;
    let mut bodies = RigidBodySet::new();
    let mut colliders = ColliderSet::new();
    let g = bodies.insert(RigidBodyBuilder::fixed());
    colliders.insert_with_parent(
        ColliderBuilder::halfspace(Vector::z_axis()).friction(0.5),
        g,
        &mut bodies,
    );
    let mut handles = Vec::new();
    for o in pile {
        let c = &classes[o.class];
        let q = r22::na::UnitQuaternion::new_normalize(r22::na::Quaternion::new(
            o.quat[3], o.quat[0], o.quat[1], o.quat[2],
        ));
        let pose = Isometry::from_parts(Translation::new(o.pos[0], o.pos[1], o.pos[2]), q);
        let b = insert_body!(
            bodies,
            colliders,
            c,
            pose,
            Point<f32>,
            Isometry::identity(),
            position,
            engines::iso22
        );
        handles.push(b);
    }
    let params = IntegrationParameters {
        dt: 1.0 / 240.0,
        contact_natural_frequency: 90.0,
        num_solver_iterations: std::num::NonZeroUsize::new(3).unwrap(),
        ..IntegrationParameters::default()
    };
    let (mut islands, mut bp, mut np) = (
        IslandManager::new(),
        DefaultBroadPhase::new(),
        NarrowPhase::new(),
    );
    let (mut ij, mut mj, mut ccd, mut pipe) = (
        ImpulseJointSet::new(),
        MultibodyJointSet::new(),
        CCDSolver::new(),
        PhysicsPipeline::new(),
    );
    let gravity = vector![0.0, 0.0, -9.81];
    let t = Instant::now();
    for _ in 0..240 {
        pipe.step(
            &gravity,
            &params,
            &mut islands,
            &mut bp,
            &mut np,
            &mut bodies,
            &mut colliders,
            &mut ij,
            &mut mj,
            &mut ccd,
            None,
            &(),
            &(),
        );
    }
    let s = t.elapsed().as_secs_f64();
    let drift = handles
        .iter()
        .zip(pile)
        .map(|(h, o)| (bodies[*h].translation() - vector![o.pos[0], o.pos[1], o.pos[2]]).norm())
        .fold(0.0f32, f32::max);
    (s, drift)
}

fn run36(classes: &[Class], pile: &[Obj]) -> (f64, f32) {
    use r36::prelude::*;
    let mut w = PhysicsWorld::new();
    w.gravity = Vector::new(0.0, 0.0, -9.81);
    w.integration_parameters.dt = 1.0 / 240.0;
    w.integration_parameters.num_solver_iterations = 3;
    w.integration_parameters.contact_softness.natural_frequency = 90.0;
    let g = w.bodies.insert(RigidBodyBuilder::fixed());
    w.colliders.insert_with_parent(
        ColliderBuilder::halfspace(r36::na::Unit::new_unchecked(Vector::Z)).friction(0.5),
        g,
        &mut w.bodies,
    );
    let mut handles = Vec::new();
    for o in pile {
        let c = &classes[o.class];
        let pose = Pose::from_parts(
            Vector::new(o.pos[0], o.pos[1], o.pos[2]),
            Rotation::from_xyzw(o.quat[0], o.quat[1], o.quat[2], o.quat[3]).normalize(),
        );
        let b = insert_body!(
            w.bodies,
            w.colliders,
            c,
            pose,
            Vector,
            Pose::IDENTITY,
            pose,
            engines::pose36
        );
        handles.push(b);
    }
    let t = Instant::now();
    for _ in 0..240 {
        w.step();
    }
    let s = t.elapsed().as_secs_f64();
    let drift = handles
        .iter()
        .zip(pile)
        .map(|(h, o)| {
            (w.bodies[*h].translation() - Vector::new(o.pos[0], o.pos[1], o.pos[2])).length()
        })
        .fold(0.0f32, f32::max);
    (s, drift)
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let classes: Vec<Class> =
        serde_json::from_slice(&std::fs::read(&a[1]).expect("classes")).expect("json");
    if a[2] == "piles" {
        return engines::compare(&classes, &a[3..]);
    }
    if a[2] == "episodes" {
        return episode::compare(&classes, &a[3..]);
    }
    let mut files: Vec<_> = std::fs::read_dir(&a[2])
        .expect("dir")
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "bin"))
        .collect();
    files.sort();
    let n: usize = a.get(3).map_or(20, |s| s.parse().unwrap());
    let rounds: usize = a.get(4).map_or(3, |s| s.parse().unwrap());
    let piles: Vec<Vec<Obj>> = files.iter().take(n).map(|p| read_pile(p)).collect();
    for r in 0..rounds {
        for (name, f) in [
            (
                "rapier3d 0.22.0",
                run22 as fn(&[Class], &[Obj]) -> (f64, f32),
            ),
            ("rapier3d 0.36.1", run36),
        ] {
            let (mut s, mut drift, mut over) = (0.0, 0.0, 0);
            for p in &piles {
                let (t, d) = f(&classes, p);
                s += t;
                drift += d;
                over += (d > 0.01) as usize;
            }
            println!(
                "round {r}: {name}: {:.0} steps/s, largest drift per pile mean {:.2} mm, {over} of {} over 10 mm",
                (240 * piles.len()) as f64 / s,
                drift / piles.len() as f32 * 1e3,
                piles.len()
            );
        }
    }
}
