//! Pile generation (DESIGN.md section 2, "Piles") and the on-disk pile format.
//!
//! # Procedure
//! A 0.4 x 0.4 m bin with 0.25 m walls stands on the ground, centred at
//! (0.5, 0, 0). Objects (classes drawn with replacement) are dropped one at a
//! time from z = 0.5 at a uniform random xy inside the bin with a uniformly
//! random orientation and simulated until everything is at rest; an object
//! that comes to rest outside the bin is removed and dropped again. Then the
//! bin is lowered 1 mm at a time, 250 times, settling after each move, and
//! removed; the pile settles once more. Each object's visibility is the
//! fraction of its top-down silhouette that no other object covers.
//!
//! # File format (`pile-SSSSS.bin`, little endian, version 1)
//! ```text
//! offset size  field
//!      0    8  magic  "SPPILE" 0x00 0x01 (last byte: format version)
//!      8    8  u64    object-set fingerprint (ObjectSet::fingerprint)
//!     16    8  u64    seed
//!     24    4  u32    physics steps used to generate the pile
//!     28    1  u8     number of objects n
//!     29    3  zero
//!     32 36*n  per object: u16 class, u16 zero, f32 x3 position (m),
//!                      f32 x4 orientation quaternion (x, y, z, w), f32 visibility
//!  32+36n   4  u32    CRC-32 (IEEE) of all preceding bytes
//! ```
//! Files are written to a temporary name and renamed, so a crash never leaves
//! a half-written pile under its final name.

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::na::{Quaternion, UnitQuaternion};
use rapier3d::prelude::*;

use crate::error::{Result, SimError};
use crate::objects::ObjectSet;
use crate::world::PhysicsWorld;

/// Pile seeds are `0..MAX_SEED`: 0..8999 train, 9000..9999 evaluation.
pub const MAX_SEED: u64 = 10_000;
/// First evaluation seed.
pub const FIRST_EVAL_SEED: u64 = 9_000;

const MAGIC: [u8; 8] = *b"SPPILE\x00\x01";
const HEADER: usize = 32;
const PER_OBJECT: usize = 36;

/// Pile geometry and procedure; the defaults are the specification.
#[derive(Clone, Debug, PartialEq)]
pub struct PileConfig {
    /// Objects per pile.
    pub num_objects: usize,
    /// Bin centre on the ground (m, robot base frame).
    pub center: [f32; 2],
    /// Inner side length of the square bin (m).
    pub bin_size: f32,
    /// Wall height (m).
    pub wall_height: f32,
    /// Drop height (m).
    pub drop_z: f32,
    /// Bin lowering: step (m) and count.
    pub lower_step: f32,
    pub lower_count: usize,
    /// At rest: every body's mean speeds over a window below these (m/s, rad/s).
    pub rest_linvel: f32,
    pub rest_angvel: f32,
    /// Window (physics steps) over which rest is judged after drops and at the end.
    pub rest_hold_steps: usize,
    /// Most physics steps to wait for rest after a drop.
    pub max_settle_steps: usize,
    /// Most physics steps to settle once the bin is removed.
    pub max_final_settle_steps: usize,
    /// Most physics steps to settle after each bin move.
    pub max_lower_settle_steps: usize,
    /// Re-drops allowed per object before the attempt is declared failed.
    pub max_redrops: usize,
    /// A drop that leaves a penetration deeper than this (m) is re-dropped; a
    /// finished pile deeper than this, or not at rest, is regenerated.
    pub max_penetration: f32,
    /// Once the bin is gone, object centres must stay within its footprint
    /// grown by this margin (m). Things that leaned on a wall tip outward and
    /// round objects may roll a little (the reference procedure allows it);
    /// an object further out means the simulation blew up.
    pub release_margin: f32,
    /// Whole-pile attempts (continuing the seed's random stream) before failing.
    pub max_attempts: usize,
    /// Pixel size of the top-down visibility raster (m).
    pub visibility_resolution: f32,
}

