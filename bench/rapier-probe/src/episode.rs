//! The Heuristic's end motion replayed through the same piles on either
//! release: `sim`'s `episode_trace` example records, per episode, the pile as
//! it stands once the grasp is attached, the arm's bodies and the kinematic
//! links' poses before every physics step; each release then builds that
//! scene (objects with `sim`'s settings, asleep where they were, the suction
//! as a fixed joint) and steps it with the links driven along the recorded
//! poses. Timed: the physics steps alone. Measured as `sim` does: the
//! non-target objects' summed path length and peak speeds.
//!
//! The piles were settled by 0.22, so on 0.36 their resting objects start a
//! little off its equilibrium (the settled mode's drift); the translation
//! columns show how much that adds.
use std::time::Instant;

use serde::Deserialize;

use crate::engines;
use crate::pile::Engine;
use crate::Class;

/// A position (x y z) and rotation quaternion (x y z w).
pub type Pose7 = [f32; 7];

#[derive(Deserialize)]
pub struct Object {
    pub class: usize,
    pub pose: Pose7,
    pub sleeping: bool,
    pub linvel: [f32; 3],
    pub angvel: [f32; 3],
}

/// A ball (`ball`: its radius) or a capsule (`capsule`: its segment, and
/// `radius`), at `local` in its body's frame.
#[derive(Deserialize)]
pub struct ArmCollider {
    pub ball: Option<f32>,
    pub capsule: Option<[[f32; 3]; 2]>,
    pub radius: Option<f32>,
    pub local: Pose7,
    pub friction: f32,
}

#[derive(Deserialize)]
pub struct ArmBody {
    pub kinematic: bool,
    pub pose: Pose7,
    pub colliders: Vec<ArmCollider>,
}

/// The suction joint: from kinematic link `link` (`frame1`) to the target
/// (`frame2`).
#[derive(Deserialize)]
pub struct Suction {
    pub link: usize,
    pub frame1: Pose7,
    pub frame2: Pose7,
}

#[derive(Deserialize)]
pub struct SimResult {
    pub translation: f32,
    pub velocity: f32,
    pub target_out: bool,
    pub secs: f64,
}

#[derive(Deserialize)]
pub struct Episode {
    pub seed: u64,
    pub objects: Vec<Object>,
    pub target: usize,
    pub arm: Vec<ArmBody>,
    pub suction: Suction,
    /// Per physics step, every kinematic link's pose for the end of it.
    pub steps: Vec<Vec<Pose7>>,
    pub sim: SimResult,
}

/// Inserts arm body `b` (fixed or kinematic) with its balls and capsules
/// and returns its handle: the same code for both releases, whose point type
/// (`$point`), body pose setter and pose conversion (`$pose_of`, from
/// [`Pose7`]) differ, as for [`crate::insert_body`].
#[macro_export]
macro_rules! insert_arm_body {
    ($bodies:expr, $colliders:expr, $b:expr, $point:ty, $set_pose:ident, $pose_of:expr) => {{
        let body = if $b.kinematic {
            RigidBodyBuilder::kinematic_position_based()
        } else {
            RigidBodyBuilder::fixed()
        };
        let h = $bodies.insert(body.$set_pose($pose_of(&$b.pose)));
        for c in &$b.colliders {
            let co = match (c.ball, c.capsule) {
                (Some(r), _) => ColliderBuilder::ball(r),
                (None, Some([a, e])) => ColliderBuilder::capsule_from_endpoints(
                    <$point>::new(a[0], a[1], a[2]),
                    <$point>::new(e[0], e[1], e[2]),
                    c.radius.expect("a capsule's radius"),
                ),
                _ => panic!("an arm collider that is neither a ball nor a capsule"),
            };
            let co = co
                .position($pose_of(&c.local))
                .density(0.0)
                .friction(c.friction);
            $colliders.insert_with_parent(co, h, &mut $bodies);
        }
        h
    }};
}

/// What the replay needs beyond pile generation.
pub trait Replay<'a>: Engine<'a> {
    /// Spawns object `o` as `sim` puts a settled pile back (may sleep with
    /// the release's own thresholds), asleep if it was, with its velocities.
    fn spawn_state(&mut self, o: &Object) -> usize;
    /// Adds an arm body (fixed or kinematic) with its colliders.
    fn add_arm(&mut self, b: &ArmBody);
    /// The suction: a fixed joint from kinematic link `link` (in the order
    /// they were added) to object `target`, no contacts between the two; the
    /// target never sleeps.
    fn attach(&mut self, target: usize, s: &Suction);
    /// Sets kinematic link `link`'s pose for the end of the next step.
    fn drive(&mut self, link: usize, pose: &Pose7);
    /// Linear speed of object `b` (m/s).
    fn speed(&self, b: usize) -> f32;
}

