//! Mesh object sets: a directory of `NAME/model.urdf`, each naming an OBJ
//! collision mesh already split into convex parts (one `o` group per part),
//! as in `../shared/ycb`. Each group becomes one convex hull (a
//! [`FastHull`]: parry's polyhedron with vectorised scans) of a compound
//! collider; mass and centre of mass come from the URDF's `<inertial>`, the
//! inertia tensor from the hull volume (the URDFs carry placeholder tensors).

use std::path::{Path, PathBuf};

use rapier3d::na::UnitQuaternion;
use rapier3d::prelude::{Isometry, Point, SharedShape, Translation, Vector};

use super::hull::FastHull;
use super::{ObjectClass, ObjectSet, ObjectSource};
use crate::error::{Result, SimError};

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

/// Loads one class from a URDF whose first link holds the inertial and the
/// collision meshes.
pub fn load_urdf_class(urdf: &Path, name: &str) -> Result<ObjectClass> {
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

    let mut parts: Vec<(Isometry<f32>, SharedShape)> = Vec::new();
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
            let hull = SharedShape::convex_hull(&pts)
                .filter(|h| h.mass_properties(1.0).mass() > 1e-9)
                .ok_or_else(|| {
                    SimError::model(
                        &obj,
                        format!("group {group:?}: degenerate convex hull (no volume)"),
                    )
                })?;
            parts.push((Isometry::identity(), FastHull::wrap(simplify_hull(hull))));
        }
    }
    let shape = match parts.len() {
        0 => return Err(SimError::model(urdf, "no collision mesh")),
        1 => parts.pop().expect("one part").1,
        _ => SharedShape::compound(parts),
    };
    let mut class = ObjectClass::uniform(name, shape, mass, friction);
    // The URDF's centre of mass wins over the uniform-density one.
    class.mass_properties.local_com = Point::from(Vector::from(com));
    Ok(class)
}

/// Most vertices kept per convex part. Contact cost grows with the vertex
/// count (support-point searches run over every vertex), and a few scanned
/// parts have hundreds; farthest-point sampling keeps the extremes, so the
/// outer size is kept and the surface moves by about a millimetre.
pub const MAX_HULL_VERTICES: usize = 48;

