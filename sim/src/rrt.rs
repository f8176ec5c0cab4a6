//! The RRT-Connect baseline (DESIGN.md section 2): plan a joint-space path
//! from the grasp configuration to home that keeps the arm and the attached
//! target clear of the other objects at their *estimated* poses (the pose
//! observation: noisy and with missed objects when noise is on), then drive
//! it in the simulator.
//!
//! Per attempt the planner (bidirectional RRT-Connect, written here: the
//! `rrt` crate's leaves the junction of its two trees unchecked, up to two
//! steps wide, and smooths with an unseeded random generator) gets a fixed
//! budget of collision checks, so that a plan depends only on the pile seed
//! (the default, 20 000 checks, is about 0.12 s of checking on this
//! machine, below the reference's 1 s: a search that succeeds stops long
//! before it, and 0.3 % of the 600 evaluation piles fall back; `eval`
//! reports the time per episode). Attempts go from clearance 0 down to
//! -0.05 m for the attached object (it may sink that far into an estimated
//! neighbour: the grasped target starts in contact with its pile), the path
//! is shortcut-smoothed, and when every attempt fails the episode falls back
//! to the straight joint interpolation home (Naive's motion), reported as a
//! fallback.

use std::cell::RefCell;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::parry::query;
use rapier3d::prelude::*;

use crate::objects::ObjectSet;
use crate::observation::Observation;
use crate::panda::{arm_shapes, to_f32, Joints, Panda, DOF};

/// Planner settings; the defaults are the baseline's.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RrtConfig {
    /// Clearances (m) for the attached object, tried in order.
    pub clearances: Vec<f32>,
    /// Collision checks per attempt (the planning budget).
    pub max_checks: usize,
    /// Joint-space step between checked configurations (rad, Euclidean).
    pub extend: f64,
    /// Shortcut tries when smoothing a found path.
    pub smooth_tries: usize,
}

impl Default for RrtConfig {
    fn default() -> Self {
        Self {
            clearances: vec![0.0, -0.01, -0.02, -0.03, -0.04, -0.05],
            // 20 000 random configurations near a pile are checked in about
            // 0.12 s here (dev build); the nearest-node search is linear, so
            // larger budgets cost quadratically more time on failures.
            max_checks: 20_000,
            extend: 0.05,
            smooth_tries: 100,
        }
    }
}

/// What the planner believes: obstacles at their estimated poses and the
/// attached object, fixed relative to the tool flange.
#[derive(Clone)]
pub struct EstimatedScene {
    pub obstacles: Vec<(Isometry<f32>, SharedShape)>,
    /// Pose of the attached object relative to link 7, and its shape.
    pub attached: Option<(Isometry<f32>, SharedShape)>,
}

impl EstimatedScene {
    /// The scene of a pose observation: every object row but the target's
    /// is an obstacle (class from its one-hot, pose with the grasp xy added
    /// back); the target's row is attached to the flange as it is at `q`.
    pub fn from_observation(obs: &Observation, set: &ObjectSet, panda: &Panda, q: &Joints) -> Self {
        let c = obs.num_classes;
        let row = obs.object_row_len();
        let flange = to_f32(&panda.frames(q)[DOF - 1]);
        let mut obstacles = Vec::new();
        let mut attached = None;
        for (k, present) in obs.object_mask.iter().enumerate() {
            if !present {
                continue;
            }
            let r = &obs.objects[k * row..(k + 1) * row];
            let class = (0..c)
                .max_by(|a, b| r[1 + a].total_cmp(&r[1 + b]))
                .unwrap_or(0);
            let Some(cls) = set.classes().get(class) else {
                continue;
            };
            let p = Vector::new(
                r[1 + c] + obs.grasp_xy[0],
                r[2 + c] + obs.grasp_xy[1],
                r[3 + c],
            );
            let q = rapier3d::na::UnitQuaternion::from_quaternion(rapier3d::na::Quaternion::new(
                r[7 + c],
                r[4 + c],
                r[5 + c],
                r[6 + c],
            ));
            let pose = Isometry::from_parts(p.into(), q);
            if r[0] > 0.5 {
                attached = Some((flange.inverse() * pose, cls.shape.clone()));
            } else {
                obstacles.push((pose, cls.shape.clone()));
            }
        }
        Self {
            obstacles,
            attached,
        }
    }

