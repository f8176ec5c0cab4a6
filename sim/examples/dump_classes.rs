//! Writes an object set's classes as loaded (name, mass, friction, centre of
//! mass, each convex part's vertices) as JSON, for the rapier-upgrade probe
//! (`bench/rapier-probe`).
//! `cargo run -p sim --example dump_classes -- OBJECTS FILE` (OBJECTS as for `--objects`)
use rapier3d::prelude::SharedShape;
use sim::objects::ObjectSetSpec;

fn parts(s: &SharedShape) -> Vec<Vec<[f32; 3]>> {
    match s.as_compound() {
        Some(c) => c.shapes().iter().flat_map(|(_, p)| parts(p)).collect(),
        None => vec![sim::objects::hull::FastHull::polyhedron_of(&**s)
            .expect("convex parts (a mesh set)")
            .points()
            .iter()
            .map(|q| [q.x, q.y, q.z])
            .collect()],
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
            serde_json::json!({
                "name": c.name,
                "mass": c.mass,
                "friction": c.friction,
                "com": c.mass_properties.local_com.coords.as_slice(),
                "parts": parts(&c.shape),
            })
        })
        .collect();
    std::fs::write(&args[2], serde_json::to_string(&classes).expect("json")).expect("write");
    println!("wrote {} classes to {}", classes.len(), args[2]);
}
