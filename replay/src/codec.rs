//! Byte encoding of observations (little endian), shared by checkpoints and
//! transports. Heights are float32, the target mask one byte a pixel.
//!
//! ```text
//! u8   number of classes C
//! f32  grasp x, grasp y
//! u8   1 when the heightmap is the previous observation's (then omitted), else 0
//! f32  128 x 128 heights            (unless shared)
//! u8   128 x 128 target mask (0/1)  (unless shared)
//! f32  8 x (1 + C + 7) object rows
//! u8   8 object-mask flags
//! f32  35 end-effector values
//! ```

use std::sync::Arc;

use sim::observation::{EE_HISTORY, HEIGHTMAP_SIZE, MAX_OBJECTS, POSE_DIM};
use sim::Observation;

use crate::error::{ReplayError, Result};

const N: usize = HEIGHTMAP_SIZE * HEIGHTMAP_SIZE;

fn put_f32s(out: &mut Vec<u8>, v: &[f32]) {
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

/// Appends `o`; with `shared`, the heightmap is left out (the decoder reuses
/// the previous observation's).
pub fn encode_into(out: &mut Vec<u8>, o: &Observation, shared: bool) {
    out.push(o.num_classes as u8);
    put_f32s(out, &o.grasp_xy);
    out.push(u8::from(shared));
    if !shared {
        put_f32s(out, &o.heightmap[..N]);
        out.extend(o.heightmap[N..2 * N].iter().map(|v| u8::from(*v > 0.5)));
    }
    put_f32s(out, &o.objects);
    out.extend(o.object_mask.iter().map(|m| u8::from(*m)));
    put_f32s(out, &o.ee_history);
}

/// A cursor over bytes with bounds-checked reads.
pub struct Reader<'a> {
    pub bytes: &'a [u8],
    pub pos: usize,
}

impl<'a> Reader<'a> {
    pub fn new(bytes: &'a [u8]) -> Self {
        Self { bytes, pos: 0 }
    }

    pub fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        if self.pos + n > self.bytes.len() {
            return Err(ReplayError::invalid(
                "encoded data",
                format!("truncated at byte {}", self.pos),
            ));
        }
        let s = &self.bytes[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    pub fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }

    pub fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4")))
    }

    pub fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().expect("8")))
    }

    pub fn f32(&mut self) -> Result<f32> {
        Ok(f32::from_le_bytes(self.take(4)?.try_into().expect("4")))
    }

    pub fn f64(&mut self) -> Result<f64> {
        Ok(f64::from_le_bytes(self.take(8)?.try_into().expect("8")))
    }

    pub fn f32s(&mut self, n: usize) -> Result<Vec<f32>> {
        Ok(self
            .take(4 * n)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4")))
            .collect())
    }
}

/// Reads one observation; `previous` supplies a shared heightmap.
pub fn decode(r: &mut Reader, previous: Option<&Observation>) -> Result<Observation> {
    let c = r.u8()? as usize;
    let grasp = r.f32s(2)?;
    let shared = r.u8()? == 1;
    let heightmap: Arc<[f32]> = if shared {
        previous
            .ok_or_else(|| {
                ReplayError::invalid(
                    "encoded data",
                    "shared heightmap without a previous observation",
                )
            })?
            .heightmap
            .clone()
    } else {
        let mut hm = r.f32s(N)?;
        hm.extend(r.take(N)?.iter().map(|b| f32::from(*b)));
        Arc::from(hm)
    };
    let objects = r.f32s(MAX_OBJECTS * (1 + c + POSE_DIM))?;
    let object_mask = r.take(MAX_OBJECTS)?.iter().map(|b| *b == 1).collect();
    let ee_history = r.f32s(EE_HISTORY * POSE_DIM)?;
    Ok(Observation {
        heightmap,
        objects,
        object_mask,
        ee_history,
        num_classes: c,
        grasp_xy: [grasp[0], grasp[1]],
    })
}
