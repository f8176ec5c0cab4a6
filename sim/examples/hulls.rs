//! What loading does to each class of a mesh directory: convex parts and
//! vertices of the OBJ groups against the loaded (simplified and merged)
//! shape, with the change in volume and outer size.
//! `cargo run -p sim --example hulls -- [DIR[:A,B,...]] [--dump FILE]`
//! (default ../shared/ycb, the seven classes). `--dump` also writes the loaded
//! classes as JSON (name, mass, friction, centre of mass, parts' vertices)
//! for the rapier-upgrade probe (bench/rapier-probe).
use rapier3d::parry::bounding_volume::{Aabb, BoundingVolume};
use rapier3d::prelude::{Point, SharedShape};
use sim::objects::meshes::{hull_volume, load_urdf_class, read_urdf, SHARED_YCB7};

fn vertices(s: &SharedShape) -> Vec<Vec<Point<f32>>> {
    match s.as_compound() {
        Some(c) => c.shapes().iter().flat_map(|(_, p)| vertices(p)).collect(),
        None => vec![s
            .as_convex_polyhedron()
            .map(|p| p.points().to_vec())
            .unwrap_or_default()],
    }
}

fn main() {
    let arg = std::env::args()
        .nth(1)
        .filter(|a| a != "--dump")
        .unwrap_or_else(|| "../shared/ycb".into());
    let (dir, names) = arg.split_once(':').unwrap_or((&arg, ""));
    let names: Vec<String> = if names.is_empty() {
        SHARED_YCB7.iter().map(|s| s.to_string()).collect()
    } else {
        names.split(',').map(str::to_string).collect()
    };
    let args: Vec<String> = std::env::args().collect();
    let dump = args
        .iter()
        .position(|a| a == "--dump")
        .map(|i| args.get(i + 1).expect("--dump FILE").clone());
    let mut classes = Vec::new();
    println!("| class | convex parts (OBJ -> loaded) | vertices (hulls of OBJ groups -> loaded) | volume | outer size, largest change (mm) | load (ms) |");
    println!("|---|---|---|---|---|---|");
    for n in names {
        let urdf = std::path::Path::new(dir).join(&n).join("model.urdf");
        let raw: Vec<Vec<Point<f32>>> = read_urdf(&urdf)
            .expect("urdf")
            .parts
            .iter()
            .flat_map(|(_, _, pts)| vertices(&SharedShape::convex_hull(pts).expect("hull")))
            .collect();
        let t = std::time::Instant::now();
        let class = load_urdf_class(&urdf, &n).expect("load");
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let loaded = vertices(&class.shape);
        classes.push(serde_json::json!({
            "name": n,
            "mass": class.mass,
            "friction": class.friction,
            "com": class.mass_properties.local_com.coords.as_slice(),
            "parts": loaded.iter().map(|p| p.iter().map(|q| [q.x, q.y, q.z]).collect::<Vec<_>>()).collect::<Vec<_>>(),
        }));
        let count = |p: &[Vec<Point<f32>>]| p.iter().map(Vec::len).sum::<usize>();
        let volume = |p: &[Vec<Point<f32>>]| p.iter().map(|p| hull_volume(p)).sum::<f32>();
        let aabb = |p: &[Vec<Point<f32>>]| {
            let mut a = Aabb::from_points(&p[0]);
            for q in &p[1..] {
                a.merge(&Aabb::from_points(q));
            }
            a
        };
        let (a, b) = (aabb(&raw), aabb(&loaded));
        let size = (a.mins - b.mins)
            .abs()
            .max()
            .max((a.maxs - b.maxs).abs().max())
            * 1e3;
        println!(
            "| {n} | {} -> {} | {} -> {} | {:+.2} % | {size:.2} | {ms:.0} |",
            raw.len(),
            loaded.len(),
            count(&raw),
            count(&loaded),
            (volume(&loaded) / volume(&raw) - 1.0) * 100.0
        );
    }
    if let Some(path) = dump {
        std::fs::write(&path, serde_json::to_string(&classes).expect("json")).expect("write");
        println!("wrote {path}");
    }
}
