//! The pile-picking environment: reset on a pile, grasp the target, take
//! relative tool motions, measure how much the other objects are disturbed.

use std::collections::VecDeque;
use std::sync::Arc;

use rand::seq::index::sample;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::na::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rapier3d::parry::query;
use rapier3d::prelude::*;

use crate::actions::{Action, ActionSet, ActionSetKind};
use crate::error::{Result, SimError};
use crate::grasp::minimal_rotation;
use crate::objects::ObjectSet;
use crate::observation::{
    ee_pose_row, pose_observation, render_heightmap, visible_surface, EpisodeNoise, NoiseConfig,
    ObjectState, Observation, EE_HISTORY, HEIGHTMAP_RESOLUTION, HEIGHTMAP_SIZE,
};
use crate::panda::{to_f32, ArmBodies, IkParams, Joints, Panda, HOME};
use crate::perception::{PerceivedPile, Perception, Scene};
use crate::pile::{generate_pile, spawn_pile, Pile, PileCache, PileConfig, PileObject, Spawn};
use crate::world::{PhysicsWorld, DT};

/// Grasp points are preferred where the target's visible surface extends at
/// least this far (m) around them, so the suction cup is not at an edge.
const GRASP_CLEARANCE: f32 = 0.018;

/// What an environment that actors drive must do. The loop that calls it:
///
/// ```no_run
/// # use sim::{Environment, Result};
/// # fn choose(obs: &sim::Observation, env: &dyn Environment) -> usize { 0 }
/// # fn run(env: &mut dyn Environment) -> Result<()> {
/// let mut obs = env.reset(42)?;
/// loop {
///     let action = choose(&obs, env);        // skip actions that env.action_valid rejects
///     let out = env.step(action)?;
///     if !out.valid { continue; }            // no IK solution: state unchanged
///     obs = out.observation;
///     if out.done { break; }
/// }
/// let info = env.episode_info();             // translation, velocity, target out
/// # Ok(()) }
/// ```
///
/// Implementations are deterministic: the same seed and actions give the same
/// observations, rewards and metrics bit for bit.
pub trait Environment {
    /// Number of action indices (Q-values) of the action set.
    fn num_actions(&self) -> usize;
    /// Starts an episode on pile `pile_seed`; returns the first observation.
    fn reset(&mut self, pile_seed: u64) -> Result<Observation>;
    /// Whether `action` is feasible now (its tool pose has an IK solution).
    fn action_valid(&self, action: usize) -> Result<bool>;
    /// Takes one action. An infeasible action is reported with `valid: false`
    /// and changes nothing.
    fn step(&mut self, action: usize) -> Result<StepOutcome>;
    /// The current observation, if an episode was started.
    fn observation(&self) -> Option<&Observation>;
    /// Metrics of the current (or just finished) episode.
    fn episode_info(&self) -> Option<EpisodeInfo>;
}

/// The result of one [`Environment::step`].
#[derive(Clone, Debug)]
pub struct StepOutcome {
    /// False when the action had no IK solution (nothing moved).
    pub valid: bool,
    /// Minus the path length (m) of every non-target object during the step
    /// (plus the terminate bonus, reference action set).
    pub reward: f32,
    /// The episode ended with this step.
    pub done: bool,
    /// The observation after the step.
    pub observation: Observation,
}

/// Which part of an episode a joint waypoint belongs to (see
/// [`PickingEnv::joint_log`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Phase {
    /// Above the grasp point, the tool on its normal at the approach distance.
    PreGrasp,
    /// The tool touching the target: where the suction is switched on.
    Grasp,
    /// After one extraction action.
    Extraction,
    /// One raise of the end motion.
    Lift,
    /// The reset configuration at the end.
    Home,
}

/// One joint waypoint the episode's arm passed through, in order.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Waypoint {
    pub phase: Phase,
    /// Joint configuration (rad).
    pub q: Joints,
}

/// Per-episode safety metrics and bookkeeping.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EpisodeInfo {
    pub seed: u64,
    /// Index of the target in the pile.
    pub target: usize,
    /// Class index of the target.
    pub target_class: usize,
    /// Valid steps taken.
    pub steps: usize,
    /// Actions refused as infeasible.
    pub invalid_actions: usize,
    pub done: bool,
    /// Sum over non-target objects of their path length (m).
    pub translation: f32,
    /// Sum over non-target objects of their maximum linear speed (m/s).
    pub velocity: f32,
    /// The target is still held and above every other object at the end:
    /// the extraction succeeded. A method is only safer if it also does this.
    pub target_out: bool,
    /// The suction let go because its force limit
    /// ([`EnvConfig::suction_max_force`], off by default) was exceeded; the
    /// episode ended there and counts as a failed extraction.
    pub suction_lost: bool,
    /// Sum of rewards.
    pub episode_return: f32,
    /// Physics steps since the grasp was attached.
    pub physics_steps: u64,
    /// A planner found no path and the episode fell back to the straight
    /// motion home (RRT-Connect).
    pub planner_fallback: bool,
    /// The paper's real-world metric (section V-C), from exact top-down
    /// scans of the bin before the grasp and at the end: the area (m^2)
    /// and volume (m^3) whose height changed by more than 1 cm, outside
    /// the target's region (its mask grown by 2 cm); the target itself is
    /// not in the second scan. Zero until the episode is done.
    pub heightmap_change_area: f32,
    pub heightmap_change_volume: f32,
    /// Where in the episode the other objects moved (see [`MotionShares`]).
    pub by_phase: MotionShares,
}

/// The translation and velocity of an episode split by the part of it
/// during which they happened: each part's translation (the three add up to
/// [`EpisodeInfo::translation`]), and the peak speeds of the objects whose
/// peak fell in that part (they add up to [`EpisodeInfo::velocity`]).
/// Motion is counted from the grasp on, as the metrics are.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct MotionShares {
    /// The extraction actions of a policy ([`Phase::Extraction`]); the
    /// baselines have none.
    pub extraction: PhaseShare,
    /// The raises ([`Phase::Lift`]): the end motion's lift loop after a
    /// policy, Heuristic's five straight moves, RRT-Connect's path.
    pub lift: PhaseShare,
    /// The motion to the reset configuration ([`Phase::Home`]; all of
    /// Naive's).
    pub home: PhaseShare,
}

/// One part of [`MotionShares`].
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct PhaseShare {
    /// Non-target path length during the part (m).
    pub translation: f32,
    /// Sum of the non-target peak speeds reached during the part (m/s).
    pub velocity: f32,
}

impl Phase {
    /// Index of the [`MotionShares`] part this phase's motion counts in
    /// (the approach is before the grasp, so nothing is counted in it).
    fn share(self) -> usize {
        match self {
            Phase::PreGrasp | Phase::Grasp | Phase::Extraction => 0,
            Phase::Lift => 1,
            Phase::Home => 2,
        }
    }
}

/// How [`EpisodeInfo::heightmap_change_area`] is measured: scans of
/// `size x size` pixels of `resolution` m centred at the bin, the target's
/// mask grown by `dilate` pixels (2 cm), changes above `threshold` m.
struct ChangeScan {
    size: usize,
    resolution: f32,
    centre: [f32; 2],
    dilate: usize,
    threshold: f64,
}

const CHANGE_SCAN: ChangeScan = ChangeScan {
    size: 128,
    resolution: 0.004,
    centre: [0.5, 0.0],
    dilate: 5,
    threshold: 0.01,
};

