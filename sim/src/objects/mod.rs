//! Object sets: the classes that piles are made of.
//!
//! Every set, built-in or loaded from files, is produced by an [`ObjectSource`]
//! and used through the same [`ObjectSet`] value: one collision shape (usually a
//! compound of convex parts), a mass and a centre of mass per class.
//!
//! * [`primitives::Ycb7Primitives`]: the seven SafePicking classes built from
//!   boxes and cylinders sized after the real objects (`ycb7`, the default).
//! * [`meshes::MeshDir`]: `NAME/model.urdf` plus convex-part OBJ files, the
//!   layout of `../shared/ycb`.

pub mod hull;
pub mod meshes;
pub mod primitives;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use rapier3d::prelude::{MassProperties, SharedShape};

use crate::error::{Result, SimError};
use crate::raycast::{RayHull, SharedRayHull};

/// One object class: geometry and mass, in the object's own frame.
#[derive(Clone)]
pub struct ObjectClass {
    /// Human-readable class name (for example `003_cracker_box`).
    pub name: String,
    /// Mass in kilograms.
    pub mass: f32,
    /// Collision shape in the object frame (a compound of convex parts or a primitive).
    pub shape: SharedShape,
    /// Mass properties (mass, centre of mass, inertia) in the object frame.
    pub mass_properties: MassProperties,
    /// Coulomb friction coefficient.
    pub friction: f32,
    /// The shape's convex parts prepared for exact ray casts (heightmaps).
    pub ray_hull: SharedRayHull,
}

impl std::fmt::Debug for ObjectClass {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ObjectClass")
            .field("name", &self.name)
            .field("mass", &self.mass)
            .field("com", &self.mass_properties.local_com)
            .finish()
    }
}

impl ObjectClass {
    /// A class whose mass is spread uniformly over `shape`'s volume.
    pub fn uniform(name: impl Into<String>, shape: SharedShape, mass: f32, friction: f32) -> Self {
        let unit = shape.mass_properties(1.0);
        let density = mass / unit.mass();
        Self {
            name: name.into(),
            mass,
            mass_properties: shape.mass_properties(density),
            ray_hull: Arc::new(RayHull::new(&shape)),
            shape,
            friction,
        }
    }

    /// Half the diagonal of the local bounding box: a bound on the object's radius.
    pub fn bounding_radius(&self) -> f32 {
        self.shape.compute_local_aabb().half_extents().norm()
    }
}

/// A set of object classes; class index `i` is the one-hot index `i` of the
/// pose observation. Cheap to clone (shapes are shared).
#[derive(Clone, Debug)]
pub struct ObjectSet {
    name: String,
    classes: Arc<Vec<ObjectClass>>,
}

impl ObjectSet {
    /// Builds a set; fails when it is empty or has more than 255 classes.
    pub fn new(name: impl Into<String>, classes: Vec<ObjectClass>) -> Result<Self> {
        let name = name.into();
        if classes.is_empty() || classes.len() > 255 {
            return Err(SimError::Config(format!(
                "object set {name:?} has {} classes; 1 to 255 are supported",
                classes.len()
            )));
        }
        Ok(Self {
            name,
            classes: Arc::new(classes),
        })
    }

    /// The set's name (`ycb7`, or the directory it was loaded from).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The classes, in one-hot order.
    pub fn classes(&self) -> &[ObjectClass] {
        &self.classes
    }

    /// Number of classes (C).
    pub fn len(&self) -> usize {
        self.classes.len()
    }

    /// Always false: a set has at least one class.
    pub fn is_empty(&self) -> bool {
        self.classes.is_empty()
    }

