//! The two rapier releases behind [`crate::pile::Engine`], with their
//! settings chosen by a variant string, and the pile-by-pile comparison.
//!
//! Variant keys (both releases unless said): `freq` contact natural
//! frequency (Hz, default 90 as in `sim`), `damp` its damping ratio (0.22's
//! default 5, 0.36's 10), `iters` solver iterations (3), `stab` internal
//! stabilization iterations (0.22: 2, 0.36: 1), `slop` allowed linear error
//! (0.22: 0.001, 0.36: 0.005), `corr` max corrective velocity (10 / 3),
//! `pred` prediction distance (0.002 / 0.02); 0.36 only: `sfreq`, `sdamp`
//! the softness of contacts with a fixed or kinematic body (rapier's
//! defaults 60 Hz and 10), `recycle` and
//! `cluster` (0/1, contact recycling and clustering, both on by default),
//! `rdist` (the pose change below which a pair's contacts are recycled, m,
//! default 0.05),
//! `coulomb` (1: one friction constraint per contact point instead of the
//! simplified per-manifold model), `bias` (1: friction also in the biased
//! pass, as 0.22 does); both: `sleep` (m/s: bodies may sleep while piles
//! are generated, below this speed and ten times it in rad/s for 0.1 s,
//! as in BENCHMARKS.md "Sleeping bodies during pile generation"; never in
//! the one-second rest test).
use std::collections::HashMap;
use std::time::Instant;

use crate::episode::{ArmBody, Object, Pose7, Replay, Suction};
use crate::pile::{self, Engine};
use crate::Class;

fn parse(variant: &str) -> HashMap<String, f32> {
    variant
        .split_once(':')
        .map(|(_, s)| s)
        .unwrap_or("")
        .split(',')
        .filter(|s| !s.is_empty())
        .map(|kv| {
            let (k, v) = kv
                .split_once('=')
                .unwrap_or_else(|| panic!("setting {kv}: not key=value"));
            (
                k.to_string(),
                v.parse()
                    .unwrap_or_else(|_| panic!("setting {kv}: not a number")),
            )
        })
        .collect()
}

pub struct E22<'a> {
    bodies: r22::prelude::RigidBodySet,
    colliders: r22::prelude::ColliderSet,
    islands: r22::prelude::IslandManager,
    bp: r22::prelude::DefaultBroadPhase,
    np: r22::prelude::NarrowPhase,
    ij: r22::prelude::ImpulseJointSet,
    mj: r22::prelude::MultibodyJointSet,
    ccd: r22::prelude::CCDSolver,
    pipe: r22::prelude::PhysicsPipeline,
    params: r22::prelude::IntegrationParameters,
    bin: Option<r22::prelude::RigidBodyHandle>,
    center: [f32; 2],
    handles: Vec<(r22::prelude::RigidBodyHandle, r22::prelude::ColliderHandle)>,
    /// The arm's kinematic links ([`Replay`]), in the order added.
    arm: Vec<r22::prelude::RigidBodyHandle>,
    classes: &'a [Class],
    /// Sleep thresholds while piles are generated (`sleep`), if any.
    sleep: Option<f32>,
    steps: u64,
}