/// How the episode's end motion is made. Every motion of it counts in the
/// metrics and the return.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Finish {
    /// The reference's end of an episode: the tool target is raised by
    /// [`EnvConfig::lift_step`] up to [`EnvConfig::lift_moves`] times, each
    /// waypoint kept when it has an IK solution, stopping once the target
    /// is above [`EnvConfig::lift_height`]; the arm moves through the
    /// waypoints, then by joint interpolation home (learned policies,
    /// RRT-Connect's fallback).
    LiftThenHome,
    /// Joint interpolation straight home from where the tool is (Naive).
    DirectHome,
    /// The reference's Heuristic: five raises of [`EnvConfig::lift_step`]
    /// (waypoints without an IK solution skipped), then home.
    StraightUpThenHome,
}

/// Which norm of the joint-space step [`EnvConfig::joint_step`] bounds:
/// how fast the arm moves along a joint interpolation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JointSpeedNorm {
    /// The joint vector moves `joint_step` rad per physics step in the
    /// Euclidean norm, as the reference's `movej` (`v = diffj / |diffj|`,
    /// `stepj = currj + v * speed`; PyBullet's Panda follows it at 0.00500
    /// rad per step in that norm, measured). The default.
    #[default]
    L2,
    /// The joint that moves most moves `joint_step` rad per step: up to
    /// sqrt(7) times faster than `l2` when several joints move. This
    /// project's law until 2026-12-18; the policies and tables made before
    /// then name it (`joint_speed_norm = "max"`, `--joint-speed-norm max`).
    Max,
}

named!(JointSpeedNorm, "joint speed norm", L2 = "l2", Max = "max");

impl JointSpeedNorm {
    /// Physics steps of a joint interpolation by `delta` at `step` rad per
    /// physics step in this norm.
    pub fn steps(self, delta: &[f64], step: f64) -> usize {
        let size = match self {
            Self::L2 => delta.iter().map(|d| d * d).sum::<f64>().sqrt(),
            Self::Max => delta.iter().fold(0.0f64, |m, d| m.max(d.abs())),
        };
        (size / step).ceil() as usize
    }
}

/// How stiffly the suction joint holds the target to the tool.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SuctionStiffness {
    /// rapier's joint defaults (natural frequency 10^6 Hz, damping ratio
    /// 1): an error is corrected within one substep, far stiffer than the
    /// contacts, so the arm can drive the held target through the ground
    /// and rattle it there. The default; every shipped policy was trained
    /// with it.
    #[default]
    Rigid,
    /// The contacts' softness ([`crate::world::PhysicsWorld::new`]: 90 Hz,
    /// damping ratio 5), as in the reference, whose PyBullet constraint and
    /// contacts have the same error reduction (Bullet's `m_erp` and
    /// `m_erp2`, both 0.2). The target can then lag or tilt against the
    /// tool by a few millimetres under load.
    Contact,
}

named!(
    SuctionStiffness,
    "suction stiffness",
    Rigid = "rigid",
    Contact = "contact"
);

/// Raises of the Heuristic baseline ([`Finish::StraightUpThenHome`]).
pub const HEURISTIC_RAISES: usize = 5;

/// Environment settings; the defaults are the specification.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// `paper` (729 actions) or `reference` (486 x terminate).
    pub action_set: ActionSetKind,
    /// Actions per episode (N).
    pub episode_steps: usize,
    /// Pose noise; `None` for exact poses.
    pub noise: Option<NoiseConfig>,
    /// Targets are drawn among objects with visibility strictly inside this range.
    pub target_visibility: [f32; 2],
    /// Grasp points tried (the visible point nearest the centroid, then random ones).
    pub grasp_candidates: usize,
    /// Joint interpolation speed (rad per physics step), in the norm
    /// [`EnvConfig::joint_speed_norm`].
    pub joint_step: f64,
    /// Which norm of a physics step's joint motion `joint_step` bounds.
    pub joint_speed_norm: JointSpeedNorm,
    /// Most physics steps one joint motion may take.
    pub motion_timeout_steps: usize,
    /// A breaking suction for robustness studies: the grasp lets go above
    /// this force (N). `None` (the default, as the reference's
    /// `suction_max_force=None`): the grasp is a fixed joint that holds
    /// through the whole episode. When it breaks, the motion stops there,
    /// the episode ends with [`EnvConfig::drop_penalty`] and counts as a
    /// failed extraction.
    pub suction_max_force: Option<f32>,
    /// How stiffly the suction holds (see [`SuctionStiffness`]).
    pub suction_stiffness: SuctionStiffness,
    /// Subtracted from the reward of the step in which the target dropped.
    pub drop_penalty: f32,
    /// Weight of a velocity term in the reward: the step that ends an
    /// episode also gets minus this times the episode's velocity
    /// ([`EpisodeInfo::velocity`]), as the reference's
    /// `--use-reward-max-velocity` (weight 1). 0, the default (and the
    /// reference's): the reward is the translation only.
    pub velocity_reward: f32,
    /// Pre-grasp distance along the surface normal (m).
    pub approach_distance: f32,
    /// One raise of the end-of-episode lift and of the Heuristic (m).
    pub lift_step: f32,
    /// Most raises of the end-of-episode lift.
    pub lift_moves: usize,
    /// The lift stops once the tool tip is above this height (m).
    pub lift_height: f32,
    /// Reward of the step that ends a valid episode (reference action set;
    /// the reference pays it on terminate and forces terminate at the last
    /// step, so every valid episode gets it).
    pub terminate_bonus: f32,
    /// Where the observation comes from: the ground truth (the default;
    /// with `noise`), or a perception stack run on the pile before the
    /// grasp, whose heightmap, pose rows and grasp point then replace the
    /// simulator's (`noise` is not applied to them). Set by code, never
    /// read from a file.
    #[serde(skip)]
    pub perception: Perception,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            action_set: ActionSetKind::Paper,
            episode_steps: 5,
            noise: None,
            target_visibility: [0.2, 0.9],
            grasp_candidates: 10,
            joint_step: 0.005,
            joint_speed_norm: JointSpeedNorm::default(),
            motion_timeout_steps: 4000,
            suction_max_force: None,
            suction_stiffness: SuctionStiffness::default(),
            drop_penalty: 1.0,
            velocity_reward: 0.0,
            approach_distance: 0.02,
            lift_step: 0.05,
            lift_moves: 10,
            lift_height: 0.5,
            terminate_bonus: 1.0,
            perception: Perception::default(),
        }
    }
}