impl Default for PileConfig {
    fn default() -> Self {
        Self {
            num_objects: 8,
            center: [0.5, 0.0],
            bin_size: 0.4,
            wall_height: 0.25,
            drop_z: 0.5,
            lower_step: 0.001,
            lower_count: 250,
            rest_linvel: 0.01,
            rest_angvel: 0.1,
            rest_hold_steps: 24,
            max_settle_steps: 960,
            max_lower_settle_steps: 24,
            max_final_settle_steps: 1920,
            max_redrops: 20,
            max_penetration: 0.002,
            max_attempts: 4,
            release_margin: 0.3,
            visibility_resolution: 0.003,
        }
    }
}

/// One object of a pile, at rest.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PileObject {
    /// Class index in the object set.
    pub class: u16,
    /// Position of the object frame (m).
    pub position: [f32; 3],
    /// Orientation quaternion (x, y, z, w).
    pub rotation: [f32; 4],
    /// Fraction of the top-down silhouette that is visible, in [0, 1].
    pub visibility: f32,
}

impl PileObject {
    /// The pose as a rapier isometry.
    pub fn isometry(&self) -> Isometry<f32> {
        let [x, y, z, w] = self.rotation;
        Isometry::from_parts(
            Translation::new(self.position[0], self.position[1], self.position[2]),
            UnitQuaternion::new_normalize(Quaternion::new(w, x, y, z)),
        )
    }
}

/// A generated pile.
#[derive(Clone, Debug, PartialEq)]
pub struct Pile {
    pub seed: u64,
    /// [`pile_fingerprint`] of the object set and procedure it was made with.
    pub object_set: u64,
    /// Physics steps the generation took.
    pub physics_steps: u32,
    pub objects: Vec<PileObject>,
}

/// Version of the pile procedure; bump it whenever a change would give
/// different piles for the same seed, so stale caches are not reused.
pub const GENERATOR_VERSION: u32 = 1;

/// A stable fingerprint of what determines a pile besides its seed: the
/// object set, the procedure's settings and [`GENERATOR_VERSION`]. Pile
/// files and cache manifests record it.
pub fn pile_fingerprint(set: &ObjectSet, cfg: &PileConfig) -> u64 {
    let mut h = crate::objects::Fnv::new();
    h.write(&set.fingerprint().to_le_bytes());
    h.write(&GENERATOR_VERSION.to_le_bytes());
    h.write(format!("{cfg:?}").as_bytes());
    h.finish()
}

/// Checks that a seed is in `0..MAX_SEED`.
pub fn check_seed(seed: u64) -> Result<()> {
    if seed >= MAX_SEED {
        return Err(SimError::SeedOutOfRange {
            seed,
            max: MAX_SEED,
        });
    }
    Ok(())
}

/// A uniformly random rotation (Shoemake's method).
pub fn random_rotation<R: Rng>(rng: &mut R) -> UnitQuaternion<f32> {
    let (u1, u2, u3): (f32, f32, f32) = (rng.gen(), rng.gen(), rng.gen());
    let tau = std::f32::consts::TAU;
    let a = (1.0 - u1).sqrt();
    let b = u1.sqrt();
    UnitQuaternion::new_normalize(Quaternion::new(
        b * (tau * u3).cos(),
        a * (tau * u2).sin(),
        a * (tau * u2).cos(),
        b * (tau * u3).sin(),
    ))
}

/// How a spawned object starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Spawn {
    /// Awake, and never put to sleep (pile generation: rest is judged by velocity).
    NeverSleep,
    /// Awake, may sleep.
    Awake,
    /// Asleep until something touches it (a settled pile).
    Asleep,
}