    /// Whether configuration `q` is free: no arm shape touches an obstacle
    /// or the ground (the base aside), and the attached object neither
    /// sinks deeper than `-clearance` into an obstacle or the ground nor, for
    /// a positive clearance, comes nearer than it. The tool may touch the
    /// attached object's neighbours only as the attached object may.
    pub fn is_free(&self, panda: &Panda, q: &Joints, clearance: f32) -> bool {
        if !panda.within_limits(q) {
            return false;
        }
        for s in arm_shapes(panda, q) {
            let aabb = s.shape.compute_aabb(&s.pose);
            if s.body > 0 && aabb.mins.z < 0.0 {
                return false;
            }
            for (pose, shape) in &self.obstacles {
                if !aabb.intersects(&shape.compute_aabb(pose)) {
                    continue;
                }
                let hit = if s.is_tool {
                    too_close(&s.pose, s.shape.as_ref(), pose, shape.as_ref(), clearance)
                } else {
                    query::intersection_test(&s.pose, s.shape.as_ref(), pose, shape.as_ref())
                        .unwrap_or(true)
                };
                if hit {
                    return false;
                }
            }
        }
        if let Some((rel, shape)) = &self.attached {
            let pose = to_f32(&panda.frames(q)[DOF - 1]) * rel;
            let aabb = shape.compute_aabb(&pose);
            if aabb.mins.z < clearance.min(0.0) - 0.005 {
                return false;
            }
            for (opose, oshape) in &self.obstacles {
                if aabb.intersects(&oshape.compute_aabb(opose))
                    && too_close(&pose, shape.as_ref(), opose, oshape.as_ref(), clearance)
                {
                    return false;
                }
            }
        }
        true
    }
}

/// Whether two shapes are nearer than `clearance` (negative: penetrating
/// deeper than `-clearance`).
fn too_close(
    p1: &Isometry<f32>,
    s1: &dyn Shape,
    p2: &Isometry<f32>,
    s2: &dyn Shape,
    clearance: f32,
) -> bool {
    match query::contact(p1, s1, p2, s2, clearance.max(0.0)) {
        Ok(Some(c)) => c.dist < clearance,
        Ok(None) => false,
        // Pairs the query cannot handle count as colliding (conservative).
        Err(_) => true,
    }
}

/// The planner's answer for one episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    /// Waypoints from the start to the goal (both included); `None` when
    /// every attempt failed (the caller falls back).
    pub path: Option<Vec<Joints>>,
    /// Attempts made (one per clearance tried).
    pub attempts: usize,
    /// The clearance of the successful attempt.
    pub clearance: Option<f32>,
    /// Collision checks spent in all.
    pub checks: usize,
}

/// Plans from `start` to `goal` around `scene`, deterministic for `seed`.
pub fn plan(
    panda: &Panda,
    scene: &EstimatedScene,
    start: &Joints,
    goal: &Joints,
    cfg: &RrtConfig,
    seed: u64,
) -> Plan {
    let mut checks = 0usize;
    for (attempt, &clearance) in cfg.clearances.iter().enumerate() {
        let rng = RefCell::new(ChaCha8Rng::seed_from_u64(seed ^ (attempt as u64) << 32));
        let budget = RefCell::new(0usize);
        let free = |q: &Joints| -> bool {
            let mut b = budget.borrow_mut();
            if *b >= cfg.max_checks {
                return false;
            }
            *b += 1;
            scene.is_free(panda, q, clearance)
        };
        let sample = || -> Joints {
            let mut r = rng.borrow_mut();
            std::array::from_fn(|i| {
                let (lo, hi) = panda.limits[i];
                r.gen_range(lo..hi)
            })
        };
        if !free(start) || !free(goal) {
            checks += *budget.borrow();
            continue;
        }
        let found = rrt_connect(start, goal, &free, &sample, cfg.extend);
        checks += *budget.borrow();
        if let Some(mut path) = found {
            let mut rng = rng.into_inner();
            checks += smooth(
                &mut path,
                |q| scene.is_free(panda, q, clearance),
                cfg,
                &mut rng,
            );
            return Plan {
                path: Some(path),
                attempts: attempt + 1,
                clearance: Some(clearance),
                checks,
            };
        }
    }
    Plan {
        path: None,
        attempts: cfg.clearances.len(),
        clearance: None,
        checks,
    }
}

/// A tree of configurations with parent links.
struct Tree {
    nodes: Vec<Joints>,
    parent: Vec<usize>,
}

impl Tree {
    fn new(root: Joints) -> Self {
        Self {
            nodes: vec![root],
            parent: vec![0],
        }
    }

    fn nearest(&self, q: &Joints) -> usize {
        let mut best = (0, f64::INFINITY);
        for (i, n) in self.nodes.iter().enumerate() {
            let d = dist2(n, q);
            if d < best.1 {
                best = (i, d);
            }
        }
        best.0
    }

