//! Conversions between the wire messages and the core types, with the
//! validation that keeps malformed items out of the table.

use std::sync::Arc;

use bytes::Bytes;
use proto::replay as pb;

use crate::error::{ReplayError, Result};
use crate::packed::PackedObservation;
use crate::table::{InsertStep, Sampled};

/// A stored observation as its wire message (the heightmap buffers are
/// shared, not copied).
pub fn observation_to_proto(o: &PackedObservation) -> pb::Observation {
    pb::Observation {
        num_classes: o.num_classes as u32,
        grasp_x: o.grasp_xy[0],
        grasp_y: o.grasp_xy[1],
        heights: o.heights.clone(),
        target_mask: o.target_mask.clone(),
        objects: o.objects.to_vec(),
        object_mask: Bytes::copy_from_slice(&o.object_mask),
        ee_history: o.ee_history.clone(),
    }
}

/// A wire observation as the stored form, taking its buffers. Shapes and
/// values are checked by the table, once, before it stores anything.
pub fn observation_from_proto(
    o: pb::Observation,
    field: &'static str,
) -> Result<PackedObservation> {
    if o.num_classes == 0 || o.num_classes > 255 {
        return Err(ReplayError::invalid(
            field,
            format!("num_classes {} out of range 1..=255", o.num_classes),
        ));
    }
    Ok(PackedObservation {
        num_classes: o.num_classes as u8,
        grasp_xy: [o.grasp_x, o.grasp_y],
        heights: o.heights,
        target_mask: o.target_mask,
        objects: o.objects.into(),
        object_mask: o.object_mask[..].into(),
        ee_history: o.ee_history,
    })
}

/// A wire step as an insert.
pub fn step_from_proto(s: pb::Step) -> Result<InsertStep> {
    Ok(InsertStep {
        episode: s.episode,
        step: s.step,
        observation: s
            .observation
            .map(|o| observation_from_proto(o, "observation"))
            .transpose()?,
        action: s.action,
        reward: s.reward,
        terminal: s.terminal,
        next_observation: s
            .next_observation
            .map(|o| observation_from_proto(o, "next_observation"))
            .transpose()?,
        policy_version: s.policy_version,
    })
}

/// A core step as its wire message.
pub fn step_to_proto(s: &InsertStep) -> pb::Step {
    pb::Step {
        episode: s.episode,
        step: s.step,
        observation: s.observation.as_ref().map(observation_to_proto),
        action: s.action,
        reward: s.reward,
        terminal: s.terminal,
        next_observation: s.next_observation.as_ref().map(observation_to_proto),
        policy_version: s.policy_version,
    }
}

/// A sampled transition as its wire message.
pub fn transition_to_proto(s: &Sampled) -> pb::Transition {
    pb::Transition {
        key: s.key,
        probability: s.probability,
        weight: s.weight,
        observation: Some(observation_to_proto(&s.observation)),
        action: s.action,
        reward: s.reward,
        terminal: s.next_observation.is_none(),
        next_observation: s.next_observation.as_deref().map(observation_to_proto),
        policy_version: s.policy_version,
    }
}

/// A wire transition as a sampled transition.
pub fn transition_from_proto(t: pb::Transition) -> Result<Sampled> {
    let obs = t
        .observation
        .ok_or_else(|| ReplayError::invalid("transition", "missing observation"))?;
    Ok(Sampled {
        key: t.key,
        probability: t.probability,
        weight: t.weight,
        observation: Arc::new(observation_from_proto(obs, "observation")?),
        action: t.action,
        reward: t.reward,
        next_observation: t
            .next_observation
            .map(|o| observation_from_proto(o, "next_observation").map(Arc::new))
            .transpose()?,
        policy_version: t.policy_version,
    })
}
