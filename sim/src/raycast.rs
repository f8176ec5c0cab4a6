//! Exact ray casts against objects by the face planes of their convex parts.
//!
//! The heightmap (128 x 128 rays per observation) and the grasp raster cast
//! rays straight down onto the pile. parry casts rays on convex polyhedra by
//! an iterative GJK search over the vertices; a convex part is also the
//! intersection of its face half-spaces, so the entry point of a ray is where
//! it crosses the last plane it enters (Cyrus-Beck clipping), found in one
//! pass over the planes. The planes come from the hull's triangulation
//! ([`RayHull::new`]), once per object class; parts that are not polyhedra
//! or boxes (the primitive set's cylinders) are cast by parry as before.

use std::sync::Arc;

use rapier3d::parry::shape::FeatureId;
use rapier3d::prelude::*;

use crate::world::PhysicsWorld;

/// A face plane: outward unit normal and offset (`n . x = d` on the plane).
pub type Plane = (Vector<f32>, f32);

/// Outward face planes of the convex hull of `pts`, from parry's hull
/// triangulation; `None` when the points span no volume or the triangulation
/// is not a closed surface (then the part is cast by parry).
fn hull_planes(pts: &[Point<f32>]) -> Option<Vec<Plane>> {
    if pts.len() < 4 {
        return None;
    }
    let (v, tris) = rapier3d::parry::transformation::convex_hull(pts);
    if tris.len() < 4 {
        return None;
    }
    // A closed surface: every edge is shared by exactly two triangles, once
    // in each direction. Otherwise the planes would bound more than the hull.
    let mut edges: std::collections::HashMap<(u32, u32), i32> = Default::default();
    for t in &tris {
        for (a, b) in [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])] {
            *edges.entry((a.min(b), a.max(b))).or_default() += if a < b { 1 } else { -1 };
        }
    }
    if edges.len() * 2 != tris.len() * 3 || edges.values().any(|c| *c != 0) {
        return None;
    }
    let c = v.iter().fold(Vector::zeros(), |s, p| s + p.coords) / v.len() as f32;
    let mut planes = Vec::with_capacity(tris.len());
    let mut volume = 0.0f32;
    for t in &tris {
        let [a, b, d] = t.map(|i| v[i as usize].coords);
        let n = (b - a).cross(&(d - a));
        volume += (a - c).dot(&(b - c).cross(&(d - c))).abs() / 6.0;
        let len = n.norm();
        if len < 1e-12 {
            continue;
        }
        let mut n = n / len;
        if n.dot(&(a - c)) < 0.0 {
            n = -n;
        }
        planes.push((n, n.dot(&a)));
    }
    (volume > 0.0).then_some(planes)
}

/// One convex part of an object, in the object's frame.
#[derive(Clone, Debug)]
enum Part {
    /// A polyhedron or box: its bounds and face planes.
    Planes { aabb: Aabb, planes: Vec<Plane> },
    /// Anything else, cast by parry.
    Shape {
        pose: Isometry<f32>,
        shape: SharedShape,
    },
}

/// An object's convex parts prepared for [`RayScene`]. Built once per class.
#[derive(Clone, Debug)]
pub struct RayHull {
    parts: Vec<Part>,
}

impl RayHull {
    /// The parts of `shape` (a compound's parts, or the shape itself).
    pub fn new(shape: &SharedShape) -> Self {
        let mut parts = Vec::new();
        match shape.as_compound() {
            Some(c) => {
                for (pose, s) in c.shapes() {
                    parts.push(Self::part(pose, s));
                }
            }
            None => parts.push(Self::part(&Isometry::identity(), shape)),
        }
        Self { parts }
    }

    fn part(pose: &Isometry<f32>, s: &SharedShape) -> Part {
        let points: Option<Vec<Point<f32>>> =
            if let Some(p) = crate::objects::hull::FastHull::polyhedron_of(&**s) {
                Some(p.points().iter().map(|q| pose * q).collect())
            } else {
                s.as_cuboid().map(|c| {
                    let h = c.half_extents;
                    (0..8)
                        .map(|i| {
                            let sign = |k: usize| if i >> k & 1 == 1 { 1.0 } else { -1.0 };
                            pose * Point::new(sign(0) * h.x, sign(1) * h.y, sign(2) * h.z)
                        })
                        .collect()
                })
            };
        match points.as_deref().and_then(hull_planes) {
            Some(planes) => Part::Planes {
                aabb: Aabb::from_points(points.as_deref().unwrap_or_default()),
                planes,
            },
            None => Part::Shape {
                pose: *pose,
                shape: s.clone(),
            },
        }
    }
}

