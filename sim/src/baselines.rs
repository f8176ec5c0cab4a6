//! Baseline extraction methods that need no learning (DESIGN.md section 2).

use crate::env::{EpisodeInfo, Finish, PickingEnv};
use crate::error::{Result, SimError};
use crate::Environment;

/// A baseline.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Baseline {
    /// Joint interpolation from the grasp configuration straight to home.
    Naive,
    /// `episode_steps` motions of +0.05 m in z, then the usual lift and home.
    Heuristic,
}

impl std::str::FromStr for Baseline {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "naive" => Ok(Self::Naive),
            "heuristic" => Ok(Self::Heuristic),
            _ => Err(SimError::Config(format!(
                "unknown method {s:?}: expected `naive` or `heuristic`"
            ))),
        }
    }
}

impl std::fmt::Display for Baseline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Naive => "naive",
            Self::Heuristic => "heuristic",
        })
    }
}

impl Baseline {
    /// Runs one episode on pile `seed` and returns its metrics.
    pub fn run(self, env: &mut PickingEnv, seed: u64) -> Result<EpisodeInfo> {
        env.reset(seed)?;
        match self {
            Baseline::Naive => env.finish(Finish::DirectHome),
            Baseline::Heuristic => {
                let up = env
                    .action_set()
                    .index_of([0, 0, 1, 0, 0, 0], false)
                    .expect("+z is in every action set");
                loop {
                    let out = env.step(up)?;
                    if out.done {
                        break;
                    }
                    if !out.valid {
                        // Nowhere higher to go: end the episode the usual way.
                        return env.finish(Finish::LiftThenHome);
                    }
                }
                Ok(env.episode_info().expect("episode running"))
            }
        }
    }
}