/// Re-hulls `hull` from at most [`MAX_HULL_VERTICES`] of its vertices,
/// chosen by deterministic farthest-point sampling (starting with the six
/// axis extremes). Hulls that are small enough are returned unchanged.
pub fn simplify_hull(hull: SharedShape) -> SharedShape {
    let Some(poly) = hull.as_convex_polyhedron() else {
        return hull;
    };
    let pts = poly.points();
    if pts.len() <= MAX_HULL_VERTICES {
        return hull;
    }
    let mut chosen: Vec<usize> = Vec::with_capacity(MAX_HULL_VERTICES);
    for axis in 0..3 {
        for sign in [1.0f32, -1.0] {
            let i = (0..pts.len())
                .max_by(|a, b| (sign * pts[*a][axis]).total_cmp(&(sign * pts[*b][axis])))
                .expect("non-empty");
            if !chosen.contains(&i) {
                chosen.push(i);
            }
        }
    }
    let mut dist: Vec<f32> = pts
        .iter()
        .map(|p| {
            chosen
                .iter()
                .map(|c| (p - pts[*c]).norm_squared())
                .fold(f32::MAX, f32::min)
        })
        .collect();
    while chosen.len() < MAX_HULL_VERTICES {
        let next = (0..pts.len())
            .max_by(|a, b| dist[*a].total_cmp(&dist[*b]))
            .expect("non-empty");
        chosen.push(next);
        for (d, p) in dist.iter_mut().zip(pts) {
            *d = d.min((p - pts[next]).norm_squared());
        }
    }
    let kept: Vec<Point<f32>> = chosen.iter().map(|i| pts[*i]).collect();
    SharedShape::convex_hull(&kept).unwrap_or(hull)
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
        // The drill is split into 9 convex parts, the pitcher into 16.
        let drill = &set.classes()[5];
        assert_eq!(drill.shape.as_compound().map(|c| c.shapes().len()), Some(9));
        let pitcher = &set.classes()[3];
        assert_eq!(
            pitcher.shape.as_compound().map(|c| c.shapes().len()),
            Some(16)
        );
        // Simplified hulls keep the outer size within a millimetre and the volume within 3 %.
        let can = load_urdf_class(
            &crate::objects::shared_ycb_dir()
                .unwrap()
                .join("YcbPottedMeatCan/model.urdf"),
            "YcbPottedMeatCan",
        )
        .unwrap();
        let can = &can;
        let full = SharedShape::convex_hull(
            &read_obj_groups(
                &crate::objects::shared_ycb_dir()
                    .unwrap()
                    .join("YcbPottedMeatCan/collision_vhacd.obj"),
            )
            .unwrap()[0]
                .1
                .iter()
                .map(|p| Point::new(p[0], p[1], p[2]))
                .collect::<Vec<_>>(),
        )
        .unwrap();
        let (a, b) = (full.compute_local_aabb(), can.shape.compute_local_aabb());
        assert!((a.mins - b.mins).abs().max() < 1e-3 && (a.maxs - b.maxs).abs().max() < 1e-3);
        let (va, vb) = (
            full.mass_properties(1.0).mass(),
            can.shape.mass_properties(1.0).mass(),
        );
        assert!((va - vb).abs() / va < 0.03, "volume {va} vs {vb}");
        assert!(FastHull::polyhedron_of(&*can.shape).unwrap().points().len() <= MAX_HULL_VERTICES);
    }

    /// `shape` with parry's own polyhedra in place of the `FastHull`s.
    fn with_parry_hulls(shape: &SharedShape) -> SharedShape {
        if let Some(h) = shape.as_shape::<FastHull>() {
            return SharedShape::new(h.polyhedron().clone());
        }
        match shape.as_compound() {
            Some(c) => SharedShape::compound(
                c.shapes()
                    .iter()
                    .map(|(pose, part)| (*pose, with_parry_hulls(part)))
                    .collect(),
            ),
            None => shape.clone(),
        }
    }

    #[test]
    fn fast_hulls_make_parrys_piles_bit_for_bit() {
        let Some(dir) = crate::objects::shared_ycb_dir() else {
            eprintln!("SKIPPED: ../shared/ycb not found; FastHull piles not compared");
            return;
        };
        let fast = MeshDir { dir, classes: None }.load().unwrap();
        let parts = |s: &SharedShape| s.as_compound().map_or(1, |c| c.shapes().len());
        assert!(fast.classes().iter().all(|c| {
            c.shape
                .as_compound()
                .map_or(c.shape.as_shape::<FastHull>().is_some(), |k| {
                    k.shapes()
                        .iter()
                        .all(|(_, p)| p.as_shape::<FastHull>().is_some())
                })
        }));
        let plain = ObjectSet::new(
            fast.name(),
            fast.classes()
                .iter()
                .map(|c| {
                    let mut c = c.clone();
                    c.shape = with_parry_hulls(&c.shape);
                    c
                })
                .collect(),
        )
        .unwrap();
        for (a, b) in fast.classes().iter().zip(plain.classes()) {
            assert_eq!(parts(&a.shape), parts(&b.shape));
            assert!(b
                .shape
                .as_compound()
                .map_or(b.shape.as_convex_polyhedron().is_some(), |k| {
                    k.shapes()
                        .iter()
                        .all(|(_, p)| p.as_convex_polyhedron().is_some())
                }));
        }
        assert_eq!(fast.fingerprint(), plain.fingerprint());
        // Thousands of steps of drops onto the ground, contacts with the bin
        // walls and between parts, and the visibility rays.
        let cfg = crate::pile::PileConfig::default();
        for seed in [0, 1] {
            let a = crate::pile::generate_pile(&fast, seed, &cfg).unwrap();
            let b = crate::pile::generate_pile(&plain, seed, &cfg).unwrap();
            assert_eq!(a.encode(), b.encode(), "pile {seed}");
        }
    }
}
