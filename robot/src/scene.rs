//! The scene an attempt plans on: object classes and poses, which object
//! is the target and, optionally, where to grasp it. Read from the JSON that
//! `safepicking piles scene` writes or one written by a person, or built from
//! the mapping pipeline's estimate.

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;
use sim::objects::ObjectSet;
use sim::pile::PileObject;

use crate::error::{Result, RobotError};

/// One object: its class index in the object set and its pose
/// (x, y, z in m, then the quaternion x, y, z, w) in the robot base frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SceneObject {
    pub class: u16,
    pub pose: [f32; 7],
}

/// The estimated scene; see the module documentation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    /// Name of the object set the classes index.
    pub object_set: String,
    pub objects: Vec<SceneObject>,
    pub target: usize,
    /// Grasp point on the target (m); `None`: the planner picks the
    /// centroid of the target's visible surface.
    pub grasp: Option<[f32; 3]>,
    /// Where the scene came from (a file, a mapping run).
    pub source: String,
}

impl Scene {
    /// Reads a scene file. Objects name their class by index (`"class": 3`)
    /// or by name (`"class": "YcbCrackerBox"`); when the file lists
    /// `classes`, they must be `set`'s. Errors say which field is wrong.
    pub fn load(path: &Path, set: &ObjectSet) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| RobotError::Io {
            what: format!("reading the scene {}", path.display()),
            source,
        })?;
        let v: Value = serde_json::from_str(&text)
            .map_err(|e| RobotError::Scene(format!("{}: {e}", path.display())))?;
        Self::from_json(&v, set, &path.display().to_string())
    }

    /// [`Scene::load`] of an already parsed document.
    pub fn from_json(v: &Value, set: &ObjectSet, source: &str) -> Result<Self> {
        let bad = |m: String| RobotError::Scene(format!("{source}: {m}"));
        let names: Vec<&str> = set.classes().iter().map(|c| c.name.as_str()).collect();
        if let Some(listed) = v.get("classes").and_then(Value::as_array) {
            let listed: Vec<&str> = listed.iter().filter_map(Value::as_str).collect();
            if listed != names {
                return Err(bad(format!(
                    "its classes {listed:?} are not the object set {}'s {names:?}",
                    set.name()
                )));
            }
        }
        let objects = v
            .get("objects")
            .and_then(Value::as_array)
            .ok_or_else(|| bad("no \"objects\" array".into()))?;
        let mut out = Vec::with_capacity(objects.len());
        for (i, o) in objects.iter().enumerate() {
            let class = match o.get("class") {
                Some(Value::Number(n)) => n
                    .as_u64()
                    .filter(|c| (*c as usize) < names.len())
                    .ok_or_else(|| {
                        bad(format!(
                            "object {i}: class {n} is not one of the {} classes",
                            names.len()
                        ))
                    })? as u16,
                Some(Value::String(s)) => names.iter().position(|n| n == s).ok_or_else(|| {
                    bad(format!("object {i}: unknown class {s:?}; known: {names:?}"))
                })? as u16,
                _ => return Err(bad(format!("object {i}: no \"class\""))),
            };
            let pose: Vec<f32> = o
                .get("pose")
                .and_then(Value::as_array)
                .map(|a| {
                    a.iter()
                        .filter_map(|x| x.as_f64().map(|x| x as f32))
                        .collect()
                })
                .unwrap_or_default();
            let Ok(mut pose) = <[f32; 7]>::try_from(pose) else {
                return Err(bad(format!(
                    "object {i}: \"pose\" must be 7 numbers (x, y, z, qx, qy, qz, qw)"
                )));
            };
            let n = pose[3..].iter().map(|x| x * x).sum::<f32>().sqrt();
            if !n.is_finite() || (n - 1.0).abs() > 0.01 || pose.iter().any(|x| !x.is_finite()) {
                return Err(bad(format!(
                    "object {i}: the quaternion has length {n}, not 1"
                )));
            }
            for x in &mut pose[3..] {
                *x /= n;
            }
            out.push(SceneObject { class, pose });
        }
        let target = v
            .get("target")
            .and_then(Value::as_u64)
            .map(|t| t as usize)
            .ok_or_else(|| bad("no \"target\" index".into()))?;
        if target >= out.len() {
            return Err(bad(format!(
                "target {target} but only {} objects",
                out.len()
            )));
        }
        let grasp = match v.get("grasp") {
            None | Some(Value::Null) => None,
            Some(g) => {
                let g: Vec<f32> = g
                    .as_array()
                    .map(|a| {
                        a.iter()
                            .filter_map(|x| x.as_f64().map(|x| x as f32))
                            .collect()
                    })
                    .unwrap_or_default();
                Some(
                    <[f32; 3]>::try_from(g)
                        .map_err(|_| bad("\"grasp\" must be 3 numbers".into()))?,
                )
            }
        };
        Ok(Self {
            object_set: set.name().to_string(),
            objects: out,
            target,
            grasp,
            source: source.to_string(),
        })
    }

    /// The objects as the simulator takes them (visibility unknown: 1).
    pub fn pile_objects(&self) -> Vec<PileObject> {
        self.objects
            .iter()
            .map(|o| PileObject {
                class: o.class,
                position: [o.pose[0], o.pose[1], o.pose[2]],
                rotation: [o.pose[3], o.pose[4], o.pose[5], o.pose[6]],
                visibility: 1.0,
            })
            .collect()
    }
}
