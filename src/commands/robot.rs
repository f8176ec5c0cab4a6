//! `safepicking robot`: one extraction attempt on a Franka arm (issue 18):
//! plan on the estimated scene with the policy, check, and with `--execute`
//! run it; a dry run by default. Writes the attempt's record as JSON.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Arc;

use ::robot::arm::Arm;
use ::robot::check::Workspace;
use ::robot::franka_arm::{CollisionThresholds, FrankaArm};
use ::robot::kinematic::KinematicArm;
use ::robot::plan::{GrpcPlanner, LocalPlanner, Planner};
use ::robot::scene::{Scene, SceneObject};
use ::robot::suction::{FakeSuction, SerialSuction, Suction};
use ::robot::{ArmKind, ArmModel, AttemptConfig, Outcome, Speeds};
use anyhow::{bail, Context, Result};
use clap::Args;

use crate::commands::common::*;

#[derive(Args)]
pub(crate) struct RobotArgs {
    /// The scene: a JSON file (`safepicking piles scene`'s, or one written
    /// by hand: objects with class and pose, the target, optionally grasp).
    #[arg(long, conflicts_with = "map_seed")]
    scene: Option<PathBuf>,
    /// The scene from the mapping pipeline instead: the simulated wrist
    /// camera's scan of pile SEED, mapped, its target as an evaluation picks it.
    #[arg(long)]
    map_seed: Option<u64>,
    /// Plan with this checkpoint in process (a learner checkpoint directory or root).
    #[arg(
        long,
        default_value = "policies/fusion-lite",
        conflicts_with = "policy"
    )]
    checkpoint: PathBuf,
    /// Plan with a policy server's Plan instead (`http://host:port`).
    #[arg(long)]
    policy: Option<String>,
    /// The policy server's bearer token.
    #[arg(long, env = "SAFEPICKING_TOKEN")]
    token: Option<String>,
    /// The arm: panda (FCI v5) or fr3 (FCI v10).
    #[arg(long, default_value = "panda")]
    arm: ArmKind,
    /// An arm model in TOML (robot::ArmModel's fields: limits, tool), instead of --arm's built-in one.
    #[arg(long)]
    arm_config: Option<PathBuf>,
    /// The arm's FCI address (host name or IP), or `kinematic` for the
    /// simulator's kinematic arm. Without it: a dry run from the home pose.
    #[arg(long)]
    address: Option<String>,
    /// Move the arm. Without it the attempt only plans, checks and prints.
    #[arg(long)]
    execute: bool,
    /// Scale of every stage's speed (the paper's slowdowns: 1/5 of the arm's
    /// limits to the pre-grasp, 1/15 approach, 1/20 extraction, 1/10 reset); at most 1.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Run the robot's automatic error recovery (it moves nothing) before
    /// each stage and after a robot error; without it an arm in an error
    /// state refuses the first motion.
    #[arg(long)]
    recover: bool,
    /// The suction's serial device (e.g. /dev/ttyACM0); without it the
    /// suction is simulated (nothing switches).
    #[arg(long)]
    suction_port: Option<String>,
    /// Realtime scheduling of the control thread: enforce (a real arm) or ignore.
    #[arg(long, default_value = "enforce", value_parser = ["enforce", "ignore"])]
    realtime: String,
    /// Run libfranka's client-side rate limiter behind the generator (off by
    /// default, as in libfranka 0.21; the generator keeps the limits itself).
    #[arg(long)]
    rate_limiter: bool,
    /// Workspace box the tool must stay in: xmin,ymin,zmin,xmax,ymax,zmax (m).
    #[arg(long, value_delimiter = ',')]
    workspace: Option<Vec<f64>>,
    /// Contact torque threshold (Nm, every joint) set on connect; forces likewise (N).
    #[arg(long, default_value_t = 20.0)]
    collision_threshold: f64,
    /// Where the attempt's record goes (default runs/robot/attempt-UNIXTIME.json).
    #[arg(long)]
    record: Option<PathBuf>,
    /// Serve `safepicking_robot_*` metrics here (host:port) while the attempt runs.
    #[arg(long, default_value = "")]
    metrics_listen: String,
    #[command(flatten)]
    objects: ObjectsArg,
}

