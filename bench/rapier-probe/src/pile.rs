//! `sim::pile`'s generation procedure (drop eight objects one at a time into
//! a bin, each until the pile rests, re-dropping one that lands outside or
//! interpenetrating; lower the bin 1 mm at a time; remove it; settle) written
//! once over an [`Engine`], so that each rapier release builds its *own*
//! piles from the same seeds and random stream. Stepping piles settled by
//! one release with another (the settled mode of `main`) measures how far
//! they are from the other's equilibrium, not how stable the other is.
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::Class;

/// What the procedure needs of a physics engine. A body is an index into the
/// engine's own list.
pub trait Engine<'a>: Sized {
    /// A world with the ground (friction 0.5) and the bin's four walls on one
    /// kinematic body (friction 0.5), the simulator's step and contacts.
    fn new(classes: &'a [Class], variant: &str, center: [f32; 2], half: f32, wall_h: f32) -> Self;
    /// Spawns `class` awake at `pos` / `quat` (x y z w); it never sleeps
    /// unless `may_sleep` and the variant sets `sleep`.
    fn spawn(&mut self, class: usize, pos: [f32; 3], quat: [f32; 4], may_sleep: bool) -> usize;
    /// Removes the last spawned body.
    fn pop(&mut self);
    fn step(&mut self);
    fn steps(&self) -> u64;
    /// Position and rotation (x y z w) of body `b`.
    fn pose(&self, b: usize) -> ([f32; 3], [f32; 4]);
    fn set_bin_z(&mut self, z: f32);
    fn remove_bin(&mut self);
    /// Deepest penetration (m, positive) among body `b`'s contacts, or all.
    fn penetration(&self, b: Option<usize>) -> f32;
}

/// `sim::pile::PileConfig::default()`.
pub struct Config {
    pub num_objects: usize,
    pub center: [f32; 2],
    pub bin_size: f32,
    pub wall_height: f32,
    pub drop_z: f32,
    pub lower_step: f32,
    pub lower_count: usize,
    pub rest_linvel: f32,
    pub rest_angvel: f32,
    pub rest_hold_steps: usize,
    pub max_settle_steps: usize,
    pub max_lower_settle_steps: usize,
    pub max_final_settle_steps: usize,
    pub max_redrops: usize,
    pub max_penetration: f32,
    pub max_attempts: usize,
    pub release_margin: f32,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            num_objects: 8,
            center: [0.5, 0.0],
            bin_size: 0.4,
            wall_height: 0.25,
            drop_z: 0.5,
            lower_step: 0.001,
            lower_count: 250,
            rest_linvel: 0.01,
            rest_angvel: 0.1,
            rest_hold_steps: 24,
            max_settle_steps: 960,
            max_lower_settle_steps: 24,
            max_final_settle_steps: 1920,
            max_redrops: 20,
            max_penetration: 0.002,
            max_attempts: 4,
            release_margin: 0.3,
        }
    }
}

/// One pile: the objects' (class, position, rotation) at rest, the physics
/// steps of every attempt, and the attempts taken.
pub struct Pile {
    pub objects: Vec<(usize, [f32; 3], [f32; 4])>,
    pub steps: u64,
    pub attempts: usize,
}

/// `sim::pile::random_rotation` (Shoemake), as (x y z w).
fn random_rotation(rng: &mut ChaCha8Rng) -> [f32; 4] {
    let (u1, u2, u3): (f32, f32, f32) = (rng.gen(), rng.gen(), rng.gen());
    let tau = std::f32::consts::TAU;
    let a = (1.0 - u1).sqrt();
    let b = u1.sqrt();
    // nalgebra's Quaternion::new(w, i, j, k) in sim: w = b cos, i = a sin, j = a cos, k = b sin.
    let q = [
        a * (tau * u2).sin(),
        a * (tau * u2).cos(),
        b * (tau * u3).sin(),
        b * (tau * u3).cos(),
    ];
    let n = q.iter().map(|v| v * v).sum::<f32>().sqrt();
    q.map(|v| v / n)
}

/// The angle (rad) between two unit quaternions (x y z w), as nalgebra's
/// `angle_to` computes it: from the relative rotation's vector part, which
/// keeps the tiny angles the rest rule compares (`acos` of the dot product
/// cannot resolve angles below about 7e-4 rad in f32).
fn angle(a: [f32; 4], b: [f32; 4]) -> f32 {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    // conj(a) * b
    let w = aw * bw + ax * bx + ay * by + az * bz;
    let x = aw * bx - ax * bw - ay * bz + az * by;
    let y = aw * by + ax * bz - ay * bw - az * bx;
    let z = aw * bz - ax * by + ay * bx - az * bw;
    2.0 * (x * x + y * y + z * z).sqrt().atan2(w.abs())
}

