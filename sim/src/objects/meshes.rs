//! Mesh object sets: a directory of `NAME/model.urdf`, each naming an OBJ
//! collision mesh already split into convex parts (one `o` group per part),
//! as in `../shared/ycb`. Each group becomes one convex hull of a compound
//! collider, simplified to the few vertices that keep it within a millimetre
//! ([`simplify_hull`]), and parts whose joint hull fills in almost nothing
//! are merged ([`merge_parts`]): contact cost grows with both counts. Mass
//! and centre of mass come from the URDF's `<inertial>`, the inertia tensor
//! from the hull volume (the URDFs carry placeholder tensors).

use std::path::{Path, PathBuf};

use rapier3d::na::UnitQuaternion;
use rapier3d::prelude::{Isometry, Point, SharedShape, Translation, Vector};

use super::{ObjectClass, ObjectSet, ObjectSource};
use crate::error::{Result, SimError};
use crate::raycast::hull_planes;

/// The seven SafePicking classes (DESIGN.md section 2) as folders of
/// `../shared/ycb`, in the reference's one-hot order (003, 004, 006, 019,
/// 021, 035, 036): what a directory holding all of them means by default.
pub const SHARED_YCB7: [&str; 7] = [
    "YcbCrackerBox",
    "YcbSugarBox",
    "YcbMustardBottle",
    "YcbPitcherBase",
    "YcbBleachCleanser",
    "YcbPowerDrill",
    "YcbWoodBlock",
];

/// The earlier stand-in set (three SafePicking classes and four other YCB
/// objects of similar size), kept for benchmarks against earlier numbers:
/// `DIR:` followed by these names.
pub const STAND_IN7: [&str; 7] = [
    "YcbCrackerBox",
    "YcbMustardBottle",
    "YcbPowerDrill",
    "YcbMasterChefCan",
    "YcbChipsCan",
    "YcbGelatinBox",
    "YcbPottedMeatCan",
];

/// A directory of URDF + OBJ models.
#[derive(Clone, Debug)]
pub struct MeshDir {
    /// The directory holding one folder per class.
    pub dir: PathBuf,
    /// Folder names to use, in one-hot order. `None`: [`SHARED_YCB7`] when all
    /// seven are present, else every folder with a `model.urdf`, sorted.
    pub classes: Option<Vec<String>>,
}

impl MeshDir {
    fn class_names(&self) -> Result<Vec<String>> {
        if let Some(c) = &self.classes {
            return Ok(c.clone());
        }
        if SHARED_YCB7
            .iter()
            .all(|n| self.dir.join(n).join("model.urdf").is_file())
        {
            return Ok(SHARED_YCB7.iter().map(|s| s.to_string()).collect());
        }
        let mut names = Vec::new();
        let rd = std::fs::read_dir(&self.dir).map_err(|e| SimError::io(&self.dir, e))?;
        for entry in rd {
            let entry = entry.map_err(|e| SimError::io(&self.dir, e))?;
            if entry.path().join("model.urdf").is_file() {
                names.push(entry.file_name().to_string_lossy().into_owned());
            }
        }
        names.sort();
        if names.is_empty() {
            return Err(SimError::model(
                &self.dir,
                "no NAME/model.urdf found in this directory",
            ));
        }
        Ok(names)
    }
}

impl ObjectSource for MeshDir {
    fn load(&self) -> Result<ObjectSet> {
        let classes = self
            .class_names()?
            .iter()
            .map(|name| load_urdf_class(&self.dir.join(name).join("model.urdf"), name))
            .collect::<Result<Vec<_>>>()?;
        ObjectSet::new(self.dir.display().to_string(), classes)
    }
}

fn parse_floats<const N: usize>(path: &Path, what: &str, s: &str) -> Result<[f32; N]> {
    let v: Vec<f32> = s
        .split_whitespace()
        .map(|t| t.parse::<f32>())
        .collect::<Result<_, _>>()
        .map_err(|e| SimError::model(path, format!("{what} {s:?}: {e}")))?;
    v.try_into()
        .map_err(|_| SimError::model(path, format!("{what} {s:?}: expected {N} numbers")))
}

