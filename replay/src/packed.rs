//! The compact form in which the replay service stores and moves
//! observations: heights as float32 bytes (little endian), the target mask as
//! one byte a pixel, in reference-counted buffers that travel from the wire
//! into the table and back out without copies or re-encoding. The part of an
//! episode's observations that does not change from step to step (the
//! heightmap and the open-loop object rows) is stored once per episode.

use std::sync::Arc;

use bytes::Bytes;
use types::Observation;
use types::{EE_HISTORY, HEIGHTMAP_SIZE, MAX_OBJECTS, POSE_DIM};

use crate::error::{ReplayError, Result};

/// Pixels of one heightmap channel.
pub const PIXELS: usize = HEIGHTMAP_SIZE * HEIGHTMAP_SIZE;

/// One observation in stored form. Cheap to clone (the heightmap buffers are
/// shared). Built by [`PackedObservation::pack`] or from the wire; checked by
/// [`PackedObservation::check`] before a table accepts it.
#[derive(Clone, Debug, PartialEq)]
pub struct PackedObservation {
    /// Object classes C.
    pub num_classes: u8,
    /// The grasp point's xy (m), subtracted from object positions.
    pub grasp_xy: [f32; 2],
    /// `128 x 128` float32 little endian: height above the ground (m).
    pub heights: Bytes,
    /// `128 x 128` bytes, 1 where the target is visible, else 0.
    pub target_mask: Bytes,
    /// `8 x (1 + C + 7)` object rows (see [`Observation::objects`]); shared
    /// between the observations of an episode when equal.
    pub objects: Arc<[f32]>,
    /// 8 flags, 1 where a row holds an object (shared with the rows).
    pub object_mask: Arc<[u8]>,
    /// `5 x 7` end-effector values.
    pub ee_history: Vec<f32>,
}

/// Little-endian bytes of `v` (one pass, no per-value pushes).
pub fn f32s_to_bytes(v: &[f32]) -> Vec<u8> {
    let mut out = vec![0u8; 4 * v.len()];
    for (c, x) in out.chunks_exact_mut(4).zip(v) {
        c.copy_from_slice(&x.to_le_bytes());
    }
    out
}

/// Appends the float32 values of little-endian `b` (length a multiple of 4) to `out`.
pub fn extend_f32s(out: &mut Vec<f32>, b: &[u8]) {
    out.extend(
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))),
    );
}

/// Whether every float32 of little-endian `b` is finite. A float is not
/// finite exactly when its exponent bits are all ones; blocks of 16 values
/// without early exit let the compiler vectorise the test.
fn heights_finite(b: &[u8]) -> bool {
    const EXP: u32 = 0x7f80_0000;
    let mut blocks = b.chunks_exact(64);
    let whole = blocks.by_ref().all(|blk| {
        let mut bad = 0u32;
        for c in blk.chunks_exact(4) {
            let bits = u32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            bad |= u32::from(bits & EXP == EXP);
        }
        bad == 0
    });
    whole
        && blocks
            .remainder()
            .chunks_exact(4)
            .all(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]) & EXP != EXP)
}

impl PackedObservation {
    /// The stored form of a simulator observation (the mask is thresholded at 0.5).
    pub fn pack(o: &Observation) -> Self {
        let n = PIXELS.min(o.heightmap.len());
        let mask_end = (2 * PIXELS).min(o.heightmap.len());
        Self {
            num_classes: o.num_classes.min(255) as u8,
            grasp_xy: o.grasp_xy,
            heights: Bytes::from(f32s_to_bytes(&o.heightmap[..n])),
            target_mask: o.heightmap[n..mask_end]
                .iter()
                .map(|v| u8::from(*v > 0.5))
                .collect::<Vec<u8>>()
                .into(),
            objects: o.objects.as_slice().into(),
            object_mask: o.object_mask.iter().map(|m| u8::from(*m)).collect(),
            ee_history: o.ee_history.clone(),
        }
    }

    /// Writes the `2 x 128 x 128` network heightmap (heights, then the mask
    /// as 0.0 / 1.0) into `out`, which must hold `2 * PIXELS` values.
    pub fn write_heightmap(&self, out: &mut [f32]) {
        assert_eq!(out.len(), 2 * PIXELS, "heightmap buffer size");
        let (h, m) = out.split_at_mut(PIXELS);
        for (v, c) in h.iter_mut().zip(self.heights.chunks_exact(4)) {
            *v = f32::from_le_bytes(c.try_into().expect("4 bytes"));
        }
        for (v, b) in m.iter_mut().zip(self.target_mask.iter()) {
            *v = f32::from(*b);
        }
    }

    /// The simulator form, as the networks take it.
    pub fn unpack(&self) -> Observation {
        let mut hm = vec![0.0f32; 2 * PIXELS];
        self.write_heightmap(&mut hm);
        Observation {
            heightmap: hm.into(),
            objects: self.objects.to_vec(),
            object_mask: self.object_mask.iter().map(|b| *b == 1).collect(),
            ee_history: self.ee_history.clone(),
            num_classes: self.num_classes as usize,
            grasp_xy: self.grasp_xy,
        }
    }

