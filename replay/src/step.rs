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
