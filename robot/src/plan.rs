//! Where the extraction comes from: the shipped policy in process, or a
//! `safepicking serve` over gRPC (Plan). Either way the result is the
//! policy's action sequence with its Q-values; [`joint_path`] then turns it
//! into the arm's joint waypoints by rolling it in the simulator on the
//! estimated scene with the configured arm's kinematics.

use std::path::Path;

use serde::Serialize;
use sim::env::{Phase, Waypoint};
use sim::objects::ObjectSet;
use sim::panda::Panda;
use sim::pile::PileConfig;
use sim::{EnvConfig, Environment, EpisodeInfo, Finish, PickingEnv, PileSource};

use crate::error::{Result, RobotError};
use crate::model::{isometry7, pose7};
use crate::scene::Scene;

/// One step of the policy's plan.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PlannedStep {
    /// Action index in the action set.
    pub action: usize,
    /// The relative tool motion it stands for: dx, dy, dz (m), rotation
    /// vector rx, ry, rz (rad), world axes at the tool.
    pub motion: [f32; 6],
    /// Its Q-value.
    pub q_value: f32,
    /// The tool pose after it (x, y, z, qx, qy, qz, qw), as the planner saw it.
    pub tool: [f64; 7],
}

/// The policy's plan for one scene.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PolicyPlan {
    pub steps: Vec<PlannedStep>,
    /// The parameter version (learner iteration) that chose it.
    pub version: u64,
    /// The checkpoint directory or server address.
    pub source: String,
    /// The network and action set, as "kind/action-set".
    pub model: String,
}

/// Chooses an extraction for a scene. Blocking.
pub trait Planner {
    /// The environment configuration plans are rolled in (its action set
    /// is the policy's).
    fn env_config(&self) -> EnvConfig;
    /// The policy's steps from `scene`.
    fn plan(&mut self, scene: &Scene, set: &ObjectSet, arm: &Panda) -> Result<PolicyPlan>;
}

/// A fresh environment on `scene` with the arm `arm`; returns it and the
/// first observation.
fn env_on(
    scene: &Scene,
    set: &ObjectSet,
    arm: &Panda,
    cfg: EnvConfig,
) -> Result<(PickingEnv, sim::Observation)> {
    let source = PileSource::Generate(set.clone(), PileConfig::default());
    let mut env = PickingEnv::new(source, cfg)?.with_arm(arm.clone());
    let obs = env.reset_scene(&scene.pile_objects(), scene.target, scene.grasp)?;
    Ok((env, obs))
}

/// The policy in this process: a learner checkpoint on the CPU.
pub struct LocalPlanner {
    net: qnet::QNet,
    version: u64,
    source: String,
}

impl LocalPlanner {
    /// Loads the newest complete checkpoint under `dir` (or `dir` itself).
    pub fn load(dir: &Path) -> Result<Self> {
        let (net, version) = policy::model::load_checkpoint(dir, tch::Device::Cpu)
            .map_err(|e| RobotError::Plan(e.to_string()))?;
        Ok(Self {
            net,
            version,
            source: dir.display().to_string(),
        })
    }
}

impl Planner for LocalPlanner {
    fn env_config(&self) -> EnvConfig {
        EnvConfig {
            action_set: self.net.config().action_set,
            ..EnvConfig::default()
        }
    }

    fn plan(&mut self, scene: &Scene, set: &ObjectSet, arm: &Panda) -> Result<PolicyPlan> {
        let cfg = *self.net.config();
        if cfg.num_classes != set.len() {
            return Err(RobotError::Plan(format!(
                "the policy knows {} classes, the object set {} has {}",
                cfg.num_classes,
                set.name(),
                set.len()
            )));
        }
        let (mut env, mut obs) = env_on(scene, set, arm, self.env_config())?;
        let mut steps = Vec::new();
        let episode = env.config().episode_steps;
        for _ in 0..episode {
            let q = self
                .net
                .q_values_one(&obs)
                .map_err(|e| RobotError::Plan(format!("inference: {e}")))?;
            let mut chosen = None;
            for a in qnet::policy::greedy_order(&q) {
                if env.action_valid(a)? {
                    chosen = Some(a);
                    break;
                }
            }
            let Some(a) = chosen else { break };
            let s = env.step(a)?;
            let act = env.action_set().decode(a)?;
            let [dx, dy, dz] = act.translation();
            let [rx, ry, rz] = act.rotation();
            steps.push(PlannedStep {
                action: a,
                motion: [
                    dx as f32, dy as f32, dz as f32, rx as f32, ry as f32, rz as f32,
                ],
                q_value: q[a],
                tool: pose7(&env.tool_pose().expect("episode started")),
            });
            obs = s.observation;
            if s.done {
                break;
            }
        }
        Ok(PolicyPlan {
            steps,
            version: self.version,
            source: self.source.clone(),
            model: format!("{}/{}", cfg.kind, cfg.action_set),
        })
    }
}

/// A policy server's Plan over gRPC.
pub struct GrpcPlanner {
    client: policy::client::PolicyClient,
    address: String,
    action_set: sim::actions::ActionSetKind,
    model: String,
}