    /// Bytes of memory this observation holds beyond what it shares with
    /// `previous` (the episode's observation before it).
    pub fn stored_bytes(&self, previous: Option<&Self>) -> u64 {
        let hm = if previous.is_some_and(|p| self.shares_heightmap(p)) {
            0
        } else {
            self.heights.len() + self.target_mask.len()
        };
        let rows = if previous.is_some_and(|p| self.shares_rows(p)) {
            0
        } else {
            4 * self.objects.len() + self.object_mask.len()
        };
        (hm + rows + 4 * (self.ee_history.len() + 2) + 1) as u64
    }

    /// Whether `other` holds the same heightmap buffers (not just equal values).
    pub fn shares_heightmap(&self, other: &Self) -> bool {
        self.heights.as_ptr() == other.heights.as_ptr()
            && self.target_mask.as_ptr() == other.target_mask.as_ptr()
    }

    /// Whether `other` holds the same object-row buffers (not just equal values).
    pub fn shares_rows(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.objects, &other.objects)
            && Arc::ptr_eq(&self.object_mask, &other.object_mask)
    }

    /// Takes `previous`'s buffers for the parts whose values are equal (the
    /// heightmap, the object rows), so they are stored once per episode.
    pub fn share_with(&mut self, previous: &Self) {
        if self.heights == previous.heights && self.target_mask == previous.target_mask {
            self.heights = previous.heights.clone();
            self.target_mask = previous.target_mask.clone();
        }
        if self.objects == previous.objects && self.object_mask == previous.object_mask {
            self.objects = previous.objects.clone();
            self.object_mask = previous.object_mask.clone();
        }
    }

    /// Checks shapes and values for a table of `num_classes` classes: sizes,
    /// finite values, mask bytes 0 or 1. `field` names the observation in errors.
    pub fn check(&self, num_classes: usize, field: &'static str) -> Result<()> {
        let bad = |m: String| Err(ReplayError::invalid(field, m));
        if self.heights.len() != 4 * PIXELS {
            return bad(format!(
                "heights has {} bytes, expected {} (128 x 128 float32)",
                self.heights.len(),
                4 * PIXELS
            ));
        }
        if self.target_mask.len() != PIXELS {
            return bad(format!(
                "target_mask has {} bytes, expected {PIXELS}",
                self.target_mask.len()
            ));
        }
        if self.num_classes as usize != num_classes {
            return bad(format!(
                "{} classes, the table holds {num_classes}",
                self.num_classes
            ));
        }
        let row = 1 + num_classes + POSE_DIM;
        if self.objects.len() != MAX_OBJECTS * row || self.object_mask.len() != MAX_OBJECTS {
            return bad(format!(
                "objects has {} values and object_mask {}, expected {} and {MAX_OBJECTS}",
                self.objects.len(),
                self.object_mask.len(),
                MAX_OBJECTS * row
            ));
        }
        if self.ee_history.len() != EE_HISTORY * POSE_DIM {
            return bad(format!(
                "ee_history has {} values, expected {}",
                self.ee_history.len(),
                EE_HISTORY * POSE_DIM
            ));
        }
        let finite = heights_finite(&self.heights)
            && self
                .objects
                .iter()
                .chain(&self.ee_history)
                .chain(&self.grasp_xy)
                .all(|v| v.is_finite());
        if !finite {
            return bad("non-finite values".into());
        }
        // OR of every byte with its low bit cleared: 0 when all are 0 or 1.
        if self.target_mask.iter().fold(0u8, |acc, b| acc | (b & !1)) != 0 {
            return bad("target mask values other than 0 and 1".into());
        }
        if !self.object_mask.iter().all(|b| *b <= 1) {
            return bad("object mask values other than 0 and 1".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pack_unpack_round_trip() {
        let o = testkit::full_observation(3);
        let p = PackedObservation::pack(&o);
        assert_eq!(p.heights.len(), 4 * PIXELS);
        assert_eq!(p.unpack(), o);
        p.check(7, "observation").unwrap();
    }

    #[test]
    fn check_refuses_bad_values() {
        let mut p = PackedObservation::pack(&testkit::full_observation(1));
        let mut h = p.heights.to_vec();
        h[40..44].copy_from_slice(&f32::NAN.to_le_bytes());
        p.heights = h.into();
        assert!(p
            .check(7, "o")
            .unwrap_err()
            .to_string()
            .contains("non-finite"));
        let mut p = PackedObservation::pack(&testkit::full_observation(1));
        let mut m = p.target_mask.to_vec();
        m[7] = 2;
        p.target_mask = m.into();
        assert!(p.check(7, "o").unwrap_err().to_string().contains("0 and 1"));
        let mut p = PackedObservation::pack(&testkit::full_observation(1));
        p.heights = p.heights.slice(4..);
        assert!(p.check(7, "o").unwrap_err().to_string().contains("bytes"));
        let p = PackedObservation::pack(&testkit::full_observation(1));
        assert!(p.check(6, "o").unwrap_err().to_string().contains("classes"));
    }
}