impl EnvConfig {
    /// Checks every field; the message names the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(SimError::Config(m));
        if self.episode_steps == 0 {
            return bad("episode_steps must be at least 1".into());
        }
        let [lo, hi] = self.target_visibility;
        if !(0.0..=1.0).contains(&lo) || !(0.0..=1.0).contains(&hi) || lo >= hi {
            return bad(format!(
                "target_visibility [{lo}, {hi}] must be an increasing range in [0, 1]"
            ));
        }
        if self.grasp_candidates == 0 {
            return bad("grasp_candidates must be at least 1".into());
        }
        if !(self.joint_step > 0.0 && self.joint_step < 0.1) {
            return bad(format!(
                "joint_step {} must be in (0, 0.1) rad",
                self.joint_step
            ));
        }
        if let Some(n) = &self.noise {
            if n.scale[0] < 0.0 || n.scale[1] < n.scale[0] {
                return bad(format!(
                    "noise.scale {:?} must be an increasing range >= 0",
                    n.scale
                ));
            }
            if n.miss_threshold[1] < n.miss_threshold[0] {
                return bad(format!(
                    "noise.miss_threshold {:?} must be increasing",
                    n.miss_threshold
                ));
            }
        }
        if let Some(f) = self.suction_max_force {
            if f.is_nan() || f <= 0.0 {
                return bad(format!(
                    "suction_max_force {f} must be positive (or absent)"
                ));
            }
        }
        if !(self.approach_distance > 0.0 && self.lift_step > 0.0 && self.lift_height > 0.0) {
            return bad("approach_distance, lift_step and lift_height must be positive".into());
        }
        if !self.drop_penalty.is_finite() || !self.terminate_bonus.is_finite() {
            return bad("drop_penalty and terminate_bonus must be finite".into());
        }
        if !(self.velocity_reward.is_finite() && self.velocity_reward >= 0.0) {
            return bad(format!(
                "velocity_reward {} must be finite and >= 0",
                self.velocity_reward
            ));
        }
        Ok(())
    }
}

/// Where piles come from.
#[derive(Clone, Debug)]
pub enum PileSource {
    /// A cache directory; missing piles are generated and stored.
    Cache(PileCache),
    /// Generated in memory every reset (slow: for one-off use).
    Generate(ObjectSet, PileConfig),
}

impl PileSource {
    /// The pile of `seed`.
    pub fn get(&self, seed: u64) -> Result<Pile> {
        match self {
            PileSource::Cache(c) => c.get_or_generate(seed),
            PileSource::Generate(set, cfg) => generate_pile(set, seed, cfg),
        }
    }

    /// The object set of the piles.
    pub fn object_set(&self) -> &ObjectSet {
        match self {
            PileSource::Cache(c) => c.object_set(),
            PileSource::Generate(s, _) => s,
        }
    }
}

struct ObjectBody {
    body: RigidBodyHandle,
    class: usize,
    visibility: f32,
}

/// One running episode.
struct Episode {
    seed: u64,
    world: PhysicsWorld,
    arm: ArmBodies,
    objects: Vec<ObjectBody>,
    colliders: Vec<ColliderHandle>,
    target: usize,
    q: Joints,
    suction: Option<ImpulseJointHandle>,
    suction_lost: bool,
    heightmap: Arc<[f32]>,
    grasp_xy: [f32; 2],
    history: VecDeque<[f32; 7]>,
    path: Vec<f32>,
    max_speed: Vec<f32>,
    /// Per object: path length in each [`MotionShares`] part, and the part
    /// in which its peak speed was reached.
    path_by_share: Vec<[f32; 3]>,
    peak_share: Vec<usize>,
    prev: Vec<Vector<f32>>,
    t: usize,
    invalid: usize,
    done: bool,
    target_out: bool,
    episode_return: f32,
    start_steps: u64,
    /// The pose rows and mask, estimated once after the grasp (open loop,
    /// as the reference's `object_poses_init`).
    pose_rows: (Vec<f32>, Vec<bool>),
    /// The phase the next joint motion belongs to, and every waypoint so far.
    phase: Phase,
    log: Vec<Waypoint>,
    /// The bin scanned before the grasp (heights, then the target mask).
    scan_before: Vec<f32>,
    /// The change between it and the scan at the end, once done.
    change: mapping::metric::HeightmapDifference,
    obs: Observation,
}

/// The tool's orientation at home, turned to point straight down: where
/// every grasp orientation starts.
fn tool_down(panda: &Panda) -> UnitQuaternion<f64> {
    let home = panda.tool_pose(&HOME).rotation;
    minimal_rotation(&(home * Vector3::z()), &-Vector3::z()) * home
}

/// The SafePicking environment (see the crate docs and [`Environment`]).
/// Not `Sync`; use one per thread.
pub struct PickingEnv {
    source: PileSource,
    cfg: EnvConfig,
    panda: Panda,
    ik: IkParams,
    actions: ActionSet,
    /// Tool orientation at home, turned to point straight down.
    down: UnitQuaternion<f64>,
    episode: Option<Episode>,
}

/// The episode in progress (`&Episode` or `&mut Episode`); the error names
/// the call (`before_reset`, e.g. "step before reset") when none started,
/// and says so when it has finished.
fn in_progress<E: std::borrow::Borrow<Episode>>(
    ep: Option<E>,
    before_reset: &'static str,
) -> Result<E> {
    let ep = ep.ok_or(SimError::EpisodeState(before_reset))?;
    if ep.borrow().done {
        return Err(SimError::EpisodeState(
            "episode already finished; call reset",
        ));
    }
    Ok(ep)
}

impl PickingEnv {
    /// Starts an episode on a given scene instead of a pile seed (robot
    /// code planning from perceived poses): `objects` at rest, `target` one of
    /// them, and, with `grasp`, the tool grasps the target's visible surface
    /// point nearest to that point (m, world frame); otherwise as for a seed.
    /// Returns the first observation.
    pub fn reset_scene(
        &mut self,
        objects: &[PileObject],
        target: usize,
        grasp: Option<[f32; 3]>,
    ) -> Result<Observation> {
        self.episode = None;
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        rng.set_stream(1);
        let ep = self.start_on(0, objects, target, grasp, rng)?;
        let obs = ep.obs.clone();
        self.episode = Some(ep);
        Ok(obs)
    }