impl GrpcPlanner {
    /// Connects to `address` and checks that the server plans with `set`'s
    /// classes. `token`: its bearer token, if it wants one.
    pub fn connect(address: &str, token: Option<String>, set: &ObjectSet) -> Result<Self> {
        let rpc = |e: policy::PolicyError| RobotError::Plan(format!("{address}: {e}"));
        let mut client =
            policy::client::PolicyClient::connect(address, token, None).map_err(rpc)?;
        let info = client.info().map_err(rpc)?;
        let names: Vec<&str> = set.classes().iter().map(|c| c.name.as_str()).collect();
        if info.classes != names {
            return Err(RobotError::Plan(format!(
                "{address} plans with classes {:?}, this robot's object set {} has {names:?}",
                info.classes,
                set.name()
            )));
        }
        let action_set = info
            .action_set
            .parse()
            .map_err(|e| RobotError::Plan(format!("{address}: action set: {e}")))?;
        Ok(Self {
            client,
            address: address.to_string(),
            action_set,
            model: format!("{}/{}", info.model, info.action_set),
        })
    }
}

impl Planner for GrpcPlanner {
    fn env_config(&self) -> EnvConfig {
        EnvConfig {
            action_set: self.action_set,
            ..EnvConfig::default()
        }
    }

    fn plan(&mut self, scene: &Scene, set: &ObjectSet, arm: &Panda) -> Result<PolicyPlan> {
        use proto::policy as pb;
        // The server grasps the surface point nearest the one asked for:
        // ask for the one this robot's simulator picks.
        let (env, _) = env_on(scene, set, arm, self.env_config())?;
        let g = env.tool_pose().expect("episode started").translation.vector;
        let request = pb::PlanRequest {
            objects: scene
                .objects
                .iter()
                .map(|o| pb::PlanObject {
                    class_index: o.class as u32,
                    pose: Some(pb::Pose {
                        x: o.pose[0] as f64,
                        y: o.pose[1] as f64,
                        z: o.pose[2] as f64,
                        qx: o.pose[3] as f64,
                        qy: o.pose[4] as f64,
                        qz: o.pose[5] as f64,
                        qw: o.pose[6] as f64,
                    }),
                })
                .collect(),
            target: scene.target as u32,
            grasp_x: g.x,
            grasp_y: g.y,
            grasp_z: g.z,
            max_steps: 0,
        };
        let r = self
            .client
            .plan(request)
            .map_err(|e| RobotError::Plan(format!("{}: {e}", self.address)))?;
        let set_actions = env.action_set();
        let mut steps = Vec::new();
        for s in &r.steps {
            let a = s.action as usize;
            let act = set_actions.decode(a)?;
            let [dx, dy, dz] = act.translation();
            let [rx, ry, rz] = act.rotation();
            let t = s.tool.unwrap_or_default();
            steps.push(PlannedStep {
                action: a,
                motion: [
                    dx as f32, dy as f32, dz as f32, rx as f32, ry as f32, rz as f32,
                ],
                q_value: s.q_value,
                tool: [t.x, t.y, t.z, t.qx, t.qy, t.qz, t.qw],
            });
        }
        Ok(PolicyPlan {
            steps,
            version: r.version,
            source: self.address.clone(),
            model: self.model.clone(),
        })
    }
}

/// The plan as joint motion, and what the simulator predicts it does to
/// the estimated scene.
#[derive(Clone, Debug, Serialize)]
pub struct JointPlan {
    /// Pre-grasp, grasp, one per step, the lift and home (see
    /// [`PickingEnv::joint_log`]).
    pub waypoints: Vec<Waypoint>,
    /// The simulated episode on the estimated scene: translation and speed
    /// of the other objects, whether the target came out, the heightmap
    /// change.
    pub predicted: EpisodeInfo,
}

/// How far (m, rad) a replayed step's tool pose may be from the planner's.
const TOOL_TOLERANCE: (f64, f64) = (2e-3, 0.02);

/// Rolls `plan` in the simulator on `scene` with the arm `arm`: every step
/// must be feasible and land where the planner said (within 2 mm and
/// 0.02 rad, which catches a planner with another object set or arm); the
/// episode then ends as the policy's do (lift, then home).
pub fn joint_path(
    scene: &Scene,
    set: &ObjectSet,
    arm: &Panda,
    cfg: EnvConfig,
    plan: &PolicyPlan,
) -> Result<JointPlan> {
    let (mut env, _) = env_on(scene, set, arm, cfg)?;
    let mut done = false;
    for (k, s) in plan.steps.iter().enumerate() {
        if done {
            return Err(RobotError::Plan(format!(
                "step {k}: the episode already ended after {k} steps"
            )));
        }
        let out = env.step(s.action)?;
        if !out.valid {
            return Err(RobotError::Plan(format!(
                "step {k}: action {} has no IK solution for this arm",
                s.action
            )));
        }
        let tool = env.tool_pose().expect("episode started");
        let want = isometry7(&s.tool);
        let dp = (tool.translation.vector - want.translation.vector).norm();
        let dr = tool.rotation.angle_to(&want.rotation);
        if dp > TOOL_TOLERANCE.0 || dr > TOOL_TOLERANCE.1 {
            return Err(RobotError::Plan(format!(
                "step {k}: the planner's tool pose is {dp:.4} m / {dr:.3} rad from this robot's \
                 (another object set, arm or grasp?)"
            )));
        }
        done = out.done;
    }
    let predicted = if done {
        env.episode_info().expect("episode started")
    } else {
        env.finish(Finish::LiftThenHome)?
    };
    let waypoints = env.joint_log().expect("episode started").to_vec();
    debug_assert!(waypoints.first().map(|w| w.phase) == Some(Phase::PreGrasp));
    Ok(JointPlan {
        waypoints,
        predicted,
    })
}