impl<'a> Engine<'a> for E22<'a> {
    fn new(classes: &'a [Class], variant: &str, center: [f32; 2], half: f32, wall_h: f32) -> Self {
        use r22::prelude::*;
        let s = parse(variant);
        let g = |k: &str, d: f32| s.get(k).copied().unwrap_or(d);
        let params = IntegrationParameters {
            dt: 1.0 / 240.0,
            contact_natural_frequency: g("freq", 90.0),
            contact_damping_ratio: g("damp", 5.0),
            num_solver_iterations: std::num::NonZeroUsize::new(g("iters", 3.0) as usize).unwrap(),
            num_internal_stabilization_iterations: g("stab", 2.0) as usize,
            normalized_allowed_linear_error: g("slop", 0.001),
            normalized_max_corrective_velocity: g("corr", 10.0),
            normalized_prediction_distance: g("pred", 0.002),
            ..IntegrationParameters::default()
        };
        for k in s.keys() {
            assert!(
                ["freq", "damp", "iters", "stab", "slop", "corr", "pred", "sleep"]
                    .contains(&k.as_str()),
                "0.22 has no setting {k}"
            );
        }
        let mut bodies = RigidBodySet::new();
        let mut colliders = ColliderSet::new();
        let ground = bodies.insert(RigidBodyBuilder::fixed());
        colliders.insert_with_parent(
            ColliderBuilder::halfspace(Vector::z_axis()).friction(0.5),
            ground,
            &mut bodies,
        );
        let bin = bodies.insert(
            RigidBodyBuilder::kinematic_position_based()
                .translation(vector![center[0], center[1], 0.0]),
        );
        let (t, hz) = (0.01, wall_h / 2.0);
        for (x, y, hx, hy) in walls(half, t) {
            colliders.insert_with_parent(
                ColliderBuilder::cuboid(hx, hy, hz)
                    .translation(vector![x, y, hz])
                    .friction(0.5),
                bin,
                &mut bodies,
            );
        }
        Self {
            bodies,
            colliders,
            islands: IslandManager::new(),
            bp: DefaultBroadPhase::new(),
            np: NarrowPhase::new(),
            ij: ImpulseJointSet::new(),
            mj: MultibodyJointSet::new(),
            ccd: CCDSolver::new(),
            pipe: PhysicsPipeline::new(),
            params,
            bin: Some(bin),
            center,
            handles: Vec::new(),
            arm: Vec::new(),
            classes,
            sleep: s.get("sleep").copied(),
            steps: 0,
        }
    }

    fn spawn(&mut self, class: usize, pos: [f32; 3], quat: [f32; 4], may_sleep: bool) -> usize {
        use r22::prelude::*;
        let c = &self.classes[class];
        let q = r22::na::UnitQuaternion::new_normalize(r22::na::Quaternion::new(
            quat[3], quat[0], quat[1], quat[2],
        ));
        let pose = Isometry::from_parts(Translation::new(pos[0], pos[1], pos[2]), q);
        let b = crate::insert_body!(
            self.bodies,
            self.colliders,
            c,
            pose,
            Point<f32>,
            Isometry::identity(),
            position,
            iso22
        );
        if let (true, Some(v)) = (may_sleep, self.sleep) {
            let a = self.bodies[b].activation_mut();
            a.normalized_linear_threshold = v;
            a.angular_threshold = 10.0 * v;
            a.time_until_sleep = 0.1;
        }
        let co = self.bodies[b].colliders()[0];
        self.handles.push((b, co));
        self.handles.len() - 1
    }

    fn pop(&mut self) {
        let (b, _) = self.handles.pop().expect("a body");
        self.bodies.remove(
            b,
            &mut self.islands,
            &mut self.colliders,
            &mut self.ij,
            &mut self.mj,
            true,
        );
    }

    fn step(&mut self) {
        self.pipe.step(
            &r22::na::Vector3::new(0.0, 0.0, -9.81),
            &self.params,
            &mut self.islands,
            &mut self.bp,
            &mut self.np,
            &mut self.bodies,
            &mut self.colliders,
            &mut self.ij,
            &mut self.mj,
            &mut self.ccd,
            None,
            &(),
            &(),
        );
        self.steps += 1;
    }

    fn steps(&self) -> u64 {
        self.steps
    }

    fn pose(&self, b: usize) -> ([f32; 3], [f32; 4]) {
        let p = self.bodies[self.handles[b].0].position();
        let q = p.rotation.quaternion();
        (
            [p.translation.x, p.translation.y, p.translation.z],
            [q.i, q.j, q.k, q.w],
        )
    }

    fn set_bin_z(&mut self, z: f32) {
        let bin = self.bin.expect("the bin");
        self.bodies[bin].set_next_kinematic_translation(r22::na::Vector3::new(
            self.center[0],
            self.center[1],
            z,
        ));
    }

    fn remove_bin(&mut self) {
        let bin = self.bin.take().expect("the bin");
        self.bodies.remove(
            bin,
            &mut self.islands,
            &mut self.colliders,
            &mut self.ij,
            &mut self.mj,
            true,
        );
    }

    fn penetration(&self, b: Option<usize>) -> f32 {
        let depth = |p: &r22::prelude::ContactPair| {
            p.manifolds
                .iter()
                .flat_map(|m| m.points.iter())
                .fold(0.0f32, |w, c| w.max(-c.dist))
        };
        match b {
            Some(b) => self
                .np
                .contact_pairs_with(self.handles[b].1)
                .map(depth)
                .fold(0.0, f32::max),
            None => self.np.contact_pairs().map(depth).fold(0.0, f32::max),
        }
    }
}

/// A pose as 0.22 takes it; the quaternion is used as given (it comes
/// from `sim`, unit already: normalizing again would move its last bits).
pub fn iso22(p: &Pose7) -> r22::prelude::Isometry<f32> {
    let q =
        r22::na::UnitQuaternion::new_unchecked(r22::na::Quaternion::new(p[6], p[3], p[4], p[5]));
    r22::prelude::Isometry::from_parts(r22::na::Translation3::new(p[0], p[1], p[2]), q)
}