#[derive(Default)]
struct Tally {
    secs: f64,
    steps: u64,
    translation: f64,
    velocity: f64,
    lifted: f64,
}

fn replay<'a, E: Replay<'a>>(classes: &'a [Class], variant: &str, ep: &Episode, t: &mut Tally) {
    let mut e = E::new(classes, variant, [0.5, 0.0], 0.2, 0.25);
    e.remove_bin();
    for o in &ep.objects {
        e.spawn_state(o);
    }
    for b in &ep.arm {
        e.add_arm(b);
    }
    e.attach(ep.target, &ep.suction);
    let n = ep.objects.len();
    let mut prev: Vec<[f32; 3]> = (0..n).map(|b| e.pose(b).0).collect();
    let z0 = prev[ep.target][2];
    let mut path = vec![0.0f32; n];
    let mut peak = vec![0.0f32; n];
    for poses in &ep.steps {
        for (i, p) in poses.iter().enumerate() {
            e.drive(i, p);
        }
        let start = Instant::now();
        e.step();
        t.secs += start.elapsed().as_secs_f64();
        for b in 0..n {
            let p = e.pose(b).0;
            let d = (0..3).map(|k| (p[k] - prev[b][k]).powi(2)).sum::<f32>();
            path[b] += d.sqrt();
            prev[b] = p;
            peak[b] = peak[b].max(e.speed(b));
        }
    }
    t.steps += ep.steps.len() as u64;
    let others = (0..n).filter(|b| *b != ep.target);
    t.translation += others.clone().map(|b| path[b]).sum::<f32>() as f64;
    t.velocity += others.map(|b| peak[b]).sum::<f32>() as f64;
    t.lifted += (prev[ep.target][2] - z0) as f64;
}

/// `episodes TRACE.json VARIANT...`: every variant replays each episode in
/// turn (episode by episode, so that a slow spell falls on all), then one
/// report line each, after `sim`'s own numbers for the same episodes.
pub fn compare(classes: &[Class], args: &[String]) {
    let episodes: Vec<Episode> =
        serde_json::from_slice(&std::fs::read(&args[0]).expect("the trace")).expect("json");
    let variants = &args[1..];
    let mut tallies: Vec<Tally> = variants.iter().map(|_| Tally::default()).collect();
    for ep in &episodes {
        for (v, t) in variants.iter().zip(&mut tallies) {
            if v.starts_with("0.22") {
                replay::<engines::E22>(classes, v, ep, t);
            } else if v.starts_with("0.36") {
                replay::<engines::E36>(classes, v, ep, t);
            } else {
                panic!("variant {v}: neither 0.22 nor 0.36");
            }
        }
    }
    let n = episodes.len().max(1) as f64;
    let steps: usize = episodes.iter().map(|e| e.steps.len()).sum();
    println!(
        "{} episodes (piles {}..={}), {:.0} physics steps each",
        episodes.len(),
        episodes.first().map_or(0, |e| e.seed),
        episodes.last().map_or(0, |e| e.seed),
        steps as f64 / n
    );
    println!("| variant | physics ms an episode | steps/s | translation (m) | velocity (m/s) | target raised (m) |");
    println!("|---|---|---|---|---|---|");
    let sim_secs: f64 = episodes.iter().map(|e| e.sim.secs).sum();
    println!(
        "| `sim` (0.22, its whole end motion) | {:.1} | {:.0} | {:.3} | {:.3} | extracted {} of {} |",
        sim_secs / n * 1e3,
        steps as f64 / sim_secs,
        episodes.iter().map(|e| e.sim.translation as f64).sum::<f64>() / n,
        episodes.iter().map(|e| e.sim.velocity as f64).sum::<f64>() / n,
        episodes.iter().filter(|e| e.sim.target_out).count(),
        episodes.len()
    );
    for (v, t) in variants.iter().zip(&tallies) {
        println!(
            "| {v} | {:.1} | {:.0} | {:.3} | {:.3} | {:.3} |",
            t.secs / n * 1e3,
            t.steps as f64 / t.secs,
            t.translation / n,
            t.velocity / n,
            t.lifted / n
        );
    }
}