fn dist(a: [f32; 3], b: [f32; 3]) -> f32 {
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

/// `sim::pile::settle`: steps until every body moved less than the rest
/// speeds over a window; at least `min`, at most `max` steps.
fn settle<'a, E: Engine<'a>>(
    e: &mut E,
    n_bodies: usize,
    cfg: &Config,
    min: usize,
    max: usize,
    window: usize,
) -> bool {
    let window = window.max(1);
    let span = window as f32 / 240.0;
    let poses = |e: &E| (0..n_bodies).map(|b| e.pose(b)).collect::<Vec<_>>();
    let mut start = poses(e);
    let mut n = 0;
    for i in 0..max {
        e.step();
        n += 1;
        if n < window {
            continue;
        }
        let rested = (0..n_bodies).all(|b| {
            let (p, q) = e.pose(b);
            dist(p, start[b].0) < cfg.rest_linvel * span
                && angle(q, start[b].1) < cfg.rest_angvel * span
        });
        if rested && i + 1 >= min {
            return true;
        }
        start = poses(e);
        n = 0;
    }
    false
}

/// `sim::pile::generate_pile` over engine `E`.
pub fn generate<'a, E: Engine<'a>>(
    classes: &'a [Class],
    variant: &str,
    seed: u64,
    cfg: &Config,
) -> Result<Pile, String> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut steps = 0;
    let mut last = String::new();
    for a in 0..cfg.max_attempts {
        match attempt::<E>(classes, variant, cfg, &mut rng, &mut steps) {
            Ok(objects) => {
                return Ok(Pile {
                    objects,
                    steps,
                    attempts: a + 1,
                })
            }
            Err(why) => last = why,
        }
    }
    Err(format!("seed {seed}: {last}"))
}

type Objects = Vec<(usize, [f32; 3], [f32; 4])>;

fn attempt<'a, E: Engine<'a>>(
    classes: &'a [Class],
    variant: &str,
    cfg: &Config,
    rng: &mut ChaCha8Rng,
    steps: &mut u64,
) -> Result<Objects, String> {
    let [cx, cy] = cfg.center;
    let half = cfg.bin_size / 2.0;
    let mut e = E::new(classes, variant, cfg.center, half, cfg.wall_height);
    let mut kinds = Vec::new();
    for k in 0..cfg.num_objects {
        let class = rng.gen_range(0..classes.len());
        let mut placed = false;
        for _ in 0..=cfg.max_redrops {
            let x = cx + rng.gen_range(-half..half);
            let y = cy + rng.gen_range(-half..half);
            let rot = random_rotation(rng);
            let b = e.spawn(class, [x, y, cfg.drop_z], rot, true);
            settle(
                &mut e,
                k + 1,
                cfg,
                30,
                cfg.max_settle_steps,
                cfg.rest_hold_steps,
            );
            let (p, _) = e.pose(b);
            let inside = (p[0] - cx).abs() < half && (p[1] - cy).abs() < half && p[2] < cfg.drop_z;
            if inside && e.penetration(Some(b)) <= cfg.max_penetration {
                placed = true;
                break;
            }
            e.pop();
        }
        if !placed {
            *steps += e.steps();
            return Err(format!("object {k} could not be placed"));
        }
        kinds.push(class);
    }
    let dropped = e.steps();
    for i in 1..=cfg.lower_count {
        e.set_bin_z(-(i as f32) * cfg.lower_step);
        settle(&mut e, kinds.len(), cfg, 1, cfg.max_lower_settle_steps, 1);
    }
    let lowered = e.steps();
    e.remove_bin();
    let rested = settle(
        &mut e,
        kinds.len(),
        cfg,
        1,
        cfg.max_final_settle_steps,
        cfg.rest_hold_steps,
    );
    *steps += e.steps();
    if std::env::var_os("PROBE_DUMP").is_some() {
        eprintln!(
            "steps: drops {dropped}, lowering {}, final {}",
            lowered - dropped,
            e.steps() - lowered
        );
    }
    let limit = half + cfg.release_margin;
    for b in 0..kinds.len() {
        let (p, _) = e.pose(b);
        if (p[0] - cx).abs() >= limit || (p[1] - cy).abs() >= limit {
            return Err(format!("object {b} ended far outside the bin's footprint"));
        }
    }
    let depth = e.penetration(None);
    if !rested || depth > cfg.max_penetration {
        return Err(format!(
            "final pile not at rest or interpenetrating ({:.1} mm)",
            depth * 1e3
        ));
    }
    Ok(kinds
        .iter()
        .enumerate()
        .map(|(b, c)| {
            let (p, q) = e.pose(b);
            (*c, p, q)
        })
        .collect())
}

/// Respawns `pile` on the ground alone (no bin), every body awake, and steps
/// it one second with engine `E`: returns the largest drift (m) and the
/// deepest penetration (m) after the first step.
pub fn rest<'a, E: Engine<'a>>(classes: &'a [Class], variant: &str, pile: &Pile) -> (f32, f32) {
    let cfg = Config::default();
    let mut e = E::new(
        classes,
        variant,
        cfg.center,
        cfg.bin_size / 2.0,
        cfg.wall_height,
    );
    e.remove_bin();
    for (c, p, q) in &pile.objects {
        e.spawn(*c, *p, *q, false);
    }
    e.step();
    let depth = e.penetration(None);
    for _ in 1..240 {
        e.step();
    }
    let drift = pile
        .objects
        .iter()
        .enumerate()
        .map(|(b, (_, p, _))| dist(e.pose(b).0, *p))
        .fold(0.0, f32::max);
    (drift, depth)
}