/// A part placed in the world.
enum Placed {
    Planes {
        aabb: Aabb,
        planes: Vec<Plane>,
    },
    Shape {
        pose: Isometry<f32>,
        shape: SharedShape,
    },
}

/// Colliders placed for many ray casts in a world that does not move
/// meanwhile: each part's planes and bounds moved into the world frame once.
/// Colliders without a [`RayHull`] in the world are cast by parry.
pub struct RayScene {
    /// Per collider: its world bounds and parts.
    entries: Vec<(Aabb, Vec<Placed>)>,
}

impl RayScene {
    /// Places `colliders` of `world` as they are now.
    pub fn new(world: &PhysicsWorld, colliders: &[ColliderHandle]) -> Self {
        let entries = colliders
            .iter()
            .map(|h| {
                let co = &world.colliders[*h];
                let pos = co.position();
                let parts = match world.ray_hulls.get(h) {
                    Some(hull) => hull
                        .parts
                        .iter()
                        .map(|p| match p {
                            Part::Planes { aabb, planes } => Placed::Planes {
                                aabb: aabb.transform_by(pos),
                                planes: planes
                                    .iter()
                                    .map(|(n, d)| {
                                        let n = pos.rotation * n;
                                        (n, d + n.dot(&pos.translation.vector))
                                    })
                                    .collect(),
                            },
                            Part::Shape { pose, shape } => Placed::Shape {
                                pose: pos * pose,
                                shape: shape.clone(),
                            },
                        })
                        .collect(),
                    None => vec![Placed::Shape {
                        pose: *pos,
                        shape: co.shared_shape().clone(),
                    }],
                };
                (co.compute_aabb(), parts)
            })
            .collect();
        Self { entries }
    }

    /// World bounds of collider `k` (an index into the list given to `new`).
    pub fn aabb(&self, k: usize) -> &Aabb {
        &self.entries[k].0
    }

    /// The first hit among `candidates` (indices into the list given to
    /// `new`): the index, the time of impact and the outward normal, as
    /// [`PhysicsWorld::cast_ray_among`] gives (solid shapes).
    pub fn cast(
        &self,
        candidates: impl IntoIterator<Item = usize>,
        ray: &Ray,
        max_toi: f32,
    ) -> Option<(usize, RayIntersection)> {
        let mut best: Option<(usize, RayIntersection)> = None;
        for k in candidates {
            let (aabb, parts) = &self.entries[k];
            let limit = best.as_ref().map_or(max_toi, |b| b.1.time_of_impact);
            if aabb.cast_local_ray(ray, limit, true).is_none() {
                continue;
            }
            for part in parts {
                let limit = best.as_ref().map_or(max_toi, |b| b.1.time_of_impact);
                let hit = match part {
                    Placed::Planes { aabb, planes } => {
                        if aabb.cast_local_ray(ray, limit, true).is_none() {
                            continue;
                        }
                        clip(planes, ray, limit)
                    }
                    Placed::Shape { pose, shape } => {
                        shape.cast_ray_and_get_normal(pose, ray, limit, true)
                    }
                };
                if let Some(hit) = hit {
                    if best
                        .as_ref()
                        .is_none_or(|b| hit.time_of_impact < b.1.time_of_impact)
                    {
                        best = Some((k, hit));
                    }
                }
            }
        }
        best
    }
}

/// Cyrus-Beck: where `ray` enters the intersection of the half-spaces
/// `n . x <= d`, if before `max_toi`. A ray starting inside hits at 0 with a
/// zero normal, as parry's solid casts do.
fn clip(planes: &[Plane], ray: &Ray, max_toi: f32) -> Option<RayIntersection> {
    let (mut enter, mut exit) = (0.0f32, max_toi);
    let mut normal = Vector::zeros();
    for (n, d) in planes {
        let s = n.dot(&ray.origin.coords) - d;
        let along = n.dot(&ray.dir);
        if along < 0.0 {
            let t = -s / along;
            if t > enter {
                enter = t;
                normal = *n;
            }
        } else if along > 0.0 {
            exit = exit.min(-s / along);
        } else if s > 0.0 {
            return None;
        }
        if enter > exit {
            return None;
        }
    }
    Some(RayIntersection::new(enter, normal, FeatureId::Unknown))
}