pub(crate) fn robot(a: RobotArgs) -> Result<()> {
    if !(a.speed > 0.0 && a.speed <= 1.0) {
        bail!("--speed {} must be in (0, 1]", a.speed);
    }
    let set = a.objects.load()?;
    let model = match &a.arm_config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str::<ArmModel>(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => ArmModel::of(a.arm),
    };
    model.validate()?;
    let workspace = match &a.workspace {
        Some(w) if w.len() != 6 || (0..3).any(|i| w[i] >= w[i + 3]) => bail!(
            "--workspace {w:?}: expected xmin,ymin,zmin,xmax,ymax,zmax with each min below its max"
        ),
        Some(w) => Workspace {
            min: [w[0], w[1], w[2]],
            max: [w[3], w[4], w[5]],
        },
        None => Workspace::default(),
    };
    if a.execute && a.address.is_none() {
        bail!("--execute needs --address (the arm's FCI address, or `kinematic`)");
    }
    let scene = match (&a.scene, a.map_seed) {
        (Some(p), _) => Scene::load(p, &set)?,
        (None, Some(seed)) => mapped_scene(&set, seed)?,
        (None, None) => bail!("give the scene: --scene FILE or --map-seed SEED"),
    };
    if !a.metrics_listen.is_empty() {
        let t = svc::telemetry::install()?;
        ::robot::telemetry::describe();
        let _ = t;
        svc::telemetry::serve_at(
            &a.metrics_listen,
            "robot",
            svc::telemetry::Endpoint::new(svc::telemetry::Scope::Process),
        )?;
    }
    install_stop_handlers()?;

    let mut planner: Box<dyn Planner> = match &a.policy {
        Some(addr) => Box::new(GrpcPlanner::connect(addr, a.token.clone(), &set)?),
        None => Box::new(LocalPlanner::load(&a.checkpoint)?),
    };
    let mut arm: Box<dyn Arm> = match a.address.as_deref() {
        None | Some("kinematic") => Box::new(KinematicArm::new(model.clone(), sim::panda::HOME)),
        Some(addr) => {
            let t = CollisionThresholds {
                torque: [a.collision_threshold; 7],
                force: [a.collision_threshold; 6],
            };
            eprintln!("connecting to the {} at {addr} ...", model.kind);
            Box::new(
                FrankaArm::connect(addr, model.clone(), a.realtime == "enforce", &t)?
                    .with_rate_limiter(a.rate_limiter),
            )
        }
    };
    let mut suction: Box<dyn Suction> = match &a.suction_port {
        Some(p) => Box::new(SerialSuction::open(p)?),
        None => {
            if a.execute {
                eprintln!("no --suction-port: the suction is simulated (nothing switches)");
            }
            Box::new(FakeSuction::default())
        }
    };
    let cfg = AttemptConfig {
        arm: model,
        workspace,
        speeds: Speeds::default().scaled(a.speed),
        execute: a.execute,
        recover: a.recover,
        release_at_home: true,
    };
    eprintln!(
        "{} on {} ({} objects, target {}) with the {} ...",
        if a.execute { "attempt" } else { "dry run" },
        scene.source,
        scene.objects.len(),
        scene.target,
        cfg.arm.kind
    );
    let rec = ::robot::run_attempt(
        &cfg,
        &scene,
        &set,
        planner.as_mut(),
        arm.as_mut(),
        suction.as_mut(),
        &STOP,
    );
    print_record(&rec);
    let path = a.record.clone().unwrap_or_else(|| {
        PathBuf::from(format!(
            "runs/robot/attempt-{}.json",
            rec.started_unix_s as u64
        ))
    });
    write_json(&path, &rec)?;
    println!("record: {}", path.display());
    if STOP.load(Ordering::Relaxed) && rec.outcome != Outcome::Stopped {
        eprintln!("stop requested after the attempt ended");
    }
    match rec.outcome {
        Outcome::Planned | Outcome::Completed => Ok(()),
        o => bail!(
            "attempt {}: {}",
            serde_json::to_value(o)?.as_str().unwrap_or("failed"),
            rec.errors.join("; ")
        ),
    }
}

