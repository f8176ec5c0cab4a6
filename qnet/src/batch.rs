//! Observations as batched tensors.

use sim::observation::{EE_HISTORY, HEIGHTMAP_SIZE, MAX_OBJECTS, POSE_DIM};
use sim::Observation;
use tch::{Device, Kind, Tensor};

use crate::error::{QnetError, Result};

/// A batch of observations on one device.
#[derive(Debug)]
pub struct ObsBatch {
    /// `B x 2 x 128 x 128`: heights (m) and target mask.
    pub heightmap: Tensor,
    /// `B x O x (C + 7 + 1)`: class one-hot, pose (position minus grasp xy,
    /// quaternion xyzw), target flag (the reference network's token order).
    pub tokens: Tensor,
    /// `B x O` booleans: which rows hold an object.
    pub mask: Tensor,
    /// `B x 35`: the end-effector history, flattened oldest first.
    pub ee: Tensor,
}

impl ObsBatch {
    /// Number of observations.
    pub fn len(&self) -> i64 {
        self.heightmap.size()[0]
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Stacks observations; `num_classes` is C. Errors name the observation
    /// and field with a wrong length or a non-finite value.
    pub fn from_observations(
        obs: &[&Observation],
        num_classes: usize,
        device: Device,
    ) -> Result<Self> {
        let b = obs.len();
        let hw = 2 * HEIGHTMAP_SIZE * HEIGHTMAP_SIZE;
        let row_in = 1 + num_classes + POSE_DIM;
        let row_out = num_classes + POSE_DIM + 1;
        let mut hm = Vec::with_capacity(b * hw);
        let mut tokens = Vec::with_capacity(b * MAX_OBJECTS * row_out);
        let mut mask = Vec::with_capacity(b * MAX_OBJECTS);
        let mut ee = Vec::with_capacity(b * EE_HISTORY * POSE_DIM);
        for (i, o) in obs.iter().enumerate() {
            let check = |name: &str, len: usize, want: usize| {
                if len != want {
                    return Err(QnetError::Input(format!(
                        "observation {i}: {name} has {len} values, expected {want}"
                    )));
                }
                Ok(())
            };
            check("heightmap", o.heightmap.len(), hw)?;
            check("objects", o.objects.len(), MAX_OBJECTS * row_in)?;
            check("object_mask", o.object_mask.len(), MAX_OBJECTS)?;
            check("ee_history", o.ee_history.len(), EE_HISTORY * POSE_DIM)?;
            if o.num_classes != num_classes {
                return Err(QnetError::Input(format!(
                    "observation {i}: {} object classes, the network expects {num_classes}",
                    o.num_classes
                )));
            }
            let finite = |name: &str, v: &[f32]| {
                if let Some(k) = v.iter().position(|x| !x.is_finite()) {
                    return Err(QnetError::Input(format!(
                        "observation {i}: {name}[{k}] is not finite"
                    )));
                }
                Ok(())
            };
            finite("heightmap", &o.heightmap)?;
            finite("objects", &o.objects)?;
            finite("ee_history", &o.ee_history)?;
            if !o.object_mask.iter().any(|m| *m) {
                return Err(QnetError::Input(format!(
                    "observation {i}: no object row is present"
                )));
            }
            hm.extend_from_slice(&o.heightmap);
            for r in o.objects.chunks(row_in) {
                tokens.extend_from_slice(&r[1..]);
                tokens.push(r[0]);
            }
            mask.extend(o.object_mask.iter().map(|m| u8::from(*m)));
            ee.extend_from_slice(&o.ee_history);
        }
        let (b, o, hs) = (b as i64, MAX_OBJECTS as i64, HEIGHTMAP_SIZE as i64);
        Ok(Self {
            heightmap: Tensor::from_slice(&hm)
                .view([b, 2, hs, hs])
                .to_device(device),
            tokens: Tensor::from_slice(&tokens)
                .view([b, o, row_out as i64])
                .to_device(device),
            mask: Tensor::from_slice(&mask)
                .view([b, o])
                .to_kind(Kind::Bool)
                .to_device(device),
            ee: Tensor::from_slice(&ee)
                .view([b, (EE_HISTORY * POSE_DIM) as i64])
                .to_device(device),
        })
    }

    /// The rows `index` (a 1-D int64 tensor) of the batch.
    pub fn select(&self, index: &Tensor) -> Self {
        Self {
            heightmap: self.heightmap.index_select(0, index),
            tokens: self.tokens.index_select(0, index),
            mask: self.mask.index_select(0, index),
            ee: self.ee.index_select(0, index),
        }
    }

    /// Rows `start..start + len`.
    pub fn narrow(&self, start: i64, len: i64) -> Self {
        Self {
            heightmap: self.heightmap.narrow(0, start, len),
            tokens: self.tokens.narrow(0, start, len),
            mask: self.mask.narrow(0, start, len),
            ee: self.ee.narrow(0, start, len),
        }
    }

    /// Concatenates batches (same device).
    pub fn cat(parts: &[&ObsBatch]) -> Self {
        let f = |g: fn(&ObsBatch) -> &Tensor| {
            Tensor::cat(&parts.iter().map(|p| g(p)).collect::<Vec<_>>(), 0)
        };
        Self {
            heightmap: f(|p| &p.heightmap),
            tokens: f(|p| &p.tokens),
            mask: f(|p| &p.mask),
            ee: f(|p| &p.ee),
        }
    }

    /// A copy on `device`.
    pub fn to_device(&self, device: Device) -> Self {
        Self {
            heightmap: self.heightmap.to_device(device),
            tokens: self.tokens.to_device(device),
            mask: self.mask.to_device(device),
            ee: self.ee.to_device(device),
        }
    }
}

/// A random but well-formed observation with `objects` present rows (the
/// first is the target), for benchmarks and tests. Deterministic in `rng`.
pub fn synthetic_observation<R: rand::Rng>(
    rng: &mut R,
    objects: usize,
    num_classes: usize,
) -> Observation {
    let objects = objects.clamp(1, MAX_OBJECTS);
    let n = HEIGHTMAP_SIZE * HEIGHTMAP_SIZE;
    let mut heightmap = Vec::with_capacity(2 * n);
    heightmap.extend((0..n).map(|_| rng.gen_range(0.0f32..0.2)));
    heightmap.extend((0..n).map(|_| f32::from(rng.gen_bool(0.1))));
    let row = 1 + num_classes + POSE_DIM;
    let mut rows = vec![0.0f32; MAX_OBJECTS * row];
    let mut mask = vec![false; MAX_OBJECTS];
    for k in 0..objects {
        let r = &mut rows[k * row..(k + 1) * row];
        r[0] = f32::from(k == 0);
        r[1 + rng.gen_range(0..num_classes)] = 1.0;
        for v in &mut r[1 + num_classes..] {
            *v = rng.gen_range(-0.2f32..0.2);
        }
        mask[k] = true;
    }
    Observation {
        heightmap: std::sync::Arc::from(heightmap),
        objects: rows,
        object_mask: mask,
        ee_history: (0..EE_HISTORY * POSE_DIM)
            .map(|_| rng.gen_range(-0.2f32..0.2))
            .collect(),
        num_classes,
        grasp_xy: [0.5, 0.0],
    }
}