/// Shared form of [`RayHull`], as object classes hold it.
pub type SharedRayHull = Arc<RayHull>;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::meshes::MeshDir;
    use crate::objects::primitives::Ycb7Primitives;
    use crate::objects::{ObjectSet, ObjectSource};
    use crate::pile::{generate_pile, spawn_pile, PileConfig, Spawn};
    use rand::{Rng, SeedableRng};

    /// Casts the same rays through parry and through the planes over a
    /// settled pile: the same collider at the same distance, except where
    /// parry's iterative cast errs beside steep sides (a few per cent).
    fn agrees_with_parry(set: &ObjectSet, seed: u64) {
        let pile = generate_pile(set, seed, &PileConfig::default()).unwrap();
        let (mut world, handles) = spawn_pile(set, &pile.objects, Spawn::Asleep);
        let colliders: Vec<ColliderHandle> = handles.iter().map(|h| h.1).collect();
        // Bounds and positions are up to date once the world has stepped.
        world.step();
        let scene = RayScene::new(&world, &colliders);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let (mut hits, mut early, mut missed) = (0, 0, 0);
        for i in 0..4000 {
            let origin = Point::new(rng.gen_range(0.25..0.75), rng.gen_range(-0.25..0.25), 1.5);
            // Mostly straight down (the heightmap), some oblique.
            let dir = if i % 4 == 0 {
                vector![rng.gen_range(-0.5..0.5), rng.gen_range(-0.5..0.5), -1.0].normalize()
            } else {
                vector![0.0, 0.0, -1.0]
            };
            let ray = Ray::new(origin, dir);
            let a = world.cast_ray_among(&colliders, &ray, 2.5);
            let b = scene.cast(0..colliders.len(), &ray, 2.5);
            // How far outside collider k's parts (plane distance) a point is.
            let outside = |k: usize, p: &Point<f32>| {
                scene.entries[k]
                    .1
                    .iter()
                    .map(|part| match part {
                        Placed::Planes { planes, .. } => planes
                            .iter()
                            .map(|(n, d)| n.dot(&p.coords) - d)
                            .fold(f32::MIN, f32::max),
                        Placed::Shape { .. } => 0.0,
                    })
                    .fold(f32::MAX, f32::min)
            };
            match (a, b) {
                (None, None) => {}
                (Some((ka, ha)), Some((kb, hb)))
                    if ka == kb && (ha.time_of_impact - hb.time_of_impact).abs() < 1e-4 =>
                {
                    hits += 1
                }
                (Some((ka, ha)), b) if b.is_none_or(|b| ha.time_of_impact < b.1.time_of_impact) => {
                    // parry stops early beside a steep side: its point is
                    // strictly outside the hull (a face plane through hull
                    // vertices separates it from all of them).
                    let off = outside(ka, &ray.point_at(ha.time_of_impact));
                    assert!(
                        off > 0.0,
                        "ray {i}: parry {a:?}, planes {b:?}, {off} m outside"
                    );
                    hits += 1;
                    early += 1;
                }
                _ => {
                    // parry misses a part the ray enters (or hits it late).
                    hits += 1;
                    missed += 1;
                }
            }
        }
        assert!(hits > 1000, "{hits} hits");
        eprintln!("{hits} hits; parry early {early}, late or missing {missed}");
        // (8 % of the hits on the scanned meshes, none on boxes.)
        assert!(
            early + missed <= hits / 8,
            "{early} + {missed} of {hits} differ"
        );
        assert!(
            missed <= hits / 100,
            "{missed} of {hits}: parry late or missing"
        );
    }

    #[test]
    fn planes_cast_like_parry_on_the_primitive_set() {
        agrees_with_parry(&Ycb7Primitives.load().unwrap(), 9000);
    }

    #[test]
    fn planes_cast_like_parry_on_the_meshes() {
        let Some(dir) = crate::objects::shared_ycb_dir() else {
            eprintln!("SKIPPED: ../shared/ycb not found; mesh ray casts not tested");
            return;
        };
        agrees_with_parry(&MeshDir { dir, classes: None }.load().unwrap(), 9001);
    }

    #[test]
    fn clipping_a_unit_cube() {
        let hull = RayHull::new(&SharedShape::cuboid(0.5, 0.5, 0.5));
        let Part::Planes { planes, .. } = &hull.parts[0] else {
            panic!("a cuboid becomes planes");
        };
        let down = Ray::new(Point::new(0.2, -0.3, 2.0), vector![0.0, 0.0, -1.0]);
        let hit = clip(planes, &down, 10.0).unwrap();
        assert!((hit.time_of_impact - 1.5).abs() < 1e-6);
        assert!((hit.normal - vector![0.0, 0.0, 1.0]).norm() < 1e-6);
        let beside = Ray::new(Point::new(0.6, 0.0, 2.0), vector![0.0, 0.0, -1.0]);
        assert!(clip(planes, &beside, 10.0).is_none());
        let short = clip(planes, &down, 1.0);
        assert!(short.is_none(), "the cube is beyond max_toi");
    }
}