    /// One step of at most `step` from the nearest node towards `q`.
    fn extend(&mut self, q: &Joints, step: f64, free: &dyn Fn(&Joints) -> bool) -> Extend {
        let near = self.nearest(q);
        let from = self.nodes[near];
        let d = dist2(&from, q).sqrt();
        let (to, reached) = if d <= step {
            (*q, true)
        } else {
            (
                std::array::from_fn(|i| from[i] + (q[i] - from[i]) * step / d),
                false,
            )
        };
        if !free(&to) {
            return Extend::Trapped;
        }
        self.nodes.push(to);
        self.parent.push(near);
        if reached {
            Extend::Reached(self.nodes.len() - 1)
        } else {
            Extend::Advanced(self.nodes.len() - 1)
        }
    }

    /// From the root to node `i`.
    fn path_to(&self, mut i: usize) -> Vec<Joints> {
        let mut out = vec![self.nodes[i]];
        while i != 0 {
            i = self.parent[i];
            out.push(self.nodes[i]);
        }
        out.reverse();
        out
    }
}

enum Extend {
    Trapped,
    Advanced(usize),
    Reached(usize),
}

fn dist2(a: &Joints, b: &Joints) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum()
}

/// Bidirectional RRT-Connect (Kuffner and LaValle 2000): the trees take
/// turns extending towards a random sample, and the other tree then
/// connects greedily towards the new node. Consecutive waypoints are at
/// most `step` apart and every waypoint passed `free`. Ends when `free`
/// refuses everything (its budget is spent) or a path is found.
fn rrt_connect(
    start: &Joints,
    goal: &Joints,
    free: &dyn Fn(&Joints) -> bool,
    sample: &dyn Fn() -> Joints,
    step: f64,
) -> Option<Vec<Joints>> {
    let mut trees = [Tree::new(*start), Tree::new(*goal)];
    // Trapped rounds in a row: a spent budget traps every extension.
    let mut trapped = 0;
    while trapped < 1000 {
        let q = sample();
        let (a, b) = trees.split_at_mut(1);
        let (ta, tb) = (&mut a[0], &mut b[0]);
        match ta.extend(&q, step, free) {
            Extend::Trapped => trapped += 1,
            Extend::Advanced(new) | Extend::Reached(new) => {
                trapped = 0;
                let target = ta.nodes[new];
                let reached = loop {
                    match tb.extend(&target, step, free) {
                        Extend::Trapped => break None,
                        Extend::Advanced(_) => {}
                        Extend::Reached(i) => break Some(i),
                    }
                };
                if let Some(j) = reached {
                    // `tb`'s node j equals `ta`'s node `new`.
                    let mut pa = ta.path_to(new);
                    let mut pb = tb.path_to(j);
                    pb.pop();
                    pb.reverse();
                    pa.extend(pb);
                    // trees[0] grows from the start unless they were swapped.
                    if pa.first() != Some(start) {
                        pa.reverse();
                    }
                    return Some(pa);
                }
            }
        }
        trees.swap(0, 1);
    }
    None
}

/// Whether the straight joint segment `a`-`b` is free at `step` resolution;
/// returns (free, checks).
fn segment_free(
    a: &Joints,
    b: &Joints,
    step: f64,
    free: &mut impl FnMut(&Joints) -> bool,
) -> (bool, usize) {
    let d = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt();
    // (A tolerance: tree edges are `step` long up to rounding.)
    let n = (d / step - 1e-9).ceil().max(1.0) as usize;
    for k in 1..n {
        let f = k as f64 / n as f64;
        let mut q = *a;
        for i in 0..DOF {
            q[i] += (b[i] - a[i]) * f;
        }
        if !free(&q) {
            return (false, k);
        }
    }
    (true, n.saturating_sub(1))
}

