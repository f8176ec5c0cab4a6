//! The step record that writers send and the table stores (its own module:
//! the codec and the table both use it, and the table uses the codec).

use crate::packed::PackedObservation;

/// One environment step as a writer sends it. The observation the step
/// starts from is sent only with step 0; every later step starts from the
/// previous step's `next_observation`, which the table already holds, so each
/// observation travels and is stored once.
#[derive(Clone, Debug)]
pub struct InsertStep {
    /// Writer-unique episode id.
    pub episode: u64,
    /// Step index within the episode, from 0, without gaps.
    pub step: u32,
    /// The first observation (step 0 only).
    pub observation: Option<PackedObservation>,
    pub action: u32,
    pub reward: f32,
    pub terminal: bool,
    /// The observation after the step (absent when terminal).
    pub next_observation: Option<PackedObservation>,
    /// Parameter version the actor acted with.
    pub policy_version: u64,
}

impl InsertStep {
    /// The steps of a whole episode of `len` steps as a writer sends them:
    /// step `t` goes from observation `obs(t)` to `obs(t + 1)` (the first is
    /// sent with step 0 only; the last step is terminal, without a next
    /// observation), with action `t`, `reward` and parameter version
    /// `version`. For writers that make episodes up: benchmarks, the soak
    /// test and the test suites.
    pub fn episode(
        id: u64,
        len: u32,
        reward: f32,
        version: u64,
        mut obs: impl FnMut(u32) -> PackedObservation,
    ) -> Vec<InsertStep> {
        (0..len)
            .map(|t| InsertStep {
                episode: id,
                step: t,
                observation: (t == 0).then(|| obs(0)),
                action: t,
                reward,
                terminal: t + 1 == len,
                next_observation: (t + 1 < len).then(|| obs(t + 1)),
                policy_version: version,
            })
            .collect()
    }
}