impl<'a> Replay<'a> for E22<'a> {
    fn spawn_state(&mut self, o: &Object) -> usize {
        use r22::prelude::*;
        let p = &o.pose;
        let b = self.spawn(o.class, [p[0], p[1], p[2]], [p[3], p[4], p[5], p[6]], false);
        let rb = &mut self.bodies[self.handles[b].0];
        rb.set_position(iso22(p), false);
        *rb.activation_mut() = RigidBodyActivation::active();
        rb.set_linvel(vector![o.linvel[0], o.linvel[1], o.linvel[2]], false);
        rb.set_angvel(vector![o.angvel[0], o.angvel[1], o.angvel[2]], false);
        if o.sleeping {
            rb.sleep();
        }
        b
    }

    fn add_arm(&mut self, b: &ArmBody) {
        use r22::prelude::*;
        let h =
            crate::insert_arm_body!(self.bodies, self.colliders, b, Point<f32>, position, iso22);
        if b.kinematic {
            self.arm.push(h);
        }
    }

    fn attach(&mut self, target: usize, s: &Suction) {
        use r22::prelude::*;
        let joint = FixedJointBuilder::new()
            .local_frame1(iso22(&s.frame1))
            .local_frame2(iso22(&s.frame2))
            .contacts_enabled(false);
        let tb = self.handles[target].0;
        self.ij.insert(self.arm[s.link], tb, joint, true);
        *self.bodies[tb].activation_mut() = RigidBodyActivation::cannot_sleep();
        self.bodies[tb].wake_up(true);
    }

    fn drive(&mut self, link: usize, pose: &Pose7) {
        self.bodies[self.arm[link]].set_next_kinematic_position(iso22(pose));
    }

    fn speed(&self, b: usize) -> f32 {
        self.bodies[self.handles[b].0].linvel().norm()
    }
}

fn walls(half: f32, t: f32) -> [(f32, f32, f32, f32); 4] {
    [
        (half + t, 0.0, t, half + 2.0 * t),
        (-half - t, 0.0, t, half + 2.0 * t),
        (0.0, half + t, half + 2.0 * t, t),
        (0.0, -half - t, half + 2.0 * t, t),
    ]
}

pub struct E36<'a> {
    w: r36::prelude::PhysicsWorld,
    bin: Option<r36::prelude::RigidBodyHandle>,
    center: [f32; 2],
    handles: Vec<(r36::prelude::RigidBodyHandle, r36::prelude::ColliderHandle)>,
    /// The arm's kinematic links ([`Replay`]), in the order added.
    arm: Vec<r36::prelude::RigidBodyHandle>,
    classes: &'a [Class],
    /// Sleep thresholds while piles are generated (`sleep`), if any.
    sleep: Option<f32>,
    steps: u64,
}