/// Adds a dynamic object of class `class` at `pose`; returns its body and collider.
pub fn spawn_object(
    world: &mut PhysicsWorld,
    set: &ObjectSet,
    class: usize,
    pose: Isometry<f32>,
    spawn: Spawn,
) -> (RigidBodyHandle, ColliderHandle) {
    let c = &set.classes()[class];
    let body = RigidBodyBuilder::dynamic()
        .position(pose)
        .additional_mass_properties(c.mass_properties)
        .linear_damping(0.04)
        .angular_damping(0.04)
        .sleeping(spawn == Spawn::Asleep)
        .can_sleep(spawn != Spawn::NeverSleep)
        .build();
    let bh = world.bodies.insert(body);
    let co = ColliderBuilder::new(c.shape.clone())
        .density(0.0)
        .friction(c.friction);
    let ch = world
        .colliders
        .insert_with_parent(co, bh, &mut world.bodies);
    world.ray_hulls.insert(ch, c.ray_hull.clone());
    (bh, ch)
}

/// A new world with the ground (friction 0.5) and `objects` spawned as
/// `spawn`: how a settled pile is put back into a simulation. Returns the
/// world and each object's body and collider, in the order of `objects`.
pub fn spawn_pile(
    set: &ObjectSet,
    objects: &[PileObject],
    spawn: Spawn,
) -> (PhysicsWorld, Vec<(RigidBodyHandle, ColliderHandle)>) {
    let mut world = PhysicsWorld::new();
    world.add_ground(0.5);
    let handles = objects
        .iter()
        .map(|o| spawn_object(&mut world, set, o.class as usize, o.isometry(), spawn))
        .collect();
    (world, handles)
}

/// The largest distance (m) any of `bodies` has moved from the pose of the
/// same object in `objects` (same order, as [`spawn_pile`] gives them).
pub fn largest_drift(
    world: &PhysicsWorld,
    bodies: &[RigidBodyHandle],
    objects: &[PileObject],
) -> f32 {
    bodies
        .iter()
        .zip(objects)
        .map(|(b, o)| (world.bodies[*b].translation() - o.isometry().translation.vector).norm())
        .fold(0.0, f32::max)
}

fn poses(world: &PhysicsWorld, bodies: &[RigidBodyHandle]) -> Vec<Isometry<f32>> {
    bodies
        .iter()
        .map(|b| *world.bodies[*b].position())
        .collect()
}

/// Steps until every body moved, over a window of `window` steps, less than
/// `rest_linvel` x window time (and turned less than `rest_angvel` x window
/// time): mean speeds, not instantaneous ones, so contact chatter in place
/// counts as rest. At least `min`, at most `max` steps; returns whether rest
/// was reached.
fn settle(
    world: &mut PhysicsWorld,
    bodies: &[RigidBodyHandle],
    cfg: &PileConfig,
    min: usize,
    max: usize,
    window: usize,
) -> bool {
    let window = window.max(1);
    let span = window as f32 * crate::world::DT;
    let mut start = poses(world, bodies);
    let mut n = 0;
    for i in 0..max {
        world.step();
        n += 1;
        if n < window {
            continue;
        }
        let rested = bodies.iter().zip(&start).all(|(b, p0)| {
            let p = world.bodies[*b].position();
            (p.translation.vector - p0.translation.vector).norm() < cfg.rest_linvel * span
                && p.rotation.angle_to(&p0.rotation) < cfg.rest_angvel * span
        });
        if rested && i + 1 >= min {
            return true;
        }
        start = poses(world, bodies);
        n = 0;
    }
    false
}

/// Generates the pile of `seed` with object set `set`. Deterministic: the
/// same seed, set and configuration give the same pile bit for bit. A pile
/// that ends deeper in penetration than `max_penetration`, or not at rest, is
/// generated again from the seed's continuing random stream, and so is one
/// where an object rolled out of the bin's footprint (grown by
/// `release_margin`) once the bin was lowered.
pub fn generate_pile(set: &ObjectSet, seed: u64, cfg: &PileConfig) -> Result<Pile> {
    check_seed(seed)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut steps = 0u64;
    let mut last = String::new();
    for _ in 0..cfg.max_attempts.max(1) {
        match attempt(set, seed, cfg, &mut rng, &mut steps)? {
            Ok(mut pile) => {
                pile.physics_steps = steps.min(u32::MAX as u64) as u32;
                return Ok(pile);
            }
            Err(why) => last = why,
        }
    }
    Err(SimError::PileGeneration {
        seed,
        reason: format!("{} attempts failed; last: {last}", cfg.max_attempts.max(1)),
    })
}