fn parse_origin(path: &Path, node: Option<roxmltree::Node>) -> Result<Isometry<f32>> {
    let Some(node) = node else {
        return Ok(Isometry::identity());
    };
    let xyz = match node.attribute("xyz") {
        Some(s) => parse_floats::<3>(path, "origin xyz", s)?,
        None => [0.0; 3],
    };
    let rpy = match node.attribute("rpy") {
        Some(s) => parse_floats::<3>(path, "origin rpy", s)?,
        None => [0.0; 3],
    };
    Ok(Isometry::from_parts(
        Translation::new(xyz[0], xyz[1], xyz[2]),
        UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
    ))
}

fn child<'a, 'i>(node: roxmltree::Node<'a, 'i>, name: &str) -> Option<roxmltree::Node<'a, 'i>> {
    node.children().find(|c| c.has_tag_name(name))
}

/// What a URDF says of an object, its collision meshes as raw point clouds.
pub struct UrdfModel {
    /// Mass (kg).
    pub mass: f32,
    /// Centre of mass in the object frame (m).
    pub com: Vector<f32>,
    /// Lateral friction.
    pub friction: f32,
    /// Per OBJ group: the file, the group's name and its vertices in the
    /// object frame (collision origin and scale applied).
    pub parts: Vec<(PathBuf, String, Vec<Point<f32>>)>,
}

/// Reads a URDF whose first link holds the inertial and the collision meshes.
pub fn read_urdf(urdf: &Path) -> Result<UrdfModel> {
    let text = std::fs::read_to_string(urdf).map_err(|e| SimError::io(urdf, e))?;
    let doc = roxmltree::Document::parse(&text)
        .map_err(|e| SimError::model(urdf, format!("not valid XML: {e}")))?;
    let link = doc
        .descendants()
        .find(|n| n.has_tag_name("link"))
        .ok_or_else(|| SimError::model(urdf, "no <link> element"))?;
    let inertial =
        child(link, "inertial").ok_or_else(|| SimError::model(urdf, "link has no <inertial>"))?;
    let mass: f32 = child(inertial, "mass")
        .and_then(|m| m.attribute("value"))
        .ok_or_else(|| SimError::model(urdf, "<inertial> has no <mass value=...>"))?
        .trim()
        .parse()
        .map_err(|e| SimError::model(urdf, format!("mass: {e}")))?;
    if !(mass.is_finite() && mass > 0.0) {
        return Err(SimError::model(
            urdf,
            format!("mass {mass} must be positive"),
        ));
    }
    let com = parse_origin(urdf, child(inertial, "origin"))?
        .translation
        .vector;
    let friction = child(link, "contact")
        .and_then(|c| child(c, "lateral_friction"))
        .and_then(|f| f.attribute("value"))
        .map(|v| {
            v.trim()
                .parse::<f32>()
                .map_err(|e| SimError::model(urdf, format!("lateral_friction: {e}")))
        })
        .transpose()?
        .unwrap_or(super::primitives::FRICTION);

    let mut raw: Vec<(PathBuf, String, Vec<Point<f32>>)> = Vec::new();
    for collision in link.children().filter(|c| c.has_tag_name("collision")) {
        let origin = parse_origin(urdf, child(collision, "origin"))?;
        let mesh = child(collision, "geometry")
            .and_then(|g| child(g, "mesh"))
            .ok_or_else(|| SimError::model(urdf, "<collision> without <geometry><mesh>"))?;
        let file = mesh
            .attribute("filename")
            .ok_or_else(|| SimError::model(urdf, "<mesh> without filename"))?;
        let scale = match mesh.attribute("scale") {
            Some(s) => parse_floats::<3>(urdf, "mesh scale", s)?,
            None => [1.0; 3],
        };
        let obj = urdf.parent().unwrap_or(Path::new(".")).join(file);
        for (group, points) in read_obj_groups(&obj)? {
            let pts: Vec<Point<f32>> = points
                .iter()
                .map(|p| origin * Point::new(p[0] * scale[0], p[1] * scale[1], p[2] * scale[2]))
                .collect();
            raw.push((obj.clone(), group, pts));
        }
    }
    Ok(UrdfModel {
        mass,
        com,
        friction,
        parts: raw,
    })
}