impl<'a> Engine<'a> for E36<'a> {
    fn new(classes: &'a [Class], variant: &str, center: [f32; 2], half: f32, wall_h: f32) -> Self {
        use r36::prelude::*;
        let s = parse(variant);
        let g = |k: &str, d: f32| s.get(k).copied().unwrap_or(d);
        for k in s.keys() {
            assert!(
                [
                    "freq", "damp", "iters", "stab", "slop", "corr", "pred", "sfreq", "sdamp",
                    "recycle", "rdist", "cluster", "coulomb", "bias", "sleep"
                ]
                .contains(&k.as_str()),
                "0.36 has no setting {k}"
            );
        }
        let mut w = PhysicsWorld::new();
        w.gravity = Vector::new(0.0, 0.0, -9.81);
        let p = &mut w.integration_parameters;
        p.dt = 1.0 / 240.0;
        p.num_solver_iterations = g("iters", 3.0) as usize;
        p.num_internal_stabilization_iterations = g("stab", 1.0) as usize;
        p.contact_softness.natural_frequency = g("freq", 90.0);
        p.contact_softness.damping_ratio = g("damp", 10.0);
        p.static_contact_softness.natural_frequency = g("sfreq", 60.0);
        p.static_contact_softness.damping_ratio = g("sdamp", 10.0);
        p.normalized_allowed_linear_error = g("slop", 0.005);
        p.normalized_max_corrective_velocity = g("corr", 3.0);
        p.normalized_prediction_distance = g("pred", 0.02);
        p.contact_recycling = g("recycle", 1.0) != 0.0;
        p.normalized_contact_recycle_distance = g("rdist", 0.05);
        p.contact_clustering = g("cluster", 1.0) != 0.0;
        p.friction_in_bias_pass = g("bias", 0.0) != 0.0;
        if g("coulomb", 0.0) != 0.0 {
            p.friction_model = FrictionModel::Coulomb;
        }
        let ground = w.bodies.insert(RigidBodyBuilder::fixed());
        w.colliders.insert_with_parent(
            ColliderBuilder::halfspace(r36::na::Unit::new_unchecked(Vector::Z)).friction(0.5),
            ground,
            &mut w.bodies,
        );
        let bin = w.bodies.insert(
            RigidBodyBuilder::kinematic_position_based()
                .translation(Vector::new(center[0], center[1], 0.0)),
        );
        let (t, hz) = (0.01, wall_h / 2.0);
        for (x, y, hx, hy) in walls(half, t) {
            w.colliders.insert_with_parent(
                ColliderBuilder::cuboid(hx, hy, hz)
                    .translation(Vector::new(x, y, hz))
                    .friction(0.5),
                bin,
                &mut w.bodies,
            );
        }
        Self {
            w,
            bin: Some(bin),
            center,
            handles: Vec::new(),
            arm: Vec::new(),
            classes,
            sleep: s.get("sleep").copied(),
            steps: 0,
        }
    }

    fn spawn(&mut self, class: usize, pos: [f32; 3], quat: [f32; 4], may_sleep: bool) -> usize {
        use r36::prelude::*;
        let c = &self.classes[class];
        let pose = Pose::from_parts(
            Vector::new(pos[0], pos[1], pos[2]),
            Rotation::from_xyzw(quat[0], quat[1], quat[2], quat[3]).normalize(),
        );
        let b = crate::insert_body!(
            self.w.bodies,
            self.w.colliders,
            c,
            pose,
            Vector,
            Pose::IDENTITY,
            pose,
            pose36
        );
        if let (true, Some(v)) = (may_sleep, self.sleep) {
            let a = self.w.bodies[b].activation_mut();
            a.normalized_linear_threshold = v;
            a.angular_threshold = 10.0 * v;
            a.time_until_sleep = 0.1;
        }
        let co = self.w.bodies[b].colliders()[0];
        self.handles.push((b, co));
        self.handles.len() - 1
    }

    fn pop(&mut self) {
        let (b, _) = self.handles.pop().expect("a body");
        self.w.remove_body(b);
    }

    fn step(&mut self) {
        self.w.step();
        self.steps += 1;
    }

    fn steps(&self) -> u64 {
        self.steps
    }

    fn pose(&self, b: usize) -> ([f32; 3], [f32; 4]) {
        let rb = &self.w.bodies[self.handles[b].0];
        let (p, q) = (rb.translation(), rb.rotation());
        ([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])
    }

    fn set_bin_z(&mut self, z: f32) {
        let bin = self.bin.expect("the bin");
        self.w.bodies[bin].set_next_kinematic_translation(r36::prelude::Vector::new(
            self.center[0],
            self.center[1],
            z,
        ));
    }

    fn remove_bin(&mut self) {
        let bin = self.bin.take().expect("the bin");
        self.w.remove_body(bin);
    }

    fn penetration(&self, b: Option<usize>) -> f32 {
        let depth = |p: &r36::prelude::ContactPair| {
            p.manifolds()
                .iter()
                .flat_map(|m| m.points.iter())
                .fold(0.0f32, |w, c| w.max(-c.dist))
        };
        match b {
            Some(b) => self
                .w
                .narrow_phase
                .contact_pairs_with(self.handles[b].1)
                .map(depth)
                .fold(0.0, f32::max),
            None => self
                .w
                .narrow_phase
                .contact_pairs()
                .map(depth)
                .fold(0.0, f32::max),
        }
    }
}

/// A pose as 0.36 takes it, the quaternion as given (see [`iso22`]).
pub fn pose36(p: &Pose7) -> r36::prelude::Pose {
    use r36::prelude::*;
    Pose::from_parts(
        Vector::new(p[0], p[1], p[2]),
        Rotation::from_xyzw(p[3], p[4], p[5], p[6]),
    )
}

