//! Scenes and planners shared by the robot tests.
#![allow(dead_code)]

use std::path::PathBuf;

use robot::plan::LocalPlanner;
use robot::scene::{Scene, SceneObject};
use sim::objects::ObjectSet;
use sim::{Environment, PickingEnv, PileSource};

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

pub fn set() -> ObjectSet {
    sim::objects::ObjectSetSpec::Ycb7
        .load()
        .expect("the built-in set loads")
}

/// The shipped fusion-lite policy, in process.
pub fn planner() -> LocalPlanner {
    LocalPlanner::load(&root().join("policies/fusion-lite")).expect("the shipped policy loads")
}

/// Pile `seed` as a scene (the true poses), its target as an evaluation
/// picks it; `None` (with the reason printed) when the pile has no episode.
pub fn pile_scene(set: &ObjectSet, seed: u64) -> Option<Scene> {
    let cfg = sim::pile::PileConfig::default();
    let pile = sim::pile::generate_pile(set, seed, &cfg).ok()?;
    let mut env = PickingEnv::new(
        PileSource::Generate(set.clone(), cfg),
        sim::EnvConfig::default(),
    )
    .ok()?;
    if let Err(e) = env.reset(seed) {
        eprintln!("pile {seed}: {e}");
        return None;
    }
    let target = env.episode_info()?.target;
    Some(Scene {
        object_set: set.name().to_string(),
        objects: pile
            .objects
            .iter()
            .map(|o| SceneObject {
                class: o.class,
                pose: [
                    o.position[0],
                    o.position[1],
                    o.position[2],
                    o.rotation[0],
                    o.rotation[1],
                    o.rotation[2],
                    o.rotation[3],
                ],
            })
            .collect(),
        target,
        grasp: None,
        source: format!("pile {seed}"),
    })
}

/// The first pile from 9000 on with an episode.
pub fn first_scene(set: &ObjectSet) -> Scene {
    (9000..9020)
        .find_map(|s| pile_scene(set, s))
        .expect("a pile from 9000 to 9019 has an episode")
}

/// One attempt on `scene` (ycb7) with nobody pressing stop.
pub fn attempt(
    cfg: &robot::AttemptConfig,
    scene: &Scene,
    planner: &mut dyn robot::plan::Planner,
    arm: &mut dyn robot::Arm,
    suction: &mut dyn robot::suction::Suction,
) -> robot::AttemptRecord {
    let stop = std::sync::atomic::AtomicBool::new(false);
    robot::run_attempt(cfg, scene, &set(), planner, arm, suction, &stop)
}