/// Loads one class from a URDF whose first link holds the inertial and the
/// collision meshes: each OBJ group's convex hull, simplified
/// ([`simplify_hull`]), then nearly convex neighbours merged ([`merge_parts`]).
pub fn load_urdf_class(urdf: &Path, name: &str) -> Result<ObjectClass> {
    let UrdfModel {
        mass,
        com,
        friction,
        parts: raw,
    } = read_urdf(urdf)?;
    let mut parts = Vec::with_capacity(raw.len());
    for (obj, group, pts) in raw {
        let hull = SharedShape::convex_hull(&pts)
            .filter(|_| hull_volume(&pts) > 1e-9)
            .ok_or_else(|| {
                SimError::model(
                    &obj,
                    format!("group {group:?}: degenerate convex hull (no volume)"),
                )
            })?;
        parts.push(simplify_hull(hull));
    }
    let mut parts = merge_parts(parts);
    let shape = match parts.len() {
        0 => return Err(SimError::model(urdf, "no collision mesh")),
        1 => parts.pop().expect("one part"),
        _ => SharedShape::compound(
            parts
                .into_iter()
                .map(|p| (Isometry::identity(), p))
                .collect(),
        ),
    };
    let mut class = ObjectClass::uniform(name, shape, mass, friction);
    // The URDF's centre of mass wins over the uniform-density one.
    class.mass_properties.local_com = Point::from(Vector::from(com));
    Ok(class)
}

/// Most vertices kept per convex part. Contact cost grows with the vertex
/// count (support-point searches run over every vertex), and a few scanned
/// parts have hundreds.
pub const MAX_HULL_VERTICES: usize = 64;

/// How far (m) a simplified hull's surface may lie inside any vertex of the
/// part it replaces. Simplification only removes vertices, so the simplified
/// hull lies inside the original and the outer size shrinks by at most this.
pub const HULL_TOLERANCE: f32 = 1.0e-3;

/// Volume a simplified hull may lose, as a fraction of the part's volume.
pub const HULL_VOLUME_TOLERANCE: f32 = 0.02;

/// Re-hulls `hull` with [`simplify_points`] and the crate's tolerances.
/// Non-polyhedra are returned unchanged.
pub fn simplify_hull(hull: SharedShape) -> SharedShape {
    let Some(poly) = hull.as_convex_polyhedron() else {
        return hull;
    };
    let s = simplify_points(
        poly.points(),
        HULL_TOLERANCE,
        HULL_VOLUME_TOLERANCE,
        MAX_HULL_VERTICES,
    );
    s.hull.unwrap_or(hull)
}

/// The outcome of [`simplify_points`].
pub struct Simplified {
    /// The simplified hull; `None` when every vertex was kept.
    pub hull: Option<SharedShape>,
    /// Vertices kept.
    pub vertices: usize,
    /// Largest distance (m) of a dropped vertex outside the simplified hull.
    pub distance: f32,
    /// Volume lost, as a fraction of the full hull's.
    pub volume_lost: f32,
}

/// A convex part being merged: its shape, vertices and volume.
type Part = (SharedShape, Vec<Point<f32>>, f32);

/// Volume of the convex hull of `pts` (m^3; 0 when they span none), from
/// the same triangulation as the simplification's distances.
pub fn hull_volume(pts: &[Point<f32>]) -> f32 {
    hull_planes(pts).map_or(0.0, |(_, v)| v)
}

