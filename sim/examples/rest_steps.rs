//! Steps settled piles (pile files of a directory, any object-set
//! fingerprint) for one second each with every body awake: a fixed workload
//! for comparing simplification and solver settings on the same poses, e.g.
//! under `valgrind --tool=cachegrind` where wall times are too noisy.
//! Prints the piles' drift and penetration after that second (stability).
//! `cargo run -p sim --example rest_steps -- OBJECTS PILE_DIR [COUNT]`
use sim::objects::ObjectSetSpec;
use sim::pile::{largest_drift, spawn_pile, Pile, Spawn};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let set = ObjectSetSpec::parse(&args[1]).and_then(|s| s.load());
    let set = set.expect("the object set (first argument)");
    let count: usize = args
        .get(3)
        .map_or(usize::MAX, |c| c.parse().expect("count"));
    let mut files: Vec<_> = std::fs::read_dir(&args[2])
        .expect("pile dir")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "bin"))
        .collect();
    files.sort();
    let t = std::time::Instant::now();
    let (mut drift, mut depth, mut n) = (Vec::new(), Vec::new(), 0usize);
    for path in files.iter().take(count) {
        let pile = Pile::decode(&std::fs::read(path).expect("read"), path).expect("decode");
        let (mut world, handles) = spawn_pile(&set, &pile.objects, Spawn::NeverSleep);
        let bodies: Vec<_> = handles.iter().map(|h| h.0).collect();
        for _ in 0..240 {
            world.step();
        }
        let d = largest_drift(&world, &bodies, &pile.objects);
        if d > 0.01 && std::env::var_os("REST_STEPS_VERBOSE").is_some() {
            let (k, _) = bodies
                .iter()
                .zip(&pile.objects)
                .map(|(b, o)| {
                    (
                        o.class,
                        (world.bodies[*b].translation() - o.isometry().translation.vector).norm(),
                    )
                })
                .max_by(|a, b| a.1.total_cmp(&b.1))
                .expect("objects");
            println!(
                "{}: {:.1} mm, {}",
                path.display(),
                d * 1e3,
                set.classes()[k as usize].name
            );
        }
        drift.push(d * 1e3);
        depth.push(world.max_penetration() * 1e3);
        n += 1;
    }
    let stats = |v: &mut Vec<f32>| {
        v.sort_by(f32::total_cmp);
        let mean = v.iter().sum::<f32>() / v.len().max(1) as f32;
        (
            mean,
            v.get(v.len() / 2).copied().unwrap_or(0.0),
            v.last().copied().unwrap_or(0.0),
        )
    };
    let over = drift.iter().filter(|d| **d > 10.0).count();
    let (dm, dmed, dmax) = stats(&mut drift);
    let (pm, pmed, pmax) = stats(&mut depth);
    println!(
        "{n} piles, 1 s awake: largest drift per pile mean {dm:.2} / median {dmed:.2} / max {dmax:.2} mm, {over} over 10 mm; \
         deepest penetration mean {pm:.2} / median {pmed:.2} / max {pmax:.2} mm; {:.3} s",
        t.elapsed().as_secs_f64()
    );
}