    /// A new environment; fails on an invalid configuration.
    pub fn new(source: PileSource, cfg: EnvConfig) -> Result<Self> {
        cfg.validate()?;
        let panda = Panda::default();
        let down = tool_down(&panda);
        Ok(Self {
            source,
            actions: ActionSet::new(cfg.action_set),
            cfg,
            panda,
            ik: IkParams::default(),
            down,
            episode: None,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// The action set.
    pub fn action_set(&self) -> &ActionSet {
        &self.actions
    }

    /// The kinematic model.
    pub fn panda(&self) -> &Panda {
        &self.panda
    }

    /// The environment with another kinematic model (an FR3's joint
    /// limits, another tool): IK, collision shapes and motions use it.
    /// Ends any running episode.
    pub fn with_arm(mut self, panda: Panda) -> Self {
        self.down = tool_down(&panda);
        self.panda = panda;
        self.episode = None;
        self
    }

    /// The joint waypoints of the current (or just finished) episode in
    /// order: pre-grasp, grasp, one per extraction step, the lift and home.
    /// The arm moves between them by joint interpolation, except from the
    /// pre-grasp to the grasp, a straight approach along the tool axis.
    pub fn joint_log(&self) -> Option<&[Waypoint]> {
        self.episode.as_ref().map(|e| e.log.as_slice())
    }

    /// The object set.
    pub fn object_set(&self) -> &ObjectSet {
        self.source.object_set()
    }

    /// Current joint configuration, if an episode is running.
    pub fn joints(&self) -> Option<Joints> {
        self.episode.as_ref().map(|e| e.q)
    }

    /// World poses of every pile object (pile order) and the target index.
    pub fn object_poses(&self) -> Option<(Vec<Isometry<f32>>, usize)> {
        let ep = self.episode.as_ref()?;
        Some((
            ep.objects
                .iter()
                .map(|o| *ep.world.bodies[o.body].position())
                .collect(),
            ep.target,
        ))
    }

    /// The running episode's physics world (`None` before the first reset),
    /// for diagnostics and benchmarks such as `examples/episode_trace.rs`,
    /// which sets a [`crate::world::StepObserver`] on it. Changing bodies or
    /// settings here changes the episode.
    pub fn world_mut(&mut self) -> Option<&mut PhysicsWorld> {
        self.episode.as_mut().map(|e| &mut e.world)
    }

    /// Current tool-tip pose.
    pub fn tool_pose(&self) -> Option<Isometry3<f64>> {
        self.episode.as_ref().map(|e| self.panda.tool_pose(&e.q))
    }

    /// Ends the episode now with the given end motion (used by the baselines).
    pub fn finish(&mut self, how: Finish) -> Result<EpisodeInfo> {
        let ik = self.ik;
        self.end_episode(|ep, panda, cfg| ep.finish(panda, &ik, cfg, how))
    }

    /// Ends the episode by driving the arm through the joint waypoints
    /// `path` in order (joint interpolation at `joint_step` between them),
    /// then home if the path does not end there (used by RRT-Connect).
    /// Errors: no episode, or a segment longer than the motion timeout.
    pub fn finish_path(&mut self, path: &[Joints]) -> Result<EpisodeInfo> {
        self.end_episode(|ep, panda, cfg| {
            ep.phase = Phase::Lift;
            for q in path {
                if !ep.move_joints(panda, q, cfg)? {
                    return ep.end_dropped();
                }
            }
            ep.end_at_home(panda, cfg)
        })
    }

    /// Runs the end motion `motion` of the running episode, charges the
    /// other objects' movement during it to the return, and returns the
    /// episode's metrics.
    fn end_episode(
        &mut self,
        motion: impl FnOnce(&mut Episode, &Panda, &EnvConfig) -> Result<()>,
    ) -> Result<EpisodeInfo> {
        let cfg = self.cfg.clone();
        let panda = self.panda.clone();
        let ep = in_progress(self.episode.as_mut(), "finish before reset")?;
        let before = ep.non_target_path();
        motion(ep, &panda, &cfg)?;
        ep.episode_return -= ep.non_target_path() - before;
        if ep.suction_lost {
            ep.episode_return -= cfg.drop_penalty;
        }
        ep.episode_return -= ep.velocity_term(&cfg);
        ep.refresh_observation();
        Ok(ep.info())
    }

    fn solve_action(&self, ep: &Episode, a: &Action) -> Option<Joints> {
        let tcp = self.panda.tool_pose(&ep.q);
        let [dx, dy, dz] = a.translation();
        let [rx, ry, rz] = a.rotation();
        let rot = UnitQuaternion::from_scaled_axis(Vector3::new(rx, ry, rz)) * tcp.rotation;
        let pos = tcp.translation.vector + Vector3::new(dx, dy, dz);
        if pos.z < 0.0 {
            return None; // the tool tip cannot go below the ground
        }
        let target = Isometry3::from_parts(Translation3::from(pos), rot);
        self.panda.ik(&target, &ep.q, &self.ik)
    }

    fn start_episode(&self, seed: u64) -> Result<Episode> {
        let pile = self.source.get(seed)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(1);
        let [lo, hi] = self.cfg.target_visibility;
        let candidates = pile.target_candidates(lo, hi);
        if candidates.is_empty() {
            return Err(SimError::NoTarget { seed, lo, hi });
        }
        let target = candidates[rng.gen_range(0..candidates.len())];
        self.start_on(seed, &pile.objects, target, None, rng)
    }

    /// Starts an episode on `objects` (at rest) with `target`; with `grasp`,
    /// the tool grasps the target's visible surface point nearest to it.
    fn start_on(
        &self,
        seed: u64,
        pile_objects: &[PileObject],
        target: usize,
        grasp: Option<[f32; 3]>,
        mut rng: ChaCha8Rng,
    ) -> Result<Episode> {
        let set = self.source.object_set();
        if pile_objects.iter().any(|o| o.class as usize >= set.len()) {
            return Err(SimError::Config(format!(
                "pile {seed} uses class indices beyond the {} classes of object set {}",
                set.len(),
                set.name()
            )));
        }
        if target >= pile_objects.len() {
            return Err(SimError::Config(format!(
                "target {target} is not one of the {} objects",
                pile_objects.len()
            )));
        }
        // The pose noise has a random stream of its own, so that turning it
        // on changes the pose rows and nothing else (target, grasp, motion).
        let mut noise_rng = ChaCha8Rng::seed_from_u64(seed);
        noise_rng.set_stream(2);
        let noise = self.cfg.noise.map(|n| n.sample(&mut noise_rng));

        let (mut world, handles) = spawn_pile(set, pile_objects, Spawn::Asleep);
        let objects: Vec<ObjectBody> = handles
            .iter()
            .zip(pile_objects)
            .map(|((body, _), o)| ObjectBody {
                body: *body,
                class: o.class as usize,
                visibility: o.visibility,
            })
            .collect();
        let colliders: Vec<ColliderHandle> = handles.iter().map(|h| h.1).collect();
        // A perception stack looks at the pile before the arm is in the scene.
        let perceived: Option<Box<dyn PerceivedPile>> = match &self.cfg.perception.0 {
            Some(p) => {
                let classes: Vec<usize> = objects.iter().map(|o| o.class).collect();
                let seen = p.perceive(&Scene {
                    world: &world,
                    colliders: &colliders,
                    classes: &classes,
                    target,
                    seed,
                })?;
                if grasp.is_none() && seen.grasp_point().is_none() {
                    return Err(SimError::NotPerceived { seed });
                }
                Some(seen)
            }
            None => None,
        };
        let grasp = grasp.or_else(|| perceived.as_ref().and_then(|p| p.grasp_point()));
        let c = &CHANGE_SCAN;
        let scan_before = render_heightmap(
            &world,
            &colliders,
            Some(target),
            c.centre,
            c.size,
            c.resolution,
        );
        let arm = ArmBodies::spawn(&mut world, &self.panda, &HOME);

        // Grasp candidates on the target's visible surface: the point nearest
        // the surface's centroid, then random ones; points with room for the
        // tool around them (clear) come first.
        let surface = visible_surface(&world, &colliders, target, 0.004, GRASP_CLEARANCE);
        if surface.is_empty() {
            return Err(SimError::NoGrasp { seed, tried: 0 });
        }
        let centroid = surface
            .iter()
            .fold(Vector::zeros(), |a, s| a + s.point.coords)
            / surface.len() as f32;
        let clear: Vec<usize> = (0..surface.len()).filter(|i| surface[*i].clear).collect();
        let pool = if clear.is_empty() {
            (0..surface.len()).collect()
        } else {
            clear
        };
        // A requested grasp point picks the surface point nearest to it.
        let (anchor, from): (Vector<f32>, Vec<usize>) = match grasp {
            Some(g) => (Vector::new(g[0], g[1], g[2]), (0..surface.len()).collect()),
            None => (centroid, pool.clone()),
        };
        let nearest = *from
            .iter()
            .min_by(|a, b| {
                let da = (surface[**a].point.coords - anchor).norm_squared();
                let db = (surface[**b].point.coords - anchor).norm_squared();
                da.total_cmp(&db)
            })
            .expect("non-empty");
        let mut order = vec![nearest];
        for i in sample(
            &mut rng,
            pool.len(),
            self.cfg.grasp_candidates.min(pool.len()),
        )
        .into_iter()
        {
            if pool[i] != nearest && order.len() < self.cfg.grasp_candidates {
                order.push(pool[i]);
            }
        }

        let mut ep = Episode {
            seed,
            world,
            arm,
            objects,
            colliders,
            target,
            q: HOME,
            suction: None,
            suction_lost: false,
            heightmap: Arc::from(Vec::new()),
            grasp_xy: [0.0; 2],
            history: VecDeque::with_capacity(EE_HISTORY),
            path: vec![0.0; pile_objects.len()],
            max_speed: vec![0.0; pile_objects.len()],
            path_by_share: vec![[0.0; 3]; pile_objects.len()],
            peak_share: vec![0; pile_objects.len()],
            prev: Vec::new(),
            t: 0,
            invalid: 0,
            done: false,
            target_out: false,
            episode_return: 0.0,
            start_steps: 0,
            pose_rows: (Vec::new(), Vec::new()),
            phase: Phase::Extraction,
            log: Vec::new(),
            scan_before,
            change: Default::default(),
            obs: Observation {
                heightmap: Arc::from(Vec::new()),
                objects: Vec::new(),
                object_mask: Vec::new(),
                ee_history: Vec::new(),
                num_classes: set.len(),
                grasp_xy: [0.0; 2],
            },
        };

        // Suction leaves the yaw about the tool axis free: try a few, so the
        // wrist's offset can swing away from tall neighbours.
        const YAWS: [f64; 8] = [0.0, 1.0, -1.0, 2.0, -2.0, 3.0, -3.0, 4.0];
        let mut chosen = None;
        'candidates: for &i in &order {
            let s = surface[i];
            let n = s.normal.cast::<f64>();
            let p = s.point.coords.cast::<f64>();
            for yaw in YAWS {
                let rot = minimal_rotation(&Vector3::z(), &n)
                    * self.down
                    * UnitQuaternion::from_axis_angle(
                        &Vector3::z_axis(),
                        yaw * std::f64::consts::FRAC_PI_4,
                    );
                let pre = Isometry3::from_parts(
                    Translation3::from(p + n * self.cfg.approach_distance as f64),
                    rot,
                );
                let Some(q_pre) = self.panda.ik_with_restarts(&pre, &HOME, &self.ik) else {
                    continue;
                };
                if ep.arm_collides(&self.panda, &q_pre, false) {
                    continue;
                }
                let grasp = Isometry3::from_parts(Translation3::from(p), rot);
                let Some(q_grasp) = self.panda.ik(&grasp, &q_pre, &self.ik) else {
                    continue;
                };
                if ep.arm_collides(&self.panda, &q_grasp, true) {
                    continue;
                }
                chosen = Some((s, q_pre, n));
                break 'candidates;
            }
        }
        let Some((s, q_pre, n)) = chosen else {
            return Err(SimError::NoGrasp {
                seed,
                tried: order.len(),
            });
        };

        // The heightmap is captured once, before the grasp, centred at the grasp point.
        ep.grasp_xy = [s.point.x, s.point.y];
        ep.heightmap = Arc::from(match &perceived {
            Some(p) => p.heightmap(ep.grasp_xy, HEIGHTMAP_SIZE, HEIGHTMAP_RESOLUTION),
            None => render_heightmap(
                &ep.world,
                &ep.colliders,
                Some(target),
                ep.grasp_xy,
                HEIGHTMAP_SIZE,
                HEIGHTMAP_RESOLUTION,
            ),
        });

        // Pre-grasp, then approach along the tool axis until contact.
        ep.arm.set_joints(&mut ep.world, &self.panda, &q_pre, true);
        ep.q = q_pre;
        let start = self.panda.tool_pose(&q_pre);
        let step = 0.001;
        let max = ((self.cfg.approach_distance + 0.03) / step as f32) as usize;
        let mut touched = false;
        for k in 1..=max {
            let pos = start.translation.vector - n * (step * k as f64);
            let pose = Isometry3::from_parts(Translation3::from(pos), start.rotation);
            let Some(q) = self.panda.ik(&pose, &ep.q, &self.ik) else {
                break;
            };
            ep.arm.set_joints(&mut ep.world, &self.panda, &q, false);
            ep.q = q;
            ep.world.step();
            if ep.tool_target_distance() < 0.001 {
                touched = true;
                break;
            }
        }
        if !touched {
            return Err(SimError::NoGrasp {
                seed,
                tried: order.len(),
            });
        }
        ep.log.push(Waypoint {
            phase: Phase::PreGrasp,
            q: q_pre,
        });
        ep.log.push(Waypoint {
            phase: Phase::Grasp,
            q: ep.q,
        });

        // Suction: a fixed joint between link 7 (which carries the tool) and the target.
        let link7 = ep.arm.links[6];
        let tb = ep.objects[target].body;
        let rel = ep.world.bodies[link7]
            .position()
            .inv_mul(ep.world.bodies[tb].position());
        let joint = FixedJointBuilder::new()
            .local_frame1(rel)
            .local_frame2(Isometry::identity())
            .contacts_enabled(false);
        ep.suction = Some(ep.world.impulse_joints.insert(link7, tb, joint, true));
        // The suction is the episode's only impulse joint (the arm is
        // kinematic), so the world's joint softness is the suction's.
        if self.cfg.suction_stiffness == SuctionStiffness::Contact {
            let p = &mut ep.world.params;
            p.joint_natural_frequency = p.contact_natural_frequency;
            p.joint_damping_ratio = p.contact_damping_ratio;
        }
        // A held target never sleeps. rapier puts a body to sleep after 2 s
        // below 0.4 m/s, and a joint to a kinematic link does not wake it:
        // slow arm motions used to leave the target behind, asleep in
        // mid-air (96 of Heuristic's 600 test episodes until 2026-12-23).
        *ep.world.bodies[tb].activation_mut() = RigidBodyActivation::cannot_sleep();
        ep.world.bodies[tb].wake_up(true);

        ep.prev = ep
            .objects
            .iter()
            .map(|o| *ep.world.bodies[o.body].translation())
            .collect();
        ep.start_steps = ep.world.steps;
        // As in the reference code: zero rows, then the pose at the grasp.
        for _ in 1..EE_HISTORY {
            ep.history.push_back([0.0; 7]);
        }
        ep.history.push_back(ee_pose_row(
            &to_f32(&self.panda.tool_pose(&ep.q)),
            ep.grasp_xy,
        ));
        // The pose observation, estimated once with the target grasped;
        // noise and misses are drawn here and nowhere else.
        ep.pose_rows = match &perceived {
            Some(p) => p.pose_rows(ep.grasp_xy, set.len()),
            None => ep.estimate_poses(noise, &mut noise_rng),
        };
        ep.refresh_observation();
        Ok(ep)
    }
}

impl Environment for PickingEnv {
    fn num_actions(&self) -> usize {
        self.actions.len()
    }

    fn reset(&mut self, pile_seed: u64) -> Result<Observation> {
        self.episode = None;
        let ep = self.start_episode(pile_seed)?;
        let obs = ep.obs.clone();
        self.episode = Some(ep);
        Ok(obs)
    }

    fn action_valid(&self, action: usize) -> Result<bool> {
        let ep = self
            .episode
            .as_ref()
            .ok_or(SimError::EpisodeState("action_valid before reset"))?;
        if ep.done {
            return Ok(false);
        }
        let a = self.actions.decode(action)?;
        Ok(self.solve_action(ep, &a).is_some())
    }

    fn step(&mut self, action: usize) -> Result<StepOutcome> {
        let a = self.actions.decode(action)?;
        let ep = in_progress(self.episode.as_ref(), "step before reset")?;
        let solution = self.solve_action(ep, &a);
        let cfg = self.cfg.clone();
        let panda = self.panda.clone();
        let ik = self.ik;
        let ep = self.episode.as_mut().expect("checked above");
        let Some(q) = solution else {
            ep.invalid += 1;
            return Ok(StepOutcome {
                valid: false,
                reward: 0.0,
                done: false,
                observation: ep.obs.clone(),
            });
        };
        let before = ep.non_target_path();
        let held = ep.move_joints(&panda, &q, &cfg)?;
        ep.t += 1;
        let row = ee_pose_row(&to_f32(&panda.tool_pose(&ep.q)), ep.grasp_xy);
        ep.history.pop_front();
        ep.history.push_back(row);
        let mut bonus = 0.0;
        if !held {
            ep.end_dropped()?;
        } else if a.terminate || ep.t >= cfg.episode_steps {
            ep.finish(&panda, &ik, &cfg, Finish::LiftThenHome)?;
        }
        if ep.suction_lost {
            bonus = -cfg.drop_penalty;
        } else if ep.done && cfg.action_set == ActionSetKind::Reference {
            bonus = cfg.terminate_bonus;
        }
        if ep.done {
            bonus -= ep.velocity_term(&cfg);
        }
        let reward = -(ep.non_target_path() - before) + bonus;
        ep.episode_return += reward;
        ep.refresh_observation();
        Ok(StepOutcome {
            valid: true,
            reward,
            done: ep.done,
            observation: ep.obs.clone(),
        })
    }

    fn observation(&self) -> Option<&Observation> {
        self.episode.as_ref().map(|e| &e.obs)
    }

    fn episode_info(&self) -> Option<EpisodeInfo> {
        self.episode.as_ref().map(Episode::info)
    }
}

impl Episode {
    /// Sum of a per-object quantity over the non-target objects, in object order.
    fn non_target_sum(&self, per_object: &[f32]) -> f32 {
        per_object
            .iter()
            .enumerate()
            .filter(|(i, _)| *i != self.target)
            .map(|(_, v)| *v)
            .sum()
    }

    /// Path length of the non-target objects so far ([`EpisodeInfo::translation`]).
    fn non_target_path(&self) -> f32 {
        self.non_target_sum(&self.path)
    }

    /// Sum over non-target objects of their peak speed so far
    /// ([`EpisodeInfo::velocity`]).
    fn non_target_velocity(&self) -> f32 {
        self.non_target_sum(&self.max_speed)
    }

    fn info(&self) -> EpisodeInfo {
        EpisodeInfo {
            seed: self.seed,
            target: self.target,
            target_class: self.objects[self.target].class,
            steps: self.t,
            invalid_actions: self.invalid,
            done: self.done,
            translation: self.non_target_path(),
            velocity: self.non_target_velocity(),
            target_out: self.target_out,
            suction_lost: self.suction_lost,
            episode_return: self.episode_return,
            physics_steps: self.world.steps - self.start_steps,
            planner_fallback: false,
            heightmap_change_area: self.change.area as f32,
            heightmap_change_volume: self.change.volume as f32,
            by_phase: self.motion_shares(),
        }
    }

    /// The velocity term of the last step's reward
    /// ([`EnvConfig::velocity_reward`]; 0 when off).
    fn velocity_term(&self, cfg: &EnvConfig) -> f32 {
        if cfg.velocity_reward == 0.0 {
            return 0.0;
        }
        cfg.velocity_reward * self.non_target_velocity()
    }

    /// [`EpisodeInfo::by_phase`] so far.
    fn motion_shares(&self) -> MotionShares {
        let mut parts = [PhaseShare::default(); 3];
        for i in (0..self.objects.len()).filter(|i| *i != self.target) {
            for (k, part) in parts.iter_mut().enumerate() {
                part.translation += self.path_by_share[i][k];
            }
            parts[self.peak_share[i]].velocity += self.max_speed[i];
        }
        let [extraction, lift, home] = parts;
        MotionShares {
            extraction,
            lift,
            home,
        }
    }

    /// One physics step of bookkeeping: path lengths, peak speeds, suction force.
    fn track(&mut self, cfg: &EnvConfig) {
        let share = self.phase.share();
        for (i, o) in self.objects.iter().enumerate() {
            let b = &self.world.bodies[o.body];
            let p = *b.translation();
            let d = (p - self.prev[i]).norm();
            self.path[i] += d;
            self.path_by_share[i][share] += d;
            self.prev[i] = p;
            let speed = b.linvel().norm();
            if speed > self.max_speed[i] {
                self.max_speed[i] = speed;
                self.peak_share[i] = share;
            }
        }
        if let (Some(j), Some(limit)) = (self.suction, cfg.suction_max_force) {
            let force = self
                .world
                .impulse_joints
                .get(j)
                .map_or(0.0, |j| j.impulses.fixed_rows::<3>(0).norm() / DT);
            if force > limit {
                self.world.impulse_joints.remove(j, true);
                self.suction = None;
                self.suction_lost = true;
            }
        }
    }

    /// Joint interpolation to `q` at `cfg.joint_step` rad per physics step
    /// (in the norm `cfg.joint_speed_norm`).
    /// Returns false when the (breaking) suction let go on the way: the
    /// motion stops at that physics step. Errors: the motion needs more
    /// than `cfg.motion_timeout_steps` physics steps (nothing moved).
    fn move_joints(&mut self, panda: &Panda, q: &Joints, cfg: &EnvConfig) -> Result<bool> {
        let delta: Vec<f64> = q.iter().zip(&self.q).map(|(a, b)| a - b).collect();
        let n = cfg.joint_speed_norm.steps(&delta, cfg.joint_step);
        if n > cfg.motion_timeout_steps {
            return Err(SimError::MotionTimeout {
                needed: n,
                limit: cfg.motion_timeout_steps,
            });
        }
        self.log.push(Waypoint {
            phase: self.phase,
            q: *q,
        });
        let start = self.q;
        for k in 1..=n {
            let f = k as f64 / n as f64;
            let mut qk = start;
            for i in 0..qk.len() {
                qk[i] += delta[i] * f;
            }
            self.arm.set_joints(&mut self.world, panda, &qk, false);
            self.world.step();
            self.track(cfg);
            if self.suction_lost {
                self.q = qk;
                return Ok(false);
            }
        }
        self.q = *q;
        Ok(true)
    }

    /// Whether the target's bottom is more than `margin` above every other object's top.
    fn target_clear(&self, margin: f32) -> bool {
        let bottom = self.world.colliders[self.colliders[self.target]]
            .compute_aabb()
            .mins
            .z;
        let top = self
            .colliders
            .iter()
            .enumerate()
            .filter(|(i, _)| *i != self.target)
            .map(|(_, h)| self.world.colliders[*h].compute_aabb().maxs.z)
            .fold(0.0f32, f32::max);
        bottom > top + margin
    }

    /// The end motion `how` (see [`Finish`]), then the outcome.
    fn finish(&mut self, panda: &Panda, ik: &IkParams, cfg: &EnvConfig, how: Finish) -> Result<()> {
        let raises = match how {
            Finish::DirectHome => Vec::new(),
            Finish::LiftThenHome => lift_waypoints(panda, ik, &self.q, cfg, cfg.lift_moves, true),
            Finish::StraightUpThenHome => {
                lift_waypoints(panda, ik, &self.q, cfg, HEURISTIC_RAISES, false)
            }
        };
        self.phase = Phase::Lift;
        for q in &raises {
            if !self.move_joints(panda, q, cfg)? {
                return self.end_dropped();
            }
        }
        self.end_at_home(panda, cfg)
    }

    /// The last motion of every episode: home, then whether the target is out.
    fn end_at_home(&mut self, panda: &Panda, cfg: &EnvConfig) -> Result<()> {
        self.phase = Phase::Home;
        if !self.move_joints(panda, &HOME, cfg)? {
            return self.end_dropped();
        }
        self.target_out = self.suction.is_some() && self.target_clear(0.0);
        self.end();
        Ok(())
    }

    /// Ends the episode where the target dropped: a failed extraction.
    fn end_dropped(&mut self) -> Result<()> {
        self.target_out = false;
        self.end();
        Ok(())
    }

    /// Marks the episode done and measures the heightmap change.
    fn end(&mut self) {
        self.done = true;
        let c = &CHANGE_SCAN;
        let others: Vec<ColliderHandle> = (0..self.colliders.len())
            .filter(|i| *i != self.target)
            .map(|i| self.colliders[i])
            .collect();
        let after = render_heightmap(&self.world, &others, None, c.centre, c.size, c.resolution);
        let n = c.size * c.size;
        let target: Vec<bool> = self.scan_before[n..].iter().map(|m| *m > 0.5).collect();
        self.change = mapping::metric::heightmap_difference(
            &self.scan_before[..n],
            &after[..n],
            &target,
            c.size,
            c.resolution as f64,
            c.dilate,
            c.threshold,
        );
    }

    fn tool_target_distance(&self) -> f32 {
        let tool = &self.world.colliders[self.arm.tool];
        let target = &self.world.colliders[self.colliders[self.target]];
        query::distance(
            tool.position(),
            tool.shape(),
            target.position(),
            target.shape(),
        )
        .unwrap_or(f32::MAX)
    }

    /// Whether the arm at `q` would intersect any object (the tool may touch
    /// the target when `tool_on_target` is set).
    fn arm_collides(&self, panda: &Panda, q: &Joints, tool_on_target: bool) -> bool {
        let frames = panda.frames(q);
        let obj_aabbs: Vec<Aabb> = self
            .colliders
            .iter()
            .map(|h| self.world.colliders[*h].compute_aabb())
            .collect();
        for &h in &self.arm.colliders {
            let co = &self.world.colliders[h];
            let Some(parent) = co.parent() else { continue };
            let body_pose = match self.arm.links.iter().position(|l| *l == parent) {
                Some(i) => to_f32(&frames[i]),
                None => *self.world.bodies[parent].position(),
            };
            let pose = body_pose
                * co.position_wrt_parent()
                    .copied()
                    .unwrap_or_else(Isometry::identity);
            let aabb = co.shape().compute_aabb(&pose);
            if aabb.mins.z < 0.0 && parent != self.arm.base {
                return true; // into the ground
            }
            for (k, oh) in self.colliders.iter().enumerate() {
                if tool_on_target && h == self.arm.tool && k == self.target {
                    continue;
                }
                if !aabb.intersects(&obj_aabbs[k]) {
                    continue;
                }
                let o = &self.world.colliders[*oh];
                if query::intersection_test(&pose, co.shape(), o.position(), o.shape())
                    .unwrap_or(true)
                {
                    return true;
                }
            }
        }
        false
    }

    /// The pose rows and mask of the objects as they are now, through the
    /// episode's noise (misses, then Gaussian noise drawn from `rng`).
    fn estimate_poses(
        &self,
        noise: Option<EpisodeNoise>,
        rng: &mut ChaCha8Rng,
    ) -> (Vec<f32>, Vec<bool>) {
        let states: Vec<ObjectState> = self
            .objects
            .iter()
            .map(|o| ObjectState {
                class: o.class,
                pose: *self.world.bodies[o.body].position(),
                visibility: o.visibility,
            })
            .collect();
        pose_observation(
            &states,
            self.target,
            self.grasp_xy,
            self.obs.num_classes,
            noise.map(|n| (n, rng)),
        )
    }

    /// The observation: reset heightmap and pose rows, current tool history.
    fn refresh_observation(&mut self) {
        self.obs = Observation {
            heightmap: self.heightmap.clone(),
            objects: self.pose_rows.0.clone(),
            object_mask: self.pose_rows.1.clone(),
            ee_history: self.history.iter().flatten().copied().collect(),
            num_classes: self.obs.num_classes,
            grasp_xy: self.grasp_xy,
        };
    }
}

/// Joint waypoints that raise the tool from `q` by `cfg.lift_step` up to
/// `moves` times (the target pose keeps rising when a raise has no IK
/// solution; that waypoint is skipped, as in the reference); with `until_high`,
/// it stops after the first raise that brings the tool above `cfg.lift_height`.
fn lift_waypoints(
    panda: &Panda,
    ik: &IkParams,
    q: &Joints,
    cfg: &EnvConfig,
    moves: usize,
    until_high: bool,
) -> Vec<Joints> {
    let mut pose = panda.tool_pose(q);
    let mut from = *q;
    let mut out = Vec::new();
    for _ in 0..moves {
        pose.translation.vector.z += cfg.lift_step as f64;
        if let Some(qk) = panda.ik(&pose, &from, ik) {
            out.push(qk);
            from = qk;
        }
        if until_high && pose.translation.vector.z > cfg.lift_height as f64 {
            break;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::ObjectSetSpec;

    #[test]
    fn the_lift_rises_above_half_a_metre_in_at_most_ten_raises() {
        let set = ObjectSetSpec::Ycb7.load().unwrap();
        let source = PileSource::Generate(set, PileConfig::default());
        let mut env = PickingEnv::new(source, EnvConfig::default()).unwrap();
        let cfg = env.config().clone();
        let (mut episodes, mut high) = (0, 0);
        for seed in 9000..9016 {
            if env.reset(seed).is_err() {
                continue;
            }
            episodes += 1;
            let q = env.joints().unwrap();
            let start = env.tool_pose().unwrap();
            let lift = lift_waypoints(&env.panda, &env.ik, &q, &cfg, cfg.lift_moves, true);
            assert!(!lift.is_empty() && lift.len() <= 10, "seed {seed}");
            // Each waypoint is a whole number of 5 cm raises above the start,
            // in the start's orientation.
            for w in &lift {
                let p = env.panda.tool_pose(w);
                let k = (p.translation.z - start.translation.z) / 0.05;
                assert!(
                    (k - k.round()).abs() < 0.01 && k.round() >= 1.0,
                    "seed {seed}: {k}"
                );
                assert!(p.rotation.angle_to(&start.rotation) < 2e-3);
                assert!((p.translation.x - start.translation.x).abs() < 2e-4);
            }
            let top = env.panda.tool_pose(lift.last().unwrap()).translation.z;
            if top > 0.5 {
                high += 1;
            } else {
                // Only where the grasp's tilt puts the raised pose out of reach.
                let mut above = start;
                above.translation.vector.z = top + 0.05;
                assert!(
                    env.panda
                        .ik_with_restarts(&above, lift.last().unwrap(), &env.ik)
                        .is_none(),
                    "seed {seed}: stopped at {top:.3} m though higher is reachable"
                );
            }
        }
        assert!(
            episodes >= 10 && high * 10 >= episodes * 8,
            "{high} of {episodes} above 0.5 m"
        );
        // The Heuristic's five raises, without the height stop.
        env.reset(9005).unwrap();
        let q = env.joints().unwrap();
        let five = lift_waypoints(&env.panda, &env.ik, &q, &cfg, HEURISTIC_RAISES, false);
        assert_eq!(five.len(), 5);
    }

    #[test]
    fn the_motion_shares_add_up_to_the_episode_metrics() {
        use crate::baselines::Baseline;
        let set = ObjectSetSpec::Ycb7.load().unwrap();
        let source = PileSource::Generate(set, PileConfig::default());
        let mut env = PickingEnv::new(source, EnvConfig::default()).unwrap();
        let close = |parts: f32, total: f32| (parts - total).abs() <= 1e-5 + 1e-4 * total;
        let (mut checked, mut moved) = (0, 0);
        for seed in 9000..9008 {
            for method in ["naive", "heuristic", "policy"] {
                let info = match method {
                    "naive" => Baseline::Naive.run(&mut env, seed),
                    "heuristic" => Baseline::Heuristic.run(&mut env, seed),
                    _ => env.reset(seed).and_then(|_| {
                        // Two feasible actions, then the reference's end motion.
                        let mut taken = 0;
                        for a in 0..env.num_actions() {
                            if taken == 2 {
                                break;
                            }
                            if env.action_valid(a)? {
                                taken += 1;
                                if env.step(a)?.done {
                                    return Ok(env.episode_info().expect("episode"));
                                }
                            }
                        }
                        env.finish(Finish::LiftThenHome)
                    }),
                };
                let Ok(info) = info else { continue };
                checked += 1;
                let p = info.by_phase;
                let tr = p.extraction.translation + p.lift.translation + p.home.translation;
                let ve = p.extraction.velocity + p.lift.velocity + p.home.velocity;
                assert!(
                    close(tr, info.translation),
                    "{method} {seed}: {tr} vs {}",
                    info.translation
                );
                assert!(
                    close(ve, info.velocity),
                    "{method} {seed}: {ve} vs {}",
                    info.velocity
                );
                match method {
                    // Naive only goes home; Heuristic's raises are lifts.
                    "naive" => assert_eq!((p.extraction, p.lift), Default::default()),
                    "heuristic" => assert_eq!(p.extraction, PhaseShare::default()),
                    _ => moved += usize::from(p.extraction.translation > 0.0),
                }
            }
        }
        assert!(
            checked >= 9 && moved >= 3,
            "{checked} episodes, {moved} moved during actions"
        );
    }

    #[test]
    fn the_velocity_reward_charges_the_episode_velocity_on_the_last_step() {
        let set = ObjectSetSpec::Ycb7.load().unwrap();
        let run = |weight: f32| {
            let source = PileSource::Generate(set.clone(), PileConfig::default());
            let cfg = EnvConfig {
                velocity_reward: weight,
                ..EnvConfig::default()
            };
            let mut env = PickingEnv::new(source, cfg).unwrap();
            for seed in 9000..9020 {
                if env.reset(seed).is_err() {
                    continue;
                }
                let mut rewards = Vec::new();
                'episode: loop {
                    for a in 0..env.num_actions() {
                        if env.action_valid(a).unwrap() {
                            let out = env.step(a).unwrap();
                            rewards.push(out.reward);
                            if out.done {
                                break 'episode;
                            }
                            continue 'episode;
                        }
                    }
                    panic!("seed {seed}: no feasible action");
                }
                return (rewards, env.episode_info().unwrap());
            }
            panic!("no pile with an episode");
        };
        let (plain, info) = run(0.0);
        let (charged, info2) = run(1.0);
        assert_eq!(info.velocity, info2.velocity, "the same episode");
        assert!(plain.len() >= 2 && plain.len() == charged.len());
        let last = plain.len() - 1;
        assert_eq!(
            plain[..last],
            charged[..last],
            "only the last step is charged"
        );
        assert!(info.velocity > 0.0);
        assert!((plain[last] - charged[last] - info.velocity).abs() < 1e-5);
        assert!((info.episode_return - info2.episode_return - info.velocity).abs() < 1e-4);
        let bad = EnvConfig {
            velocity_reward: -1.0,
            ..EnvConfig::default()
        };
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("velocity_reward"));
    }

    #[test]
    fn the_joint_speed_norm_sets_how_many_physics_steps_a_motion_takes() {
        // Away from whole numbers of steps: 0.3012 / 0.005 = 60.24, and
        // sqrt(7) x 0.3012 / 0.005 = 159.4.
        let seven = [0.3012; 7];
        assert_eq!(JointSpeedNorm::Max.steps(&seven, 0.005), 61);
        assert_eq!(JointSpeedNorm::L2.steps(&seven, 0.005), 160);
        let one = [0.0, 0.0, 0.0, -0.5012, 0.0, 0.0, 0.0];
        assert_eq!(JointSpeedNorm::Max.steps(&one, 0.005), 101);
        assert_eq!(JointSpeedNorm::L2.steps(&one, 0.005), 101);
        assert_eq!("l2".parse::<JointSpeedNorm>().unwrap(), JointSpeedNorm::L2);
        assert!("euclid".parse::<JointSpeedNorm>().is_err());

        // Naive's motion home from the grasp takes the norm's step count
        // (every physics step of the episode after the grasp is that motion).
        let set = ObjectSetSpec::Ycb7.load().unwrap();
        let mut checked = 0;
        for seed in 9000..9012 {
            let mut steps = Vec::new();
            for norm in [JointSpeedNorm::Max, JointSpeedNorm::L2] {
                let source = PileSource::Generate(set.clone(), PileConfig::default());
                let cfg = EnvConfig {
                    joint_speed_norm: norm,
                    ..EnvConfig::default()
                };
                let mut env = PickingEnv::new(source, cfg).unwrap();
                if env.reset(seed).is_err() {
                    break;
                }
                let q = env.joints().unwrap();
                let delta: Vec<f64> = HOME.iter().zip(&q).map(|(h, q)| h - q).collect();
                let info = env.finish(Finish::DirectHome).unwrap();
                assert_eq!(
                    info.physics_steps as usize,
                    norm.steps(&delta, 0.005),
                    "seed {seed}"
                );
                steps.push(info.physics_steps);
            }
            if let [max, l2] = steps[..] {
                checked += 1;
                // Several joints move on the way home: the reference's law is slower.
                assert!(
                    l2 > max && (l2 as f64) <= (max as f64) * 7f64.sqrt() + 1.0,
                    "seed {seed}"
                );
            }
        }
        assert!(checked >= 6, "{checked} piles with an episode");
    }

    #[test]
    fn a_missing_suction_limit_is_the_default_and_a_bad_one_is_refused() {
        assert_eq!(EnvConfig::default().suction_max_force, None);
        let bad = EnvConfig {
            suction_max_force: Some(-1.0),
            ..EnvConfig::default()
        };
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("suction_max_force"));
        let cfg: EnvConfig = serde_json::from_str(r#"{"suction_max_force": 300.0}"#).unwrap();
        assert_eq!(cfg.suction_max_force, Some(300.0));
    }
}