/// Chooses as few of the convex points `pts` as keep every dropped one within
/// `tolerance` of their hull (distance outside its face planes) and the
/// volume within `volume_tolerance`, at most `max`: the six axis extremes
/// first, then greedily the point farthest outside. Deterministic.
pub fn simplify_points(
    pts: &[Point<f32>],
    tolerance: f32,
    volume_tolerance: f32,
    max: usize,
) -> Simplified {
    let full = hull_planes(pts).map_or(0.0, |(_, v)| v);
    let mut chosen: Vec<usize> = Vec::with_capacity(max);
    for axis in 0..3 {
        for sign in [1.0f32, -1.0] {
            if let Some(i) = (0..pts.len())
                .max_by(|a, b| (sign * pts[*a][axis]).total_cmp(&(sign * pts[*b][axis])))
            {
                if !chosen.contains(&i) {
                    chosen.push(i);
                }
            }
        }
    }
    // Squared distance to the chosen set: the fallback while the chosen
    // points span no volume yet.
    let mut near: Vec<f32> = pts
        .iter()
        .map(|p| {
            chosen
                .iter()
                .map(|c| (p - pts[*c]).norm_squared())
                .fold(f32::MAX, f32::min)
        })
        .collect();
    while chosen.len() < pts.len() {
        let kept: Vec<Point<f32>> = chosen.iter().map(|i| pts[*i]).collect();
        let next = match hull_planes(&kept) {
            Some((planes, volume)) => {
                let outside = |p: &Point<f32>| {
                    planes
                        .iter()
                        .map(|(n, d)| n.dot(&p.coords) - d)
                        .fold(0.0f32, f32::max)
                };
                let (far, distance) = (0..pts.len())
                    .filter(|i| !chosen.contains(i))
                    .map(|i| (i, outside(&pts[i])))
                    .max_by(|a, b| a.1.total_cmp(&b.1))
                    .expect("fewer chosen than points");
                let volume_lost = 1.0 - volume / full;
                if (distance <= tolerance && volume_lost <= volume_tolerance) || chosen.len() >= max
                {
                    return Simplified {
                        hull: SharedShape::convex_hull(&kept),
                        vertices: chosen.len(),
                        distance,
                        volume_lost,
                    };
                }
                far
            }
            None => (0..pts.len())
                .max_by(|a, b| near[*a].total_cmp(&near[*b]))
                .expect("non-empty"),
        };
        chosen.push(next);
        for (d, p) in near.iter_mut().zip(pts) {
            *d = d.min((p - pts[next]).norm_squared());
        }
    }
    Simplified {
        hull: None,
        vertices: pts.len(),
        distance: 0.0,
        volume_lost: 0.0,
    }
}

/// Volume two convex parts may gain by being replaced with the hull of both,
/// as a fraction of the whole object's volume, and in total over all merges.
pub const MERGE_TOLERANCE: f32 = 0.01;
pub const MERGE_TOTAL_TOLERANCE: f32 = 0.02;

/// Replaces pairs of convex parts by the hull of both while that fills in
/// little: the pair whose joint hull adds the least volume first, as long as
/// it adds at most [`MERGE_TOLERANCE`] of the object's volume and all merges
/// together at most [`MERGE_TOTAL_TOLERANCE`]. Fewer parts mean fewer
/// contact manifolds per object pair. The outer size never changes (the hull
/// of a union has the union's bounds). Deterministic.
pub fn merge_parts(parts: Vec<SharedShape>) -> Vec<SharedShape> {
    let points = |s: &SharedShape| -> Vec<Point<f32>> {
        s.as_convex_polyhedron()
            .map(|p| p.points().to_vec())
            .unwrap_or_default()
    };
    // Stable slots; a merged pair lives on in the lower slot.
    let mut slots: Vec<Option<Part>> = parts
        .into_iter()
        .map(|s| {
            let p = points(&s);
            let v = hull_volume(&p);
            Some((s, p, v))
        })
        .collect();
    let total: f32 = slots.iter().flatten().map(|(_, _, v)| v).sum();
    let n = slots.len();
    let gain = |slots: &[Option<Part>], i: usize, j: usize| match (&slots[i], &slots[j]) {
        (Some((_, a, va)), Some((_, b, vb))) if !a.is_empty() && !b.is_empty() => {
            let both: Vec<Point<f32>> = a.iter().chain(b).copied().collect();
            Some(hull_volume(&both) - va - vb)
        }
        _ => None,
    };
    let mut gains: Vec<Vec<Option<f32>>> = (0..n)
        .map(|i| {
            (0..n)
                .map(|j| if j > i { gain(&slots, i, j) } else { None })
                .collect()
        })
        .collect();
    let mut added = 0.0f32;
    loop {
        let best = (0..n)
            .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
            .filter_map(|(i, j)| gains[i][j].map(|g| (i, j, g)))
            .min_by(|a, b| a.2.total_cmp(&b.2));
        let Some((i, j, g)) = best else { break };
        if g > MERGE_TOLERANCE * total || added + g.max(0.0) > MERGE_TOTAL_TOLERANCE * total {
            break;
        }
        let (_, b, _) = slots[j].take().expect("live slot");
        let (_, a, _) = slots[i].take().expect("live slot");
        let both: Vec<Point<f32>> = a.into_iter().chain(b).collect();
        let Some(h) = SharedShape::convex_hull(&both) else {
            break;
        };
        let h = simplify_hull(h);
        let p = points(&h);
        let v = hull_volume(&p);
        slots[i] = Some((h, p, v));
        added += g.max(0.0);
        for k in 0..n {
            let (lo, hi) = (k.min(j), k.max(j));
            gains[lo][hi] = None;
            if k != i {
                let (lo, hi) = (k.min(i), k.max(i));
                gains[lo][hi] = gain(&slots, lo, hi);
            }
        }
    }
    slots.into_iter().flatten().map(|(s, _, _)| s).collect()
}

