//! The gRPC policy service: Act (batched inference), Plan (the greedy policy
//! rolled in the simulator from given poses) and Info.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use proto::policy as pb;
use proto::policy::policy_server::{Policy, PolicyServer};
use sim::actions::{ActionSet, ActionSetKind};
use sim::objects::ObjectSet;
use sim::pile::{PileConfig, PileObject};
use sim::{EnvConfig, Environment, PickingEnv, PileSource};
use svc::grpc::TlsIdentity;
use tokio::net::TcpListener;
use tonic::{Request, Response, Status};

use crate::error::{PolicyError, Result};
use crate::model::{Job, Worker};

/// Server settings.
#[derive(Clone)]
pub struct PolicyConfig {
    /// When set, every call must carry `authorization: Bearer <token>`.
    pub token: Option<String>,
    pub tls: Option<TlsIdentity>,
    /// Largest accepted request (bytes).
    pub max_message_bytes: usize,
    /// The simulator's objects and settings for Plan (its action set is
    /// taken from the model).
    pub objects: ObjectSet,
    pub env: EnvConfig,
    /// Longest a Plan may run (a call's own shorter deadline also stops it).
    pub plan_time_limit: Duration,
}

/// Default of [`PolicyConfig::plan_time_limit`]: generous for the paper's
/// 5-step plans over 8 objects, a bound for scenes that would take far longer.
pub const DEFAULT_PLAN_TIME_LIMIT: Duration = Duration::from_secs(10);

