//! Writes an object set's classes as loaded (name, mass, friction, centre of
//! mass, each convex part's vertices; the built-in set's boxes and cylinders
//! as `prims` with their poses) as JSON, for the rapier-upgrade probe
//! (`bench/rapier-probe`).
//! `cargo run -p sim --example dump_classes -- OBJECTS FILE` (OBJECTS as for `--objects`)
use rapier3d::prelude::{Isometry, SharedShape};
use serde_json::{json, Value};
use sim::objects::ObjectSetSpec;

/// Appends `s`'s convex parts (mesh sets: at the class frame) to `hulls`
/// and its boxes and cylinders (at `pose`) to `prims`.
fn parts(s: &SharedShape, pose: &Isometry<f32>, hulls: &mut Vec<Value>, prims: &mut Vec<Value>) {
    let (t, q) = (pose.translation.vector, pose.rotation.quaternion());
    let pose7 = [t.x, t.y, t.z, q.i, q.j, q.k, q.w];
    if let Some(c) = s.as_compound() {
        for (p, part) in c.shapes() {
            parts(part, &(pose * p), hulls, prims);
        }
    } else if let Some(b) = s.as_cuboid() {
        prims.push(json!({"cuboid": b.half_extents.as_slice(), "pose": pose7}));
    } else if let Some(c) = s.as_cylinder() {
        prims.push(json!({"cylinder": [c.half_height, c.radius], "pose": pose7}));
    } else {
        assert_eq!(
            *pose,
            Isometry::identity(),
            "convex parts at the class frame"
        );
        let poly = sim::objects::hull::FastHull::polyhedron_of(&**s).expect("a convex part");
        let points: Vec<_> = poly.points().iter().map(|q| [q.x, q.y, q.z]).collect();
        hulls.push(json!(points));
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let set = ObjectSetSpec::parse(&args[1]).and_then(|s| s.load());
    let set = set.expect("the object set (first argument)");
    let classes: Vec<serde_json::Value> = set
        .classes()
        .iter()
        .map(|c| {
            let (mut hulls, mut prims) = (Vec::new(), Vec::new());
            parts(&c.shape, &Isometry::identity(), &mut hulls, &mut prims);
            json!({
                "name": c.name,
                "mass": c.mass,
                "friction": c.friction,
                "com": c.mass_properties.local_com.coords.as_slice(),
                "parts": hulls,
                "prims": prims,
            })
        })
        .collect();
    std::fs::write(&args[2], serde_json::to_string(&classes).expect("json")).expect("write");
    println!("wrote {} classes to {}", classes.len(), args[2]);
}
