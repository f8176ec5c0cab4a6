//! Action sets: relative end-effector motions (DESIGN.md section 2, "Actions").
//!
//! A motion moves the tool by `-1, 0, +1` steps along each of six axes:
//! translation x, y, z (world frame, 0.05 m a step) then rotation about the
//! world-aligned x, y, z axes through the tool tip (22.5 degrees a step).
//!
//! * `paper`: all 3^6 = 729 motions; Q-value index = motion index.
//! * `reference`: dz in {0, +1} only (3^5 x 2 = 486 motions), each with a
//!   terminate flag, so 972 Q-values; index = motion * 2 + terminate.
//!
//! Motion indices are mixed-radix numbers over the axes in the order
//! (x, y, z, rx, ry, rz), x most significant, digit 0 meaning -1 (for
//! `reference`'s z axis digit 0 means 0 and 1 means +1).

use crate::error::{Result, SimError};

/// Translation step (m).
pub const TRANSLATION_STEP: f64 = 0.05;
/// Rotation step (rad): 22.5 degrees.
pub const ROTATION_STEP: f64 = std::f64::consts::PI / 8.0;

/// Which action set.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionSetKind {
    /// 729 motions, no terminate (the paper; the default).
    #[default]
    Paper,
    /// 486 motions x terminate flag (the reference code).
    Reference,
}

named!(
    ActionSetKind,
    "action set",
    Paper = "paper",
    Reference = "reference"
);

/// A decoded action.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Action {
    /// Steps per axis in {-1, 0, 1}: x, y, z, rx, ry, rz.
    pub steps: [i8; 6],
    /// End the episode after this motion (reference set only).
    pub terminate: bool,
}

impl Action {
    /// Translation (m) of this action.
    pub fn translation(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| self.steps[i] as f64 * TRANSLATION_STEP)
    }
    /// Rotation vector (rad, world axes) of this action.
    pub fn rotation(&self) -> [f64; 3] {
        [3, 4, 5].map(|i| self.steps[i] as f64 * ROTATION_STEP)
    }
    /// The 6 numbers the networks see for this action: the steps as floats.
    pub fn features(&self) -> [f32; 6] {
        self.steps.map(|s| s as f32)
    }
}

/// An action set with its enumeration.
#[derive(Clone, Debug)]
pub struct ActionSet {
    kind: ActionSetKind,
    motions: Vec<[i8; 6]>,
}

impl ActionSet {
    /// Enumerates the set.
    pub fn new(kind: ActionSetKind) -> Self {
        let z_values: &[i8] = match kind {
            ActionSetKind::Paper => &[-1, 0, 1],
            ActionSetKind::Reference => &[0, 1],
        };
        let all: &[i8] = &[-1, 0, 1];
        let mut motions = Vec::new();
        for &x in all {
            for &y in all {
                for &z in z_values {
                    for &rx in all {
                        for &ry in all {
                            for &rz in all {
                                motions.push([x, y, z, rx, ry, rz]);
                            }
                        }
                    }
                }
            }
        }
        Self { kind, motions }
    }

    /// The set's kind.
    pub fn kind(&self) -> ActionSetKind {
        self.kind
    }

    /// Number of distinct motions (729 or 486).
    pub fn num_motions(&self) -> usize {
        self.motions.len()
    }

    /// Number of Q-values / action indices (729 or 972).
    pub fn len(&self) -> usize {
        match self.kind {
            ActionSetKind::Paper => self.motions.len(),
            ActionSetKind::Reference => 2 * self.motions.len(),
        }
    }

    /// Always false.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Decodes an action index.
    pub fn decode(&self, index: usize) -> Result<Action> {
        if index >= self.len() {
            return Err(SimError::ActionOutOfRange {
                index,
                len: self.len(),
            });
        }
        Ok(match self.kind {
            ActionSetKind::Paper => Action {
                steps: self.motions[index],
                terminate: false,
            },
            ActionSetKind::Reference => Action {
                steps: self.motions[index / 2],
                terminate: index % 2 == 1,
            },
        })
    }

    /// The index of a motion (and terminate flag); `None` if not in the set.
    pub fn index_of(&self, steps: [i8; 6], terminate: bool) -> Option<usize> {
        let m = self.motions.iter().position(|s| *s == steps)?;
        match self.kind {
            ActionSetKind::Paper if !terminate => Some(m),
            ActionSetKind::Paper => None,
            ActionSetKind::Reference => Some(2 * m + usize::from(terminate)),
        }
    }

    /// Motion features of every distinct motion, row-major `num_motions x 6`.
    pub fn motion_features(&self) -> Vec<f32> {
        self.motions
            .iter()
            .flat_map(|m| m.map(|s| s as f32))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_and_round_trip() {
        let p = ActionSet::new(ActionSetKind::Paper);
        assert_eq!((p.len(), p.num_motions()), (729, 729));
        let r = ActionSet::new(ActionSetKind::Reference);
        assert_eq!((r.len(), r.num_motions()), (972, 486));
        for set in [&p, &r] {
            for i in 0..set.len() {
                let a = set.decode(i).unwrap();
                assert_eq!(set.index_of(a.steps, a.terminate), Some(i));
            }
            assert!(set.decode(set.len()).is_err());
        }
        assert!(r.index_of([0, 0, -1, 0, 0, 0], false).is_none());
        let up = p
            .decode(p.index_of([0, 0, 1, 0, 0, 0], false).unwrap())
            .unwrap();
        assert_eq!(up.translation(), [0.0, 0.0, 0.05]);
    }
}