/// Sets a flag when dropped: the async Plan handler holds one, so that the
/// simulation on its blocking thread stops when tonic drops the call (the
/// client cancelled, disconnected or passed its deadline).
struct CancelOnDrop(Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// The service over one inference worker.
#[derive(Clone)]
pub struct PolicyService {
    worker: Worker,
    cfg: Arc<PolicyConfig>,
    paper: Arc<ActionSet>,
    reference: Arc<ActionSet>,
}

/// Most objects a Plan request may carry (the network reads 8 rows; the
/// simulator's cost grows with every object).
pub const MAX_PLAN_OBJECTS: usize = 32;
/// Half-size of the workspace box that object positions must lie in (m, base frame).
pub const WORKSPACE_M: f64 = 2.0;
/// Farthest a Plan's grasp point may be from the target's origin (m): the
/// largest SafePicking object is 0.25 m long.
pub const MAX_GRASP_DISTANCE_M: f64 = 0.3;
/// Largest height (m) or position coordinate an observation may hold: far
/// beyond any pile, well inside what the network computes with.
pub const MAX_OBSERVED_M: f32 = 10.0;

/// Refuses observations whose values no pile gives and that make the
/// network's output meaningless: heights or positions beyond
/// [`MAX_OBSERVED_M`], quaternion parts beyond 2 in size, and, for networks
/// that read poses, no object at all.
pub fn check_physical(o: &sim::Observation, reads_poses: bool) -> Result<()> {
    let bad = |field: &'static str, msg: String| Err(PolicyError::invalid(field, msg));
    let pixels = o.heightmap.len() / 2;
    if let Some(h) = o.heightmap[..pixels]
        .iter()
        .find(|h| h.abs() > MAX_OBSERVED_M)
    {
        return bad(
            "heights",
            format!("a height of {h} m: heights must be within +-{MAX_OBSERVED_M} m"),
        );
    }
    if o.grasp_xy.iter().any(|v| v.abs() > MAX_OBSERVED_M) {
        return bad(
            "grasp_xy",
            format!("{:?} m is outside +-{MAX_OBSERVED_M} m", o.grasp_xy),
        );
    }
    // A pose: position (3) then quaternion (4).
    let pose_ok = |p: &[f32]| {
        p[..3].iter().all(|v| v.abs() <= MAX_OBSERVED_M) && p[3..].iter().all(|v| v.abs() <= 2.0)
    };
    let rows = o
        .objects
        .chunks(o.object_row_len())
        .map(|r| &r[1 + o.num_classes..]);
    let history = o.ee_history.chunks(sim::observation::POSE_DIM);
    for (field, mut poses) in [
        (
            "objects",
            Box::new(rows) as Box<dyn Iterator<Item = &[f32]>>,
        ),
        ("ee_history", Box::new(history)),
    ] {
        if let Some(k) = poses.position(|p| !pose_ok(p)) {
            return bad(
                field,
                format!(
                    "row {k}: position beyond +-{MAX_OBSERVED_M} m or quaternion parts beyond 2"
                ),
            );
        }
    }
    if reads_poses && !o.object_mask.iter().any(|m| *m) {
        return bad(
            "object_mask",
            "no object: this network reads the object poses and needs at least one".into(),
        );
    }
    Ok(())
}

fn motion(set: &ActionSet, action: usize) -> Result<(pb::Motion, bool)> {
    let a = set
        .decode(action)
        .map_err(|e| PolicyError::Plan(e.to_string()))?;
    let [x, y, z] = a.translation();
    let [rx, ry, rz] = a.rotation();
    Ok((
        pb::Motion {
            x,
            y,
            z,
            rx,
            ry,
            rz,
        },
        a.terminate,
    ))
}

fn pose(p: &nalgebra::Isometry3<f64>) -> pb::Pose {
    let q = p.rotation.coords;
    pb::Pose {
        x: p.translation.x,
        y: p.translation.y,
        z: p.translation.z,
        qx: q.x,
        qy: q.y,
        qz: q.z,
        qw: q.w,
    }
}

/// The highest-valued action among `valid` (all when empty).
pub fn best_action(q: &[f32], valid: &[u32]) -> usize {
    let better = |a: usize, b: usize| q[a] > q[b] || (q[a] == q[b] && a < b);
    let mut best: Option<usize> = None;
    let mut consider = |a: usize| {
        if best.is_none_or(|b| better(a, b)) {
            best = Some(a);
        }
    };
    if valid.is_empty() {
        (0..q.len()).for_each(&mut consider);
    } else {
        valid.iter().for_each(|a| consider(*a as usize));
    }
    best.unwrap_or(0)
}

impl PolicyService {
    pub fn new(worker: Worker, cfg: PolicyConfig) -> Self {
        Self {
            worker,
            cfg: Arc::new(cfg),
            paper: Arc::new(ActionSet::new(ActionSetKind::Paper)),
            reference: Arc::new(ActionSet::new(ActionSetKind::Reference)),
        }
    }

    fn actions(&self, kind: ActionSetKind) -> &ActionSet {
        match kind {
            ActionSetKind::Paper => &self.paper,
            ActionSetKind::Reference => &self.reference,
        }
    }

    /// Checks an observation for the current model and converts it: shapes,
    /// finite values, and values a pile can have (see [`check_physical`]).
    fn observation(
        &self,
        o: Option<proto::replay::Observation>,
        num_classes: usize,
        reads_poses: bool,
    ) -> Result<sim::Observation> {
        let o = o.ok_or_else(|| PolicyError::invalid("observation", "missing"))?;
        let invalid = |e: replay::ReplayError| match e {
            replay::ReplayError::Invalid { what, msg } => PolicyError::Invalid { field: what, msg },
            other => PolicyError::invalid("observation", other.to_string()),
        };
        let packed =
            replay::grpc::convert::observation_from_proto(o, "observation").map_err(invalid)?;
        packed.check(num_classes, "observation").map_err(invalid)?;
        let obs = packed.unpack();
        check_physical(&obs, reads_poses)?;
        Ok(obs)
    }

    async fn q_values(&self, obs: sim::Observation) -> Result<(Vec<f32>, u64)> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        self.worker.submit(Job { obs, reply: tx })?;
        rx.await.map_err(|_| PolicyError::Stopped)?
    }

    async fn act_inner(&self, r: pb::ActRequest) -> Result<pb::ActResponse> {
        let info = self.worker.info();
        let net = info.net.ok_or(PolicyError::NoParameters)?;
        let reads_poses = net.kind != qnet::ModelKind::Conv;
        let obs = self.observation(r.observation, net.num_classes, reads_poses)?;
        if let Some(a) = r
            .valid_actions
            .iter()
            .find(|a| **a as usize >= info.num_actions)
        {
            return Err(PolicyError::invalid(
                "valid_actions",
                format!(
                    "action {a} is out of range: the model ({} actions, {} set) has 0..{}",
                    info.num_actions, net.action_set, info.num_actions
                ),
            ));
        }
        let (q, version) = self.q_values(obs).await?;
        if q.iter().any(|v| !v.is_finite()) {
            return Err(PolicyError::invalid(
                "observation",
                "the network's Q-values are not finite for this observation",
            ));
        }
        let action = best_action(&q, &r.valid_actions);
        let (m, terminate) = motion(self.actions(net.action_set), action)?;
        Ok(pb::ActResponse {
            action: action as u32,
            motion: Some(m),
            terminate,
            q_values: if r.return_q_values { q } else { Vec::new() },
            version,
        })
    }

    fn scene(&self, r: &pb::PlanRequest) -> Result<(Vec<PileObject>, usize, [f32; 3])> {
        let n = self.cfg.objects.len();
        if r.objects.len() > MAX_PLAN_OBJECTS {
            return Err(PolicyError::invalid(
                "objects",
                format!(
                    "{} objects: a plan takes at most {MAX_PLAN_OBJECTS} (piles have 8)",
                    r.objects.len()
                ),
            ));
        }
        let mut objects = Vec::with_capacity(r.objects.len());
        for (i, o) in r.objects.iter().enumerate() {
            if o.class_index as usize >= n {
                return Err(PolicyError::invalid(
                    "objects",
                    format!("object {i}: class_index {} >= {n} classes", o.class_index),
                ));
            }
            let p = o
                .pose
                .as_ref()
                .ok_or_else(|| PolicyError::invalid("objects", format!("object {i}: no pose")))?;
            let v = [p.x, p.y, p.z, p.qx, p.qy, p.qz, p.qw];
            let qn = (p.qx * p.qx + p.qy * p.qy + p.qz * p.qz + p.qw * p.qw).sqrt();
            if v.iter().any(|x| !x.is_finite()) || qn < 1e-6 {
                return Err(PolicyError::invalid(
                    "objects",
                    format!("object {i}: pose must be finite with a non-zero quaternion"),
                ));
            }
            if p.x.abs() > WORKSPACE_M
                || p.y.abs() > WORKSPACE_M
                || !(-0.1..=WORKSPACE_M).contains(&p.z)
            {
                return Err(PolicyError::invalid(
                    "objects",
                    format!(
                        "object {i}: position ({:.3}, {:.3}, {:.3}) m is outside the robot's workspace (|x|, |y| <= {WORKSPACE_M} m, -0.1 <= z <= {WORKSPACE_M} m, base frame)",
                        p.x, p.y, p.z
                    ),
                ));
            }
            objects.push(PileObject {
                class: o.class_index as u16,
                position: [p.x as f32, p.y as f32, p.z as f32],
                rotation: [p.qx as f32, p.qy as f32, p.qz as f32, p.qw as f32],
                visibility: 1.0,
            });
        }
        if objects.is_empty() {
            return Err(PolicyError::invalid("objects", "no objects"));
        }
        if r.target as usize >= objects.len() {
            return Err(PolicyError::invalid(
                "target",
                format!("{} is not one of the {} objects", r.target, objects.len()),
            ));
        }
        let g = [r.grasp_x, r.grasp_y, r.grasp_z];
        if g.iter().any(|x| !x.is_finite()) {
            return Err(PolicyError::invalid("grasp", "must be finite"));
        }
        let t = objects[r.target as usize].position;
        let d = ((g[0] - t[0] as f64).powi(2)
            + (g[1] - t[1] as f64).powi(2)
            + (g[2] - t[2] as f64).powi(2))
        .sqrt();
        if d > MAX_GRASP_DISTANCE_M {
            return Err(PolicyError::invalid(
                "grasp",
                format!(
                    "{d:.3} m from the target's origin: a grasp point on the target is within {MAX_GRASP_DISTANCE_M} m of it"
                ),
            ));
        }
        Ok((objects, r.target as usize, g.map(|x| x as f32)))
    }

    /// Rolls the greedy policy (best action with an IK solution) from the
    /// scene of `r`. Blocking: runs the simulator and waits for inference.
    /// Stops with [`PolicyError::Cancelled`] once `cancelled` is set and with
    /// [`PolicyError::PlanTimeLimit`] past the time limit (looked at before
    /// every step, so it overruns by at most one step).
    fn plan_blocking(
        &self,
        r: pb::PlanRequest,
        cancelled: &AtomicBool,
    ) -> Result<pb::PlanResponse> {
        let started = Instant::now();
        let limit = self.cfg.plan_time_limit;
        let check = |steps: usize| -> Result<()> {
            if cancelled.load(Ordering::Relaxed) {
                return Err(PolicyError::Cancelled);
            }
            if started.elapsed() > limit {
                return Err(PolicyError::PlanTimeLimit {
                    steps,
                    secs: started.elapsed().as_secs_f64(),
                    limit_s: limit.as_secs_f64(),
                });
            }
            Ok(())
        };
        let info = self.worker.info();
        let net = info.net.ok_or(PolicyError::NoParameters)?;
        if net.num_classes != self.cfg.objects.len() {
            return Err(PolicyError::Plan(format!(
                "the model knows {} classes, the server's object set {} has {}",
                net.num_classes,
                self.cfg.objects.name(),
                self.cfg.objects.len()
            )));
        }
        let (objects, target, grasp) = self.scene(&r)?;
        let cfg = EnvConfig {
            action_set: net.action_set,
            ..self.cfg.env.clone()
        };
        let steps = if r.max_steps == 0 {
            cfg.episode_steps
        } else {
            r.max_steps as usize
        };
        let source = PileSource::Generate(self.cfg.objects.clone(), PileConfig::default());
        let plan_err = |e: sim::SimError| PolicyError::Plan(e.to_string());
        let mut env = PickingEnv::new(source, cfg).map_err(plan_err)?;
        let mut obs = env
            .reset_scene(&objects, target, Some(grasp))
            .map_err(plan_err)?;
        let start = env.tool_pose().map(|p| pose(&p));
        let set = ActionSet::new(net.action_set);
        let mut out = Vec::new();
        let mut version = info.version;
        for _ in 0..steps {
            check(out.len())?;
            let (tx, rx) = tokio::sync::oneshot::channel();
            self.worker.submit(Job { obs, reply: tx })?;
            let (q, v) = rx.blocking_recv().map_err(|_| PolicyError::Stopped)??;
            version = v;
            let mut chosen = None;
            for a in qnet::policy::greedy_order(&q) {
                if env.action_valid(a).map_err(plan_err)? {
                    chosen = Some(a);
                    break;
                }
            }
            let Some(a) = chosen else { break };
            let s = env.step(a).map_err(plan_err)?;
            let (m, _) = motion(&set, a)?;
            out.push(pb::PlanStep {
                action: a as u32,
                motion: Some(m),
                tool: env.tool_pose().map(|p| pose(&p)),
                q_value: q[a],
            });
            obs = s.observation;
            if s.done {
                break;
            }
        }
        let translation = env.episode_info().map_or(0.0, |i| i.translation as f64);
        Ok(pb::PlanResponse {
            start,
            steps: out,
            translation,
            version,
        })
    }

    fn info_inner(&self) -> pb::InfoResponse {
        let i = self.worker.info();
        let (model, set, classes) = match i.net {
            Some(n) => (n.kind.to_string(), n.action_set.to_string(), n.num_classes),
            None => (String::new(), String::new(), 0),
        };
        pb::InfoResponse {
            model,
            action_set: set,
            num_actions: i.num_actions as u32,
            num_classes: classes as u32,
            version: i.version,
            source: i.source,
            input_shapes: vec![
                "heights: 128 x 128 float32 (m)".into(),
                "target_mask: 128 x 128 uint8 (0/1)".into(),
                format!(
                    "objects: 8 x {} float32 (flag, one-hot, xyz, quaternion)",
                    1 + classes + 7
                ),
                "object_mask: 8 uint8".into(),
                "ee_history: 5 x 7 float32".into(),
            ],
            classes: self
                .cfg
                .objects
                .classes()
                .iter()
                .map(|c| c.name.clone())
                .collect(),
        }
    }

    fn refused(&self, e: PolicyError) -> Status {
        if matches!(e, PolicyError::Invalid { .. }) {
            crate::telemetry::count_rejected();
        }
        e.to_status()
    }
}