/// Random shortcuts: replaces the waypoints between two random ones by the
/// straight segment when it is free. Returns the checks spent.
fn smooth(
    path: &mut Vec<Joints>,
    mut free: impl FnMut(&Joints) -> bool,
    cfg: &RrtConfig,
    rng: &mut ChaCha8Rng,
) -> usize {
    let mut checks = 0;
    for _ in 0..cfg.smooth_tries {
        if path.len() < 3 {
            break;
        }
        let i = rng.gen_range(0..path.len() - 2);
        let j = rng.gen_range(i + 2..path.len());
        let (ok, n) = segment_free(&path[i], &path[j], cfg.extend, &mut free);
        checks += n;
        if ok {
            path.drain(i + 1..j);
        }
    }
    checks
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::panda::HOME;

    fn cube(half: f32) -> SharedShape {
        SharedShape::cuboid(half, half, half)
    }

    /// A start configuration reaching down beside the robot: the tool 0.3 m
    /// below and 0.1 m ahead of where it is at home, turned 1.2 rad about
    /// the base (so the way home sweeps sideways).
    fn low() -> Joints {
        let panda = Panda::default();
        let mut pose = panda.tool_pose(&HOME);
        pose.translation.vector += rapier3d::na::Vector3::new(0.1, 0.0, -0.3);
        let q = panda
            .ik(&pose, &HOME, &crate::panda::IkParams::default())
            .expect("reachable");
        let mut q = q;
        q[0] += 1.2;
        assert!(panda.within_limits(&q), "{q:?}");
        q
    }

    #[test]
    fn a_path_is_found_around_an_obstacle_and_every_waypoint_is_free() {
        let panda = Panda::default();
        let start = low();
        // A block where the tool passes on the straight joint interpolation
        // home, clear of the start and home configurations.
        let scene = [0.5, 0.4, 0.6, 0.3, 0.7]
            .iter()
            .flat_map(|f| [0.03f32, 0.04, 0.05].map(|h| (*f, h)))
            .find_map(|(f, h)| {
                let mid: Joints = std::array::from_fn(|i| start[i] + f * (HOME[i] - start[i]));
                let tip = panda.tool_pose(&mid).translation.vector;
                let block = Isometry::translation(tip.x as f32, tip.y as f32, tip.z as f32);
                let scene = EstimatedScene {
                    obstacles: vec![(block, cube(h))],
                    attached: None,
                };
                (scene.is_free(&panda, &start, 0.0)
                    && scene.is_free(&panda, &HOME, 0.0)
                    && !scene.is_free(&panda, &mid, 0.0))
                .then_some(scene)
            })
            .expect("a block in the direct path that spares start and home");
        let (direct, _) = segment_free(&start, &HOME, 0.05, &mut |q| scene.is_free(&panda, q, 0.0));
        assert!(!direct, "the block is in the direct path");
        let cfg = RrtConfig::default();
        let p = plan(&panda, &scene, &start, &HOME, &cfg, 7);
        let path = p.path.clone().expect("a path exists around the block");
        assert_eq!(p.attempts, 1);
        assert_eq!(path.first(), Some(&start));
        assert_eq!(path.last(), Some(&HOME));
        for w in path.windows(2) {
            let (ok, _) = segment_free(&w[0], &w[1], cfg.extend, &mut |q| {
                scene.is_free(&panda, q, 0.0)
            });
            assert!(ok, "a segment of the smoothed path collides");
        }
        // Deterministic for a seed.
        assert_eq!(plan(&panda, &scene, &start, &HOME, &cfg, 7), p);
    }

    #[test]
    fn no_path_means_every_attempt_fails_and_no_path_is_returned() {
        let panda = Panda::default();
        // Home itself inside an obstacle: no clearance lets the arm in.
        let tip = panda.tool_pose(&HOME).translation.vector;
        let scene = EstimatedScene {
            obstacles: vec![(
                Isometry::translation(tip.x as f32, tip.y as f32, tip.z as f32),
                cube(0.1),
            )],
            attached: None,
        };
        let cfg = RrtConfig {
            max_checks: 2000,
            ..RrtConfig::default()
        };
        let p = plan(&panda, &scene, &low(), &HOME, &cfg, 1);
        assert!(p.path.is_none());
        assert_eq!(p.attempts, cfg.clearances.len());
    }

    #[test]
    fn the_attached_object_may_sink_only_as_deep_as_the_clearance() {
        let panda = Panda::default();
        let q = low();
        let flange = to_f32(&panda.frames(&q)[DOF - 1]);
        // The attached cube hangs below the tool tip (0.207 m along the
        // flange's z); a neighbour beside it overlaps it by 2 cm.
        let rel = Isometry::translation(0.0, 0.0, 0.26);
        let held = flange * rel;
        let neighbour = held * Isometry::translation(0.08, 0.0, 0.0);
        let scene = EstimatedScene {
            obstacles: vec![(neighbour, cube(0.05))],
            attached: Some((rel, cube(0.05))),
        };
        assert!(!scene.is_free(&panda, &q, 0.0));
        assert!(!scene.is_free(&panda, &q, -0.01));
        assert!(scene.is_free(&panda, &q, -0.03));
    }
}
