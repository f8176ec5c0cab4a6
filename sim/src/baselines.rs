//! Baseline extraction methods that need no learning (DESIGN.md section 2).

use crate::env::{EpisodeInfo, Finish, PickingEnv};
use crate::error::Result;
use crate::panda::HOME;
use crate::rrt::{plan, EstimatedScene, RrtConfig};
use crate::Environment;

/// A baseline.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Baseline {
    /// Joint interpolation from the grasp configuration straight to home.
    Naive,
    /// The reference's: five +0.05 m raises in z, then home
    /// ([`Finish::StraightUpThenHome`]).
    Heuristic,
    /// A joint-space path home planned around the estimated poses
    /// ([`crate::rrt`]); Naive's motion when no path is found.
    RrtConnect,
}

named!(
    Baseline,
    "method",
    Naive = "naive",
    Heuristic = "heuristic",
    RrtConnect = "rrt-connect"
);

impl Baseline {
    /// Runs one episode on pile `seed` and returns its metrics.
    pub fn run(self, env: &mut PickingEnv, seed: u64) -> Result<EpisodeInfo> {
        env.reset(seed)?;
        match self {
            Baseline::Naive => env.finish(Finish::DirectHome),
            Baseline::Heuristic => env.finish(Finish::StraightUpThenHome),
            Baseline::RrtConnect => {
                let obs = env.observation().expect("episode running").clone();
                let q = env.joints().expect("episode running");
                let scene =
                    EstimatedScene::from_observation(&obs, env.object_set(), env.panda(), &q);
                let p = plan(env.panda(), &scene, &q, &HOME, &RrtConfig::default(), seed);
                match p.path {
                    Some(path) => env.finish_path(&path),
                    None => {
                        let mut info = env.finish(Finish::DirectHome)?;
                        info.planner_fallback = true;
                        Ok(info)
                    }
                }
            }
        }
    }
}