    /// A stable 64-bit fingerprint of class names, masses and shapes: their
    /// bounding boxes, convex parts, vertex counts and volumes. Pile files
    /// record it so that a pile is never replayed with another set, nor with
    /// the same meshes simplified differently.
    pub fn fingerprint(&self) -> u64 {
        let mut h = Fnv::new();
        for c in self.classes.iter() {
            h.write(c.name.as_bytes());
            h.write(&c.mass.to_le_bytes());
            let aabb = c.shape.compute_local_aabb();
            for v in aabb.mins.iter().chain(aabb.maxs.iter()) {
                // Millimetre rounding: insensitive to float noise in hull building.
                h.write(&((v * 1000.0).round() as i32).to_le_bytes());
            }
            let parts: Vec<&dyn rapier3d::parry::shape::Shape> = match c.shape.as_compound() {
                Some(k) => k.shapes().iter().map(|(_, s)| &**s).collect(),
                None => vec![&*c.shape],
            };
            h.write(&(parts.len() as u32).to_le_bytes());
            for p in parts {
                let vertices = hull::FastHull::polyhedron_of(p).map_or(0, |p| p.points().len());
                h.write(&(vertices as u32).to_le_bytes());
                // Volume in 0.1 cm^3, rounded for the same reason.
                let volume = p.mass_properties(1.0).mass() * 1e7;
                h.write(&(volume.round() as i64).to_le_bytes());
            }
        }
        h.finish()
    }
}

/// Anything that can produce an [`ObjectSet`].
pub trait ObjectSource {
    /// Loads (or builds) the set. Errors name the file or value at fault.
    fn load(&self) -> Result<ObjectSet>;
}

/// Which object set to use, as written in configuration and on the command line:
/// `ycb7` for the built-in set, or a directory path, optionally followed by
/// `:NAME,NAME,...` to choose classes (folder names) from it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ObjectSetSpec {
    /// The built-in primitive set of the seven SafePicking classes.
    Ycb7,
    /// A directory of meshes, with an optional explicit class list.
    Dir {
        dir: PathBuf,
        classes: Option<Vec<String>>,
    },
}

impl ObjectSetSpec {
    /// Parses `ycb7`, `DIR` or `DIR:A,B,C`. A path that does not exist is an error.
    pub fn parse(spec: &str) -> Result<Self> {
        if spec == "ycb7" {
            return Ok(ObjectSetSpec::Ycb7);
        }
        let (dir, classes) = match spec.rsplit_once(':') {
            Some((d, list)) if !list.contains('/') && Path::new(d).is_dir() => (
                d,
                Some(
                    list.split(',')
                        .map(str::trim)
                        .filter(|s| !s.is_empty())
                        .map(String::from)
                        .collect(),
                ),
            ),
            _ => (spec, None),
        };
        let dir = PathBuf::from(dir);
        if !dir.is_dir() {
            return Err(SimError::UnknownObjectSet(spec.to_string()));
        }
        Ok(ObjectSetSpec::Dir { dir, classes })
    }

    /// Loads the set this spec names.
    pub fn load(&self) -> Result<ObjectSet> {
        match self {
            ObjectSetSpec::Ycb7 => primitives::Ycb7Primitives.load(),
            ObjectSetSpec::Dir { dir, classes } => meshes::MeshDir {
                dir: dir.clone(),
                classes: classes.clone(),
            }
            .load(),
        }
    }
}

impl std::fmt::Display for ObjectSetSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ObjectSetSpec::Ycb7 => write!(f, "ycb7"),
            ObjectSetSpec::Dir { dir, classes: None } => write!(f, "{}", dir.display()),
            ObjectSetSpec::Dir {
                dir,
                classes: Some(c),
            } => write!(f, "{}:{}", dir.display(), c.join(",")),
        }
    }
}

/// Where `../shared/ycb` is from the workspace root, if it exists (tests and benchmarks).
pub fn shared_ycb_dir() -> Option<PathBuf> {
    let candidates = [
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/ycb"),
        PathBuf::from("../shared/ycb"),
    ];
    candidates
        .into_iter()
        .find(|p| p.join("YcbCrackerBox/model.urdf").is_file())
}

/// FNV-1a, 64 bit: tiny, stable across platforms and Rust versions.
pub struct Fnv(u64);

impl Fnv {
    /// A fresh hash.
    #[allow(clippy::new_without_default)]
    pub fn new() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
    /// Hashes more bytes.
    pub fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 ^= u64::from(*b);
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
    }
    /// The hash so far.
    pub fn finish(&self) -> u64 {
        self.0
    }
}