/// One attempt at a pile: `Ok(Err(reason))` when it must be redone.
fn attempt(
    set: &ObjectSet,
    seed: u64,
    cfg: &PileConfig,
    rng: &mut ChaCha8Rng,
    steps: &mut u64,
) -> Result<std::result::Result<Pile, String>> {
    let mut world = PhysicsWorld::new();
    world.add_ground(0.5);
    let [cx, cy] = cfg.center;
    let half = cfg.bin_size / 2.0;

    // The bin: four walls on one kinematic body, so it can be lowered.
    let bin = world
        .bodies
        .insert(RigidBodyBuilder::kinematic_position_based().translation(vector![cx, cy, 0.0]));
    let t = 0.01;
    let hz = cfg.wall_height / 2.0;
    for (x, y, hx, hy) in [
        (half + t, 0.0, t, half + 2.0 * t),
        (-half - t, 0.0, t, half + 2.0 * t),
        (0.0, half + t, half + 2.0 * t, t),
        (0.0, -half - t, half + 2.0 * t, t),
    ] {
        let co = ColliderBuilder::cuboid(hx, hy, hz)
            .translation(vector![x, y, hz])
            .friction(0.5);
        world
            .colliders
            .insert_with_parent(co, bin, &mut world.bodies);
    }

    let mut bodies: Vec<RigidBodyHandle> = Vec::with_capacity(cfg.num_objects);
    let mut classes: Vec<u16> = Vec::with_capacity(cfg.num_objects);
    for k in 0..cfg.num_objects {
        let class = rng.gen_range(0..set.len());
        let mut placed = false;
        for _ in 0..=cfg.max_redrops {
            let x = cx + rng.gen_range(-half..half);
            let y = cy + rng.gen_range(-half..half);
            let rot = random_rotation(rng);
            let pose = Isometry::from_parts(Translation::new(x, y, cfg.drop_z), rot);
            let (bh, ch) = spawn_object(&mut world, set, class, pose, Spawn::NeverSleep);
            bodies.push(bh);
            settle(
                &mut world,
                &bodies,
                cfg,
                30,
                cfg.max_settle_steps,
                cfg.rest_hold_steps,
            );
            let p = world.bodies[bh].translation();
            let inside = (p.x - cx).abs() < half && (p.y - cy).abs() < half && p.z < cfg.drop_z;
            if inside && world.penetration_of(ch) <= cfg.max_penetration {
                placed = true;
                break;
            }
            bodies.pop();
            world.remove_body(bh);
        }
        if !placed {
            *steps += world.steps;
            return Ok(Err(format!(
                "object {k} ({}) landed outside the bin or interpenetrating {} times",
                set.classes()[class].name,
                cfg.max_redrops + 1
            )));
        }
        classes.push(class as u16);
    }

    // Lower the bin into the ground, settling after each move, then remove it.
    for i in 1..=cfg.lower_count {
        let z = -(i as f32) * cfg.lower_step;
        world.bodies[bin].set_next_kinematic_translation(vector![cx, cy, z]);
        settle(&mut world, &bodies, cfg, 1, cfg.max_lower_settle_steps, 1);
    }
    world.remove_body(bin);
    let rested = settle(
        &mut world,
        &bodies,
        cfg,
        1,
        cfg.max_final_settle_steps,
        cfg.rest_hold_steps,
    );
    *steps += world.steps;
    let depth = world.max_penetration();
    let limit = half + cfg.release_margin;
    let outside = bodies.iter().position(|b| {
        let p = world.bodies[*b].translation();
        (p.x - cx).abs() >= limit || (p.y - cy).abs() >= limit
    });
    if let Some(k) = outside {
        return Ok(Err(format!(
            "object {k} ended far outside the bin's footprint"
        )));
    }
    if !rested || depth > cfg.max_penetration {
        return Ok(Err(format!(
            "final pile {} (penetration {:.1} mm)",
            if rested {
                "interpenetrating"
            } else {
                "not at rest"
            },
            depth * 1000.0
        )));
    }

    let colliders: Vec<ColliderHandle> = bodies
        .iter()
        .map(|b| world.bodies[*b].colliders()[0])
        .collect();
    let visibility = top_down_visibility(&world, &colliders, cfg.visibility_resolution);
    let objects = bodies
        .iter()
        .zip(classes)
        .zip(visibility)
        .map(|((b, class), visibility)| {
            let pos = world.bodies[*b].position();
            let q = pos.rotation.quaternion();
            PileObject {
                class,
                position: [pos.translation.x, pos.translation.y, pos.translation.z],
                rotation: [q.i, q.j, q.k, q.w],
                visibility,
            }
        })
        .collect();
    Ok(Ok(Pile {
        seed,
        object_set: pile_fingerprint(set, cfg),
        physics_steps: 0,
        objects,
    }))
}