#[tonic::async_trait]
impl Policy for PolicyService {
    async fn act(&self, req: Request<pb::ActRequest>) -> Result<Response<pb::ActResponse>, Status> {
        let t = Instant::now();
        crate::telemetry::count_request("act");
        let r = self
            .act_inner(req.into_inner())
            .await
            .map_err(|e| self.refused(e))?;
        crate::telemetry::observe_latency(t.elapsed());
        Ok(Response::new(r))
    }

    async fn plan(
        &self,
        req: Request<pb::PlanRequest>,
    ) -> Result<Response<pb::PlanResponse>, Status> {
        crate::telemetry::count_request("plan");
        let me = self.clone();
        let r = req.into_inner();
        let cancelled = Arc::new(AtomicBool::new(false));
        let _cancel_on_drop = CancelOnDrop(cancelled.clone());
        let out = tokio::task::spawn_blocking(move || {
            let _running = crate::telemetry::plan_running();
            let out = me.plan_blocking(r, &cancelled);
            match &out {
                Err(PolicyError::Cancelled) => crate::telemetry::count_plan_stopped(true),
                Err(PolicyError::PlanTimeLimit { .. }) => {
                    crate::telemetry::count_plan_stopped(false)
                }
                _ => {}
            }
            out
        })
        .await
        .map_err(|e| Status::internal(e.to_string()))?;
        out.map(Response::new).map_err(|e| self.refused(e))
    }

    async fn info(
        &self,
        _req: Request<pb::InfoRequest>,
    ) -> Result<Response<pb::InfoResponse>, Status> {
        crate::telemetry::count_request("info");
        Ok(Response::new(self.info_inner()))
    }
}

/// Serves `service` on `listener` (with the health service and reflection)
/// until `shutdown` completes.
pub async fn serve(
    service: PolicyService,
    listener: TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    let max = service.cfg.max_message_bytes;
    let opts = svc::grpc::ServerOptions {
        tls: service.cfg.tls.clone(),
        token: service.cfg.token.clone(),
        descriptors: proto::FILE_DESCRIPTOR_SET,
        ..svc::grpc::ServerOptions::default()
    };
    let policy = PolicyServer::new(service)
        .max_decoding_message_size(max)
        .max_encoding_message_size(max);
    svc::grpc::serve(policy, opts, listener, shutdown).await
}
