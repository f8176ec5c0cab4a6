//! Conversions between the wire messages and the core types, with the
//! validation that keeps malformed items out of the table.

use std::sync::Arc;

use proto::replay as pb;
use sim::observation::HEIGHTMAP_SIZE;
use sim::Observation;

use crate::error::{ReplayError, Result};
use crate::table::{InsertStep, Sampled};

const N: usize = HEIGHTMAP_SIZE * HEIGHTMAP_SIZE;

/// A core observation as its wire message.
pub fn observation_to_proto(o: &Observation) -> pb::Observation {
    let mut heights = Vec::with_capacity(4 * N);
    for v in &o.heightmap[..N] {
        heights.extend_from_slice(&v.to_le_bytes());
    }
    pb::Observation {
        num_classes: o.num_classes as u32,
        grasp_x: o.grasp_xy[0],
        grasp_y: o.grasp_xy[1],
        heights,
        target_mask: o.heightmap[N..2 * N]
            .iter()
            .map(|v| u8::from(*v > 0.5))
            .collect(),
        objects: o.objects.clone(),
        object_mask: o.object_mask.iter().map(|m| u8::from(*m)).collect(),
        ee_history: o.ee_history.clone(),
    }
}

/// A wire observation as the core type. Only the byte lengths are checked
/// here; values (finite, mask 0 or 1) are checked by the table, once.
pub fn observation_from_proto(o: &pb::Observation, field: &'static str) -> Result<Observation> {
    let bad = |m: String| Err(ReplayError::invalid(field, m));
    if o.heights.len() != 4 * N {
        return bad(format!(
            "heights has {} bytes, expected {} (128 x 128 float32)",
            o.heights.len(),
            4 * N
        ));
    }
    if o.target_mask.len() != N {
        return bad(format!(
            "target_mask has {} bytes, expected {N}",
            o.target_mask.len()
        ));
    }
    if o.object_mask.len() != 8 {
        return bad(format!(
            "object_mask has {} bytes, expected 8",
            o.object_mask.len()
        ));
    }
    if o.num_classes == 0 || o.num_classes > 255 {
        return bad(format!("num_classes {} out of range", o.num_classes));
    }
    let mut hm: Vec<f32> = o
        .heights
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("4")))
        .collect();
    hm.extend(o.target_mask.iter().map(|b| f32::from(*b)));
    Ok(Observation {
        heightmap: Arc::from(hm),
        objects: o.objects.clone(),
        object_mask: o.object_mask.iter().map(|b| *b == 1).collect(),
        ee_history: o.ee_history.clone(),
        num_classes: o.num_classes as usize,
        grasp_xy: [o.grasp_x, o.grasp_y],
    })
}

/// A wire step as an insert.
pub fn step_from_proto(s: &pb::Step) -> Result<InsertStep> {
    Ok(InsertStep {
        episode: s.episode,
        step: s.step,
        observation: s
            .observation
            .as_ref()
            .map(|o| observation_from_proto(o, "observation"))
            .transpose()?,
        action: s.action,
        reward: s.reward,
        terminal: s.terminal,
        next_observation: s
            .next_observation
            .as_ref()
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
pub fn transition_from_proto(t: &pb::Transition) -> Result<Sampled> {
    let obs = t
        .observation
        .as_ref()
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
            .as_ref()
            .map(|o| observation_from_proto(o, "next_observation").map(Arc::new))
            .transpose()?,
        policy_version: t.policy_version,
    })
}