impl<'a> Replay<'a> for E36<'a> {
    fn spawn_state(&mut self, o: &Object) -> usize {
        use r36::prelude::*;
        let p = &o.pose;
        let b = self.spawn(o.class, [p[0], p[1], p[2]], [p[3], p[4], p[5], p[6]], false);
        let rb = &mut self.w.bodies[self.handles[b].0];
        rb.set_position(pose36(p), false);
        *rb.activation_mut() = RigidBodyActivation::active();
        rb.set_linvel(Vector::new(o.linvel[0], o.linvel[1], o.linvel[2]), false);
        rb.set_angvel(Vector::new(o.angvel[0], o.angvel[1], o.angvel[2]), false);
        if o.sleeping {
            rb.sleep();
        }
        b
    }

    fn add_arm(&mut self, b: &ArmBody) {
        use r36::prelude::*;
        let h = crate::insert_arm_body!(self.w.bodies, self.w.colliders, b, Vector, pose, pose36);
        if b.kinematic {
            self.arm.push(h);
        }
    }

    fn attach(&mut self, target: usize, s: &Suction) {
        use r36::prelude::*;
        let joint = FixedJointBuilder::new()
            .local_frame1(pose36(&s.frame1))
            .local_frame2(pose36(&s.frame2))
            .contacts_enabled(false);
        let tb = self.handles[target].0;
        self.w
            .impulse_joints
            .insert(self.arm[s.link], tb, joint, true);
        *self.w.bodies[tb].activation_mut() = RigidBodyActivation::cannot_sleep();
        self.w.bodies[tb].wake_up(true);
    }

    fn drive(&mut self, link: usize, pose: &Pose7) {
        self.w.bodies[self.arm[link]].set_next_kinematic_position(pose36(pose));
    }

    fn speed(&self, b: usize) -> f32 {
        self.w.bodies[self.handles[b].0].linvel().length()
    }
}

#[derive(Default)]
struct Tally {
    secs: f64,
    steps: u64,
    attempts: usize,
    failed: usize,
    drifts: Vec<f32>,
    depths: Vec<f32>,
    rest_secs: f64,
}

fn run<'a, E: Engine<'a>>(classes: &'a [Class], variant: &str, seed: u64, t: &mut Tally) {
    let cfg = pile::Config::default();
    let start = Instant::now();
    let p = pile::generate::<E>(classes, variant, seed, &cfg);
    t.secs += start.elapsed().as_secs_f64();
    match p {
        Ok(p) => {
            if std::env::var_os("PROBE_DUMP").is_some() {
                eprintln!("{variant} seed {seed}: {} steps, {:?}", p.steps, p.objects);
            }
            t.steps += p.steps;
            t.attempts += p.attempts;
            let start = Instant::now();
            let (drift, depth) = pile::rest::<E>(classes, variant, &p);
            t.rest_secs += start.elapsed().as_secs_f64();
            t.drifts.push(drift);
            t.depths.push(depth);
        }
        Err(e) => {
            eprintln!("{variant}: {e}");
            t.failed += 1;
        }
    }
}

/// `piles FIRST COUNT VARIANT...`: every variant generates the piles of
/// seeds FIRST.. in turn (pile by pile, so that a slow spell of the machine
/// falls on all), then each report line.
pub fn compare(classes: &[Class], args: &[String]) {
    let first: u64 = args[0].parse().expect("first seed");
    let count: u64 = args[1].parse().expect("count");
    let variants = &args[2..];
    let mut tallies: Vec<Tally> = variants.iter().map(|_| Tally::default()).collect();
    for seed in first..first + count {
        for (v, t) in variants.iter().zip(&mut tallies) {
            if v.starts_with("0.22") {
                run::<E22>(classes, v, seed, t);
            } else if v.starts_with("0.36") {
                run::<E36>(classes, v, seed, t);
            } else {
                panic!("variant {v}: neither 0.22 nor 0.36");
            }
        }
    }
    println!("| variant | s a pile | steps a pile | steps/s | attempts | failed | drift over 1 s: mean / median / largest (mm), over 10 mm | deepest penetration mean / largest (mm) | 1 s all awake (ms) |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for (v, t) in variants.iter().zip(&tallies) {
        let n = t.drifts.len().max(1);
        let mut d = t.drifts.clone();
        d.sort_by(f32::total_cmp);
        let made = count as usize - t.failed;
        println!(
            "| {v} | {:.3} | {:.0} | {:.0} | {} | {} | {:.2} / {:.2} / {:.1}, {} | {:.2} / {:.2} | {:.1} |",
            t.secs / count as f64,
            t.steps as f64 / made.max(1) as f64,
            t.steps as f64 / t.secs,
            t.attempts,
            t.failed,
            d.iter().sum::<f32>() / n as f32 * 1e3,
            d.get(d.len() / 2).copied().unwrap_or(0.0) * 1e3,
            d.last().copied().unwrap_or(0.0) * 1e3,
            d.iter().filter(|x| **x > 0.01).count(),
            t.depths.iter().sum::<f32>() / n as f32 * 1e3,
            t.depths.iter().copied().fold(0.0, f32::max) * 1e3,
            t.rest_secs / n as f64 * 1e3,
        );
    }
}