/// Visibility of each collider from straight above: visible pixels (where it
/// is the first surface hit) over silhouette pixels (where it is hit at all),
/// on a raster of `resolution` metres. Colliders without a silhouette get 0.
pub fn top_down_visibility(
    world: &PhysicsWorld,
    colliders: &[ColliderHandle],
    resolution: f32,
) -> Vec<f32> {
    let aabbs: Vec<Aabb> = colliders
        .iter()
        .map(|h| world.colliders[*h].compute_aabb())
        .collect();
    let mut lo = Point::new(f32::MAX, f32::MAX, f32::MAX);
    let mut hi = Point::new(f32::MIN, f32::MIN, f32::MIN);
    for a in &aabbs {
        lo = lo.inf(&a.mins);
        hi = hi.sup(&a.maxs);
    }
    let mut silhouette = vec![0u32; colliders.len()];
    let mut visible = vec![0u32; colliders.len()];
    if colliders.is_empty() {
        return Vec::new();
    }
    let top = hi.z + 0.1;
    let nx = ((hi.x - lo.x) / resolution).ceil() as usize;
    let ny = ((hi.y - lo.y) / resolution).ceil() as usize;
    let dir = vector![0.0, 0.0, -1.0];
    for ix in 0..nx {
        let x = lo.x + (ix as f32 + 0.5) * resolution;
        for iy in 0..ny {
            let y = lo.y + (iy as f32 + 0.5) * resolution;
            let ray = Ray::new(Point::new(x, y, top), dir);
            let mut best = (usize::MAX, f32::MAX);
            for (k, h) in colliders.iter().enumerate() {
                let a = &aabbs[k];
                if x < a.mins.x || x > a.maxs.x || y < a.mins.y || y > a.maxs.y {
                    continue;
                }
                let co = &world.colliders[*h];
                if let Some(toi) = co.shape().cast_ray(co.position(), &ray, f32::MAX, true) {
                    silhouette[k] += 1;
                    if toi < best.1 {
                        best = (k, toi);
                    }
                }
            }
            if best.0 != usize::MAX {
                visible[best.0] += 1;
            }
        }
    }
    silhouette
        .iter()
        .zip(&visible)
        .map(|(s, v)| if *s == 0 { 0.0 } else { *v as f32 / *s as f32 })
        .collect()
}

impl Pile {
    /// Indices of the objects that may be chosen as the target (`lo < visibility < hi`).
    pub fn target_candidates(&self, lo: f32, hi: f32) -> Vec<usize> {
        (0..self.objects.len())
            .filter(|i| {
                let v = self.objects[*i].visibility;
                v > lo && v < hi
            })
            .collect()
    }