/// The mapping pipeline's scene of pile `seed`: every mapped object with a
/// pose estimate, the target as the evaluation picks it, its grasp point.
fn mapped_scene(set: &sim::objects::ObjectSet, seed: u64) -> Result<Scene> {
    use sim::perception::Perception;
    use sim::Environment;
    let perceiver = Arc::new(fleet::perception::MappedPerceiver::new(
        set,
        fleet::perception::ScanConfig::default(),
    ));
    let env_cfg = sim::EnvConfig {
        perception: Perception(Some(perceiver.clone())),
        ..sim::EnvConfig::default()
    };
    let pcfg = sim::pile::PileConfig::default();
    let mut env = sim::PickingEnv::new(sim::PileSource::Generate(set.clone(), pcfg), env_cfg)?;
    env.reset(seed)
        .with_context(|| format!("pile {seed}: no episode on the mapped scene"))?;
    let target = env.episode_info().context("episode started")?.target;
    let mapped = perceiver.pile(seed).context("the pile was mapped")?;
    let Some(t) = mapped.find(target) else {
        bail!("pile {seed}: the mapping did not find the target");
    };
    let mut objects = Vec::new();
    let mut scene_target = None;
    for (i, o) in mapped.objects.iter().enumerate() {
        let Some(p) = o.pose else { continue };
        if i == t {
            scene_target = Some(objects.len());
        }
        let (v, q) = (p.translation.vector, p.rotation.coords);
        objects.push(SceneObject {
            class: o.class as u16,
            pose: [v.x, v.y, v.z, q.x, q.y, q.z, q.w].map(|x| x as f32),
        });
    }
    let Some(target) = scene_target else {
        bail!("pile {seed}: the target was mapped but has no pose estimate");
    };
    let grasp = mapped
        .grasp_point(t)
        .map(|(p, _)| [p.x as f32, p.y as f32, p.z as f32]);
    let q = &mapped.quality;
    eprintln!(
        "pile {seed} mapped: {} visible, {} mapped, {} replaced by their model",
        q.visible, q.mapped, q.replaced
    );
    Ok(Scene {
        object_set: set.name().to_string(),
        objects,
        target,
        grasp,
        source: format!("the mapping of pile {seed} (simulated wrist camera)"),
    })
}

fn print_record(rec: &::robot::AttemptRecord) {
    if let Some(p) = &rec.plan {
        println!(
            "plan from {} ({}, parameter version {}): {} steps",
            p.source,
            p.model,
            p.version,
            p.steps.len()
        );
        println!("| step | action | dx dy dz (m) | rx ry rz (rad) | Q |");
        println!("|---|---|---|---|---|");
        for (k, s) in p.steps.iter().enumerate() {
            let m = s.motion;
            println!(
                "| {k} | {} | {:+.2} {:+.2} {:+.2} | {:+.2} {:+.2} {:+.2} | {:.4} |",
                s.action, m[0], m[1], m[2], m[3], m[4], m[5], s.q_value
            );
        }
    }
    if let Some(j) = &rec.joint_plan {
        let i = &j.predicted;
        println!(
            "predicted on the estimated scene: translation {:.3} m, velocity {:.3} m/s, target out: {}, heightmap change {:.4} m^2 / {:.3} l",
            i.translation,
            i.velocity,
            if i.target_out { "yes" } else { "no" },
            i.heightmap_change_area,
            1000.0 * i.heightmap_change_volume
        );
    }
    if let Some(c) = &rec.checks {
        println!(
            "checks passed: {} motions, {} samples; tool never below z = {:.3} m; closest to a joint limit {:.3} rad",
            c.segments, c.samples, c.min_tool_z, c.min_limit_margin
        );
    }
    println!("| stage | waypoints | speed | reached | worst waypoint error (rad) |");
    println!("|---|---|---|---|---|");
    for s in &rec.stages {
        let (reached, err) = match &s.executed {
            Some(e) => {
                let err = e
                    .reached
                    .iter()
                    .zip(&s.planned)
                    .map(|(a, b)| ::robot::arm::max_joint_distance(a, b))
                    .fold(0.0, f64::max);
                (e.reached.len().to_string(), format!("{err:.5}"))
            }
            None => ("-".into(), "-".into()),
        };
        println!(
            "| {} | {} | {:.3} | {reached} | {err} |",
            s.stage,
            s.planned.len(),
            s.speed
        );
    }
    for e in &rec.errors {
        println!("error: {e}");
    }
    println!(
        "outcome: {:?}; suction {:?}; {:.1} s",
        rec.outcome, rec.suction, rec.wall_s
    );
}

/// Writes `v` as pretty JSON to `path` through a temporary file and a
/// rename, so that a crash never leaves half a record.
fn write_json(path: &Path, v: &impl serde::Serialize) -> Result<()> {
    if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(v)?)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {}", tmp.display()))?;
    Ok(())
}
