//! Records Heuristic episodes from cached piles as JSON for the
//! rapier-upgrade probe (`bench/rapier-probe`'s `episodes` mode), which
//! replays the arm's motion through the same pile on each rapier release.
//! Per episode: the pile seed, every object's class (as `dump_classes`
//! numbers them), pose, velocity and sleep once the grasp is attached (pile
//! order), the target, the arm's bodies with their colliders (balls and
//! capsules) and poses, the suction joint's frames, the kinematic links' poses before
//! every physics step of the Heuristic's end motion (five 5 cm raises, then
//! home), and what `sim` measured over that motion (translation, velocity,
//! extraction, physics steps, wall time).
//! `cargo run -p sim --example episode_trace -- OBJECTS PILE_DIR FIRST COUNT FILE`
use std::sync::{Arc, Mutex};
use std::time::Instant;

use rapier3d::prelude::*;
use serde_json::json;
use sim::pile::{PileCache, PileConfig};
use sim::{EnvConfig, Environment, Finish, PickingEnv, PileSource};

fn pose(p: &Isometry<f32>) -> [f32; 7] {
    let (t, q) = (p.translation.vector, p.rotation.quaternion());
    [t.x, t.y, t.z, q.i, q.j, q.k, q.w]
}

fn point(p: &Point<f32>) -> [f32; 3] {
    [p.x, p.y, p.z]
}

/// A collider of the arm: a ball or a capsule in its body's frame.
fn collider(co: &Collider) -> serde_json::Value {
    let local = co
        .position_wrt_parent()
        .map_or([0., 0., 0., 0., 0., 0., 1.], pose);
    let s = co.shape();
    if let Some(b) = s.as_ball() {
        json!({"ball": b.radius, "local": local, "friction": co.friction()})
    } else if let Some(c) = s.as_capsule() {
        json!({"capsule": [point(&c.segment.a), point(&c.segment.b)], "radius": c.radius,
               "local": local, "friction": co.friction()})
    } else {
        panic!("an arm collider that is neither a ball nor a capsule")
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 6 {
        eprintln!("usage: episode_trace OBJECTS PILE_DIR FIRST COUNT FILE");
        std::process::exit(2);
    }
    let set = sim::objects::ObjectSetSpec::parse(&args[1])
        .and_then(|s| s.load())
        .expect("the object set (first argument)");
    let cache = PileCache::new(&args[2], set, PileConfig::default()).expect("the pile cache");
    let first: u64 = args[3].parse().expect("FIRST");
    let count: u64 = args[4].parse().expect("COUNT");
    let mut env = PickingEnv::new(PileSource::Cache(cache.clone()), EnvConfig::default())
        .expect("the environment");
    let mut episodes = Vec::new();
    for seed in first..first + count {
        let pile = cache.get_or_generate(seed).expect("the pile");
        if let Err(e) = env.reset(seed) {
            eprintln!("pile {seed}: no episode ({e})");
            continue;
        }
        let (poses, target) = env.object_poses().expect("an episode");
        let world = env.world_mut().expect("an episode");
        // Dynamic bodies are the pile's objects, inserted in pile order.
        let state: Vec<_> = world
            .bodies
            .iter()
            .filter(|(_, b)| b.is_dynamic())
            .map(|(_, b)| {
                let (v, w) = (b.linvel(), b.angvel());
                (
                    b.is_sleeping(),
                    [v.x, v.y, v.z],
                    [w.x, w.y, w.z],
                    *b.position(),
                )
            })
            .collect();
        assert_eq!(state.len(), poses.len(), "every dynamic body is an object");
        assert!(
            state.iter().zip(&poses).all(|(s, p)| s.3 == *p),
            "in pile order"
        );
        let mut arm = Vec::new();
        let mut links = Vec::new();
        for (h, b) in world.bodies.iter() {
            let halfspace = b
                .colliders()
                .iter()
                .any(|c| world.colliders[*c].shape().as_halfspace().is_some());
            if b.is_dynamic() || halfspace {
                continue;
            }
            let colliders: Vec<_> = b
                .colliders()
                .iter()
                .map(|c| collider(&world.colliders[*c]))
                .collect();
            if b.is_kinematic() {
                links.push(h);
            }
            arm.push(
                json!({"kinematic": b.is_kinematic(), "pose": pose(b.position()),
                            "colliders": colliders}),
            );
        }
        let joints: Vec<_> = world.impulse_joints.iter().collect();
        assert_eq!(joints.len(), 1, "the suction is the only joint");
        let j = joints[0].1;
        let link = links
            .iter()
            .position(|h| *h == j.body1)
            .expect("the suction is on a link");
        let suction = json!({"link": link, "frame1": pose(&j.data.local_frame1),
                             "frame2": pose(&j.data.local_frame2)});
        let trace = Arc::new(Mutex::new(Vec::<Vec<[f32; 7]>>::new()));
        let sink = trace.clone();
        world.observer = Some(Box::new(move |w| {
            let next = links.iter().map(|h| pose(w.bodies[*h].next_position()));
            sink.lock().expect("the trace").push(next.collect());
        }));
        let t = Instant::now();
        let info = env
            .finish(Finish::StraightUpThenHome)
            .expect("the Heuristic's end motion");
        let secs = t.elapsed().as_secs_f64();
        let steps = trace.lock().expect("the trace").clone();
        let objects: Vec<_> = pile
            .objects
            .iter()
            .zip(&state)
            .map(|(o, (sleeping, v, w, p))| {
                json!({"class": o.class, "pose": pose(p), "sleeping": sleeping,
                       "linvel": v, "angvel": w})
            })
            .collect();
        eprintln!(
            "pile {seed}: {} steps, {:.1} ms, translation {:.3} m",
            steps.len(),
            secs * 1e3,
            info.translation
        );
        episodes.push(json!({
            "seed": seed, "objects": objects, "target": target, "arm": arm,
            "suction": suction, "steps": steps,
            "sim": {"translation": info.translation, "velocity": info.velocity,
                    "target_out": info.target_out, "secs": secs},
        }));
    }
    std::fs::write(&args[5], serde_json::to_string(&episodes).expect("json")).expect("write");
    println!("wrote {} episodes to {}", episodes.len(), args[5]);
}