    /// Serialises the pile in the documented format.
    pub fn encode(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(HEADER + PER_OBJECT * self.objects.len() + 4);
        b.extend_from_slice(&MAGIC);
        b.extend_from_slice(&self.object_set.to_le_bytes());
        b.extend_from_slice(&self.seed.to_le_bytes());
        b.extend_from_slice(&self.physics_steps.to_le_bytes());
        b.push(self.objects.len() as u8);
        b.extend_from_slice(&[0; 3]);
        for o in &self.objects {
            b.extend_from_slice(&o.class.to_le_bytes());
            b.extend_from_slice(&[0; 2]);
            for v in o
                .position
                .iter()
                .chain(&o.rotation)
                .chain(std::iter::once(&o.visibility))
            {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        let crc = crc32fast::hash(&b);
        b.extend_from_slice(&crc.to_le_bytes());
        b
    }

    /// Parses the documented format; `path` only names the source in errors.
    pub fn decode(bytes: &[u8], path: &Path) -> Result<Pile> {
        let bad = |m: String| SimError::pile_file(path, m);
        if bytes.len() < HEADER + 4 {
            return Err(bad(format!("truncated: {} bytes", bytes.len())));
        }
        if bytes[..8] != MAGIC {
            return Err(bad("not a pile file (bad magic or version)".into()));
        }
        let (body, crc) = bytes.split_at(bytes.len() - 4);
        let crc = u32::from_le_bytes(crc.try_into().expect("4 bytes"));
        if crc32fast::hash(body) != crc {
            return Err(bad("checksum mismatch (corrupt file)".into()));
        }
        let u64_at = |o: usize| u64::from_le_bytes(body[o..o + 8].try_into().expect("8 bytes"));
        let f32_at = |o: usize| f32::from_le_bytes(body[o..o + 4].try_into().expect("4 bytes"));
        let n = body[28] as usize;
        if body.len() != HEADER + PER_OBJECT * n {
            return Err(bad(format!("{} bytes for {n} objects", bytes.len())));
        }
        let objects = (0..n)
            .map(|i| {
                let o = HEADER + PER_OBJECT * i;
                let mut f = [0f32; 8];
                for (k, v) in f.iter_mut().enumerate() {
                    *v = f32_at(o + 4 + 4 * k);
                }
                PileObject {
                    class: u16::from_le_bytes([body[o], body[o + 1]]),
                    position: [f[0], f[1], f[2]],
                    rotation: [f[3], f[4], f[5], f[6]],
                    visibility: f[7],
                }
            })
            .collect::<Vec<_>>();
        if objects.iter().any(|o| {
            !o.position.iter().chain(&o.rotation).all(|v| v.is_finite())
                || !(0.0..=1.0).contains(&o.visibility)
        }) {
            return Err(bad("non-finite pose or visibility outside [0, 1]".into()));
        }
        Ok(Pile {
            object_set: u64_at(8),
            seed: u64_at(16),
            physics_steps: u32::from_le_bytes(body[24..28].try_into().expect("4 bytes")),
            objects,
        })
    }
}

/// A directory of cached piles for one object set (`pile-SSSSS.bin` files).
/// Safe to share between threads and processes: files are written atomically.
#[derive(Clone, Debug)]
pub struct PileCache {
    dir: PathBuf,
    set: ObjectSet,
    fingerprint: u64,
    config: PileConfig,
}

impl PileCache {
    /// Opens (creating if needed) a cache directory for `set`. The directory's
    /// `piles.json` manifest records the object set; opening a directory made
    /// for another set is an error.
    pub fn new(dir: impl Into<PathBuf>, set: ObjectSet, config: PileConfig) -> Result<Self> {
        let dir = dir.into();
        std::fs::create_dir_all(&dir).map_err(|e| SimError::io(&dir, e))?;
        let fingerprint = pile_fingerprint(&set, &config);
        let manifest = dir.join("piles.json");
        let want = serde_json::json!({
            "format": "safepicking pile directory, files pile-SSSSS.bin (see sim::pile docs)",
            "format_version": MAGIC[7],
            "object_set": set.name(),
            "generator_version": GENERATOR_VERSION,
            "pile_fingerprint": format!("{fingerprint:016x}"),
            "classes": set.classes().iter().map(|c| c.name.clone()).collect::<Vec<_>>(),
        });
        match std::fs::read(&manifest) {
            Ok(bytes) => {
                let got: serde_json::Value = serde_json::from_slice(&bytes)
                    .map_err(|e| SimError::pile_file(&manifest, format!("not valid JSON: {e}")))?;
                if got["pile_fingerprint"] != want["pile_fingerprint"] {
                    return Err(SimError::pile_file(
                        &manifest,
                        format!(
                            "this directory holds piles of object set {} made by pile procedure {} \
                             (fingerprint {}), not of {} with this build's procedure ({fingerprint:016x}); \
                             use another directory or delete this one",
                            got["object_set"], got["generator_version"], got["pile_fingerprint"], set.name()
                        ),
                    ));
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                let tmp = dir.join(format!(".piles.json.{}.tmp", std::process::id()));
                let text = serde_json::to_string_pretty(&want).expect("json");
                std::fs::write(&tmp, text).map_err(|e| SimError::io(&tmp, e))?;
                std::fs::rename(&tmp, &manifest).map_err(|e| SimError::io(&manifest, e))?;
            }
            Err(e) => return Err(SimError::io(&manifest, e)),
        }
        Ok(Self {
            dir,
            set,
            fingerprint,
            config,
        })
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The object set.
    pub fn object_set(&self) -> &ObjectSet {
        &self.set
    }

    /// Path of a seed's file.
    pub fn path(&self, seed: u64) -> PathBuf {
        self.dir.join(format!("pile-{seed:05}.bin"))
    }

    /// Loads a cached pile; errors if it is missing, corrupt, for another
    /// seed or for another object set.
    pub fn load(&self, seed: u64) -> Result<Pile> {
        check_seed(seed)?;
        let path = self.path(seed);
        let bytes = std::fs::read(&path).map_err(|e| SimError::io(&path, e))?;
        let pile = Pile::decode(&bytes, &path)?;
        if pile.seed != seed {
            return Err(SimError::pile_file(
                &path,
                format!("holds seed {}, not {seed}", pile.seed),
            ));
        }
        if pile.object_set != self.fingerprint {
            return Err(SimError::pile_file(
                &path,
                format!(
                    "was made with another object set or pile procedure (not {} with this build's)",
                    self.set.name()
                ),
            ));
        }
        if pile
            .objects
            .iter()
            .any(|o| o.class as usize >= self.set.len())
        {
            return Err(SimError::pile_file(
                &path,
                "class index outside the object set",
            ));
        }
        Ok(pile)
    }

    /// Whether a valid file for `seed` exists (used to resume generation).
    pub fn has_valid(&self, seed: u64) -> bool {
        self.load(seed).is_ok()
    }

    /// Writes a pile atomically (temporary file, then rename).
    pub fn store(&self, pile: &Pile) -> Result<()> {
        let path = self.path(pile.seed);
        let tmp = self
            .dir
            .join(format!(".pile-{:05}.{}.tmp", pile.seed, std::process::id()));
        std::fs::write(&tmp, pile.encode()).map_err(|e| SimError::io(&tmp, e))?;
        std::fs::rename(&tmp, &path).map_err(|e| SimError::io(&path, e))
    }

    /// The cached pile of `seed`, generating and storing it when missing or
    /// unreadable.
    pub fn get_or_generate(&self, seed: u64) -> Result<Pile> {
        check_seed(seed)?;
        match self.load(seed) {
            Ok(p) => Ok(p),
            Err(_) => {
                let pile = generate_pile(&self.set, seed, &self.config)?;
                self.store(&pile)?;
                Ok(pile)
            }
        }
    }
}

/// What [`generate_into`] did.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct GenerateReport {
    /// Piles generated and written now.
    pub generated: usize,
    /// Piles already present and valid (resumed runs skip them).
    pub skipped: usize,
    /// Seeds whose generation failed, with the reason.
    pub failed: Vec<(u64, String)>,
    /// Physics steps of the generated piles.
    pub physics_steps: u64,
}

/// Generates every seed missing from `cache`, in parallel on the current
/// rayon pool, calling `progress` after each seed. Stale temporary files of
/// an interrupted run are removed first; valid piles are kept, so an
/// interrupted run resumes where it stopped. I/O errors abort; per-seed
/// generation failures are collected in the report.
pub fn generate_into(
    cache: &PileCache,
    seeds: &[u64],
    progress: &(dyn Fn() + Sync),
) -> Result<GenerateReport> {
    use rayon::prelude::*;
    for s in seeds {
        check_seed(*s)?;
    }
    let rd = std::fs::read_dir(cache.dir()).map_err(|e| SimError::io(cache.dir(), e))?;
    for entry in rd.flatten() {
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if name.starts_with(".pile-") && name.ends_with(".tmp") {
            let _ = std::fs::remove_file(entry.path());
        }
    }
    let outcomes: Vec<Result<(bool, u64, Option<String>)>> = seeds
        .par_iter()
        .map(|&seed| {
            let r = if cache.has_valid(seed) {
                Ok((false, 0, None))
            } else {
                match generate_pile(cache.object_set(), seed, &cache.config) {
                    Ok(p) => cache
                        .store(&p)
                        .map(|_| (true, p.physics_steps as u64, None)),
                    Err(e @ SimError::PileGeneration { .. }) => Ok((false, 0, Some(e.to_string()))),
                    Err(e) => Err(e),
                }
            };
            progress();
            r
        })
        .collect();
    let mut report = GenerateReport::default();
    for (seed, o) in seeds.iter().zip(outcomes) {
        match o? {
            (true, steps, _) => {
                report.generated += 1;
                report.physics_steps += steps;
            }
            (false, _, Some(reason)) => report.failed.push((*seed, reason)),
            (false, _, None) => report.skipped += 1,
        }
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::ObjectSetSpec;

    fn sample() -> Pile {
        Pile {
            seed: 42,
            object_set: 7,
            physics_steps: 1234,
            objects: vec![PileObject {
                class: 3,
                position: [0.5, -0.1, 0.05],
                rotation: [0.0, 0.0, 0.0, 1.0],
                visibility: 0.5,
            }],
        }
    }

    #[test]
    fn encode_decode_round_trip_and_corruption() {
        let p = sample();
        let bytes = p.encode();
        assert_eq!(bytes.len(), 32 + 36 + 4);
        assert_eq!(Pile::decode(&bytes, Path::new("x")).unwrap(), p);
        let mut bad = bytes.clone();
        bad[40] ^= 1;
        let e = Pile::decode(&bad, Path::new("x.bin"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.bin") && e.contains("checksum"), "{e}");
        let e = Pile::decode(&bytes[..20], Path::new("x.bin"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("truncated"), "{e}");
    }

    #[test]
    fn seeds_out_of_range_are_refused() {
        let set = ObjectSetSpec::Ycb7.load().unwrap();
        let e = generate_pile(&set, 10_000, &PileConfig::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("10000") && e.contains("out of range"), "{e}");
    }

    #[test]
    fn cache_rejects_missing_and_foreign_files() {
        let dir = tempfile::tempdir().unwrap();
        let set = ObjectSetSpec::Ycb7.load().unwrap();
        let cache = PileCache::new(dir.path(), set.clone(), PileConfig::default()).unwrap();
        let e = cache.load(5).unwrap_err().to_string();
        assert!(e.contains("pile-00005.bin"), "{e}");
        let mut p = sample();
        p.seed = 5;
        cache.store(&p).unwrap();
        let e = cache.load(5).unwrap_err().to_string();
        assert!(e.contains("another object set"), "{e}");
        // A directory made for one set refuses another.
        let other = ObjectSet::new("one", vec![set_class()]).unwrap();
        let e = PileCache::new(dir.path(), other, PileConfig::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("piles.json") && e.contains("ycb7"), "{e}");
    }

    fn set_class() -> crate::objects::ObjectClass {
        crate::objects::ObjectClass::uniform(
            "cube",
            SharedShape::cuboid(0.05, 0.05, 0.05),
            1.0,
            0.5,
        )
    }
}