/// Reads the vertices of an OBJ file grouped by `o` (or `g`) statements.
/// Faces are ignored: each group is treated as the point cloud of one convex part.
pub fn read_obj_groups(path: &Path) -> Result<Vec<(String, Vec<[f32; 3]>)>> {
    let text = std::fs::read_to_string(path).map_err(|e| SimError::io(path, e))?;
    let mut groups: Vec<(String, Vec<[f32; 3]>)> = Vec::new();
    for (lineno, line) in text.lines().enumerate() {
        let mut it = line.split_whitespace();
        match it.next() {
            Some("o") | Some("g") => {
                let name = it.collect::<Vec<_>>().join(" ");
                // A `g` right after an `o` names the same part.
                if !matches!(groups.last(), Some((_, v)) if v.is_empty()) {
                    groups.push((name, Vec::new()));
                }
            }
            Some("v") => {
                let coords: Vec<f32> = it
                    .take(3)
                    .map(str::parse::<f32>)
                    .collect::<Result<_, _>>()
                    .map_err(|e| SimError::model(path, format!("line {}: {e}", lineno + 1)))?;
                let [x, y, z] = coords[..] else {
                    return Err(SimError::model(
                        path,
                        format!("line {}: vertex needs 3 coordinates", lineno + 1),
                    ));
                };
                if !(x.is_finite() && y.is_finite() && z.is_finite()) {
                    return Err(SimError::model(
                        path,
                        format!("line {}: non-finite vertex", lineno + 1),
                    ));
                }
                if groups.is_empty() {
                    groups.push(("default".into(), Vec::new()));
                }
                groups.last_mut().expect("a group").1.push([x, y, z]);
            }
            _ => {}
        }
    }
    groups.retain(|(_, v)| !v.is_empty());
    if groups.is_empty() {
        return Err(SimError::model(path, "no vertices"));
    }
    Ok(groups)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    #[test]
    fn malformed_files_give_errors_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let obj = dir.path().join("m.obj");
        std::fs::File::create(&obj)
            .unwrap()
            .write_all(b"o a\nv 0 0 zero\n")
            .unwrap();
        let err = read_obj_groups(&obj).unwrap_err().to_string();
        assert!(err.contains("m.obj") && err.contains("line 2"), "{err}");

        let urdf = dir.path().join("model.urdf");
        std::fs::write(&urdf, "<robot><link name='x'></link>").unwrap();
        let err = load_urdf_class(&urdf, "x").unwrap_err().to_string();
        assert!(err.contains("model.urdf") && err.contains("XML"), "{err}");

        std::fs::write(&urdf, "<robot><link name='x'/></robot>").unwrap();
        let err = load_urdf_class(&urdf, "x").unwrap_err().to_string();
        assert!(err.contains("inertial"), "{err}");

        // A flat part has no volume.
        std::fs::write(&obj, "o a\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\n").unwrap();
        std::fs::write(
            &urdf,
            "<robot><link name='x'><inertial><mass value='1'/></inertial>\
             <collision><geometry><mesh filename='m.obj'/></geometry></collision></link></robot>",
        )
        .unwrap();
        let err = load_urdf_class(&urdf, "x").unwrap_err().to_string();
        assert!(err.contains("degenerate"), "{err}");
    }

    fn cuboid_points(min: [f32; 3], max: [f32; 3]) -> Vec<Point<f32>> {
        let mut p = Vec::new();
        for i in 0..8 {
            let c = |k: usize| if i >> k & 1 == 1 { max[k] } else { min[k] };
            p.push(Point::new(c(0), c(1), c(2)));
        }
        p
    }

    #[test]
    fn simplification_drops_vertices_that_barely_bulge_and_keeps_corners() {
        // A 10 x 6 x 4 cm box whose faces carry 200 points bulging at most 0.3 mm.
        let mut pts = cuboid_points([0.0; 3], [0.1, 0.06, 0.04]);
        for k in 0..200 {
            let (u, v) = (
                (k % 20) as f32 / 20.0 + 0.025,
                (k / 20) as f32 / 10.0 + 0.05,
            );
            let bulge =
                0.0003 * (std::f32::consts::PI * u).sin() * (std::f32::consts::PI * v).sin();
            pts.push(Point::new(0.1 * u, 0.06 * v, 0.04 + bulge));
        }
        let s = simplify_points(
            &pts,
            HULL_TOLERANCE,
            HULL_VOLUME_TOLERANCE,
            MAX_HULL_VERTICES,
        );
        // The corners, and the bulge's top as the +z extreme.
        assert!(s.vertices <= 9, "{} vertices", s.vertices);
        assert!(s.distance <= 0.0003 + 1e-6 && s.volume_lost < 0.01);
        // Axis extremes are always kept: the bounds do not move.
        let b = s.hull.unwrap().compute_local_aabb();
        let a = rapier3d::parry::bounding_volume::Aabb::from_points(&pts);
        assert!((b.mins - a.mins).norm() < 1e-6 && (b.maxs - a.maxs).norm() < 1e-6);
    }

    #[test]
    fn merging_joins_halves_of_a_box_but_not_an_l_shape() {
        let hull = |min, max| SharedShape::convex_hull(&cuboid_points(min, max)).unwrap();
        let halves = vec![
            hull([0.0; 3], [0.05, 0.06, 0.04]),
            hull([0.05, 0.0, 0.0], [0.1, 0.06, 0.04]),
        ];
        let merged = merge_parts(halves);
        assert_eq!(merged.len(), 1);
        let v = hull_volume(merged[0].as_convex_polyhedron().unwrap().points());
        assert!((v - 0.1 * 0.06 * 0.04).abs() < 1e-9, "{v}");
        // An L: its joint hull would fill a quarter of the bounding square.
        let l = vec![
            hull([0.0; 3], [0.1, 0.02, 0.04]),
            hull([0.0, 0.02, 0.0], [0.02, 0.1, 0.04]),
        ];
        assert_eq!(merge_parts(l).len(), 2);
    }

    #[test]
    fn shared_ycb_meshes_load() {
        let Some(dir) = crate::objects::shared_ycb_dir() else {
            eprintln!("SKIPPED: ../shared/ycb not found; mesh set not tested");
            return;
        };
        let set = MeshDir { dir, classes: None }.load().unwrap();
        assert_eq!(set.len(), 7);
        let cracker = &set.classes()[0];
        assert_eq!(cracker.name, "YcbCrackerBox");
        assert!((cracker.mass - 0.411).abs() < 1e-6);
        let e = cracker.shape.compute_local_aabb().extents() * 1000.0;
        assert!(
            (e.x - 61.6).abs() < 1.0 && (e.y - 157.5).abs() < 1.0 && (e.z - 206.8).abs() < 1.0,
            "{e}"
        );
        let com = cracker.mass_properties.local_com;
        assert!((com.x - 0.03).abs() < 1e-6 && (com.z + 0.02).abs() < 1e-6);
        let names: Vec<&str> = set.classes().iter().map(|c| c.name.as_str()).collect();
        assert_eq!(names, SHARED_YCB7);
        // The drill's 9 convex parts and the pitcher's 16 are partly merged.
        let parts = |c: &ObjectClass| c.shape.as_compound().map_or(1, |c| c.shapes().len());
        assert_eq!(parts(&set.classes()[5]), 7);
        assert_eq!(parts(&set.classes()[3]), 8);
        // Every class of the directory, against the hulls of its OBJ groups:
        // the outer size within a millimetre, at most MAX_HULL_VERTICES per
        // part, the volume within 3 % for the seven SafePicking classes and
        // the stand-ins; smooth round ones (pear, tennis ball: an inscribed
        // 64-vertex hull) lose up to 8 %.
        let dir = crate::objects::shared_ycb_dir().unwrap();
        let all = MeshDir {
            dir: dir.clone(),
            classes: Some(
                std::fs::read_dir(&dir)
                    .unwrap()
                    .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                    .filter(|n| dir.join(n).join("model.urdf").is_file())
                    .collect(),
            ),
        };
        let points = |s: &SharedShape| -> Vec<Vec<Point<f32>>> {
            match s.as_compound() {
                Some(c) => c
                    .shapes()
                    .iter()
                    .map(|(_, p)| p.as_convex_polyhedron().unwrap().points().to_vec())
                    .collect(),
                None => vec![s.as_convex_polyhedron().unwrap().points().to_vec()],
            }
        };
        let mut checked = 0;
        for name in all.classes.clone().unwrap() {
            let urdf = dir.join(&name).join("model.urdf");
            let raw: Vec<Vec<Point<f32>>> = read_urdf(&urdf)
                .unwrap()
                .parts
                .iter()
                .map(|(_, _, p)| {
                    SharedShape::convex_hull(p)
                        .unwrap()
                        .as_convex_polyhedron()
                        .unwrap()
                        .points()
                        .to_vec()
                })
                .collect();
            let class = load_urdf_class(&urdf, &name).unwrap();
            let loaded = points(&class.shape);
            let bounds = |p: &[Vec<Point<f32>>]| {
                let all: Vec<Point<f32>> = p.iter().flatten().copied().collect();
                rapier3d::parry::bounding_volume::Aabb::from_points(&all)
            };
            let (a, b) = (bounds(&raw), bounds(&loaded));
            assert!(
                (a.mins - b.mins).abs().max() < 1e-3 && (a.maxs - b.maxs).abs().max() < 1e-3,
                "{name}: outer size changed"
            );
            let volume = |p: &[Vec<Point<f32>>]| p.iter().map(|p| hull_volume(p)).sum::<f32>();
            let (va, vb) = (volume(&raw), volume(&loaded));
            let tolerance =
                if SHARED_YCB7.contains(&name.as_str()) || STAND_IN7.contains(&name.as_str()) {
                    0.03
                } else {
                    0.08
                };
            assert!(
                (va - vb).abs() / va < tolerance,
                "{name}: volume {va} vs {vb}"
            );
            assert!(
                loaded.iter().all(|p| p.len() <= MAX_HULL_VERTICES),
                "{name}"
            );
            checked += 1;
        }
        assert!(checked >= 20, "{checked} classes");
        // A simplified part keeps every dropped vertex within the tolerance.
        let can = read_urdf(&dir.join("YcbPottedMeatCan/model.urdf")).unwrap();
        let pts = &can.parts[0].2;
        let s = simplify_points(
            pts,
            HULL_TOLERANCE,
            HULL_VOLUME_TOLERANCE,
            MAX_HULL_VERTICES,
        );
        assert!(s.hull.is_some() && s.vertices <= MAX_HULL_VERTICES);
        assert!(s.distance <= HULL_TOLERANCE && s.volume_lost <= HULL_VOLUME_TOLERANCE);
    }
}
