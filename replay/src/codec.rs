//! Byte encoding of observations (little endian), shared by checkpoints and
//! transports. Heights are float32, the target mask one byte a pixel.
//!
//! ```text
//! u8   number of classes C
//! f32  grasp x, grasp y
//! u8   flags: bit 0 the heightmap is the previous observation's (then
//!      omitted), bit 1 the object rows and mask are (then omitted)
//! f32  128 x 128 heights            (unless shared)
//! u8   128 x 128 target mask (0/1)  (unless shared)
//! f32  8 x (1 + C + 7) object rows  (unless shared)
//! u8   8 object-mask flags          (unless shared)
//! f32  35 end-effector values
//! ```

use bytes::Bytes;
use types::{EE_HISTORY, MAX_OBJECTS, POSE_DIM};

use crate::error::{ReplayError, Result};
use crate::packed::{PackedObservation, PIXELS as N};

/// Where encoders write: a growing vector, or a fixed buffer (shared memory).
pub trait Sink {
    fn put(&mut self, b: &[u8]);
}

impl Sink for Vec<u8> {
    fn put(&mut self, b: &[u8]) {
        self.extend_from_slice(b);
    }
}

/// Writes into uninitialised memory from the front; [`UninitCursor::written`]
/// says how far. Writing past the end panics.
pub struct UninitCursor<'a> {
    buf: &'a mut [std::mem::MaybeUninit<u8>],
    pos: usize,
}

impl<'a> UninitCursor<'a> {
    pub fn new(buf: &'a mut [std::mem::MaybeUninit<u8>]) -> Self {
        Self { buf, pos: 0 }
    }

    /// Bytes written so far (all initialised).
    pub fn written(&self) -> usize {
        self.pos
    }
}

impl Sink for UninitCursor<'_> {
    fn put(&mut self, b: &[u8]) {
        let dst = &mut self.buf[self.pos..self.pos + b.len()];
        // SAFETY: `dst` (bounds-checked above) and `b` are distinct slices of
        // equal length, and `MaybeUninit<u8>` has the layout of `u8`.
        unsafe { std::ptr::copy_nonoverlapping(b.as_ptr(), dst.as_mut_ptr().cast::<u8>(), b.len()) }
        self.pos += b.len();
    }
}

fn put_f32s(out: &mut impl Sink, v: &[f32]) {
    for x in v {
        out.put(&x.to_le_bytes());
    }
}

/// Which parts of `o` are the buffers of `previous` (flag bits of the format).
fn shared_flags(o: &PackedObservation, previous: Option<&PackedObservation>) -> u8 {
    previous.map_or(0, |p| {
        u8::from(o.shares_heightmap(p)) | (u8::from(o.shares_rows(p)) << 1)
    })
}

/// Appends `o`; the parts it shares with `previous` (the observation before
/// it in the same stream) are left out, and the decoder reuses them.
pub fn encode_into(
    out: &mut impl Sink,
    o: &PackedObservation,
    previous: Option<&PackedObservation>,
) {
    let flags = shared_flags(o, previous);
    out.put(&[o.num_classes]);
    put_f32s(out, &o.grasp_xy);
    out.put(&[flags]);
    if flags & 1 == 0 {
        out.put(&o.heights);
        out.put(&o.target_mask);
    }
    if flags & 2 == 0 {
        put_f32s(out, &o.objects);
        out.put(&o.object_mask);
    }
    put_f32s(out, &o.ee_history);
}

/// Bytes [`encode_into`] appends for `o`.
pub fn encoded_len(o: &PackedObservation, previous: Option<&PackedObservation>) -> usize {
    let flags = shared_flags(o, previous);
    let hm = if flags & 1 == 0 {
        o.heights.len() + o.target_mask.len()
    } else {
        0
    };
    let rows = if flags & 2 == 0 {
        4 * o.objects.len() + o.object_mask.len()
    } else {
        0
    };
    1 + 8 + 1 + hm + rows + 4 * o.ee_history.len()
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

/// Reads one observation; `previous` supplies the shared parts. Values
/// are not checked here (tables check what they store).
pub fn decode(r: &mut Reader, previous: Option<&PackedObservation>) -> Result<PackedObservation> {
    let c = r.u8()?;
    let grasp = r.f32s(2)?;
    let flags = r.u8()?;
    if flags > 3 {
        return Err(ReplayError::invalid(
            "encoded data",
            format!("unknown sharing flags {flags:#x}"),
        ));
    }
    let prev = |what: &str| {
        previous.ok_or_else(|| {
            ReplayError::invalid(
                "encoded data",
                format!("shared {what} without a previous observation"),
            )
        })
    };
    let (heights, target_mask) = if flags & 1 == 1 {
        let p = prev("heightmap")?;
        (p.heights.clone(), p.target_mask.clone())
    } else {
        (
            Bytes::copy_from_slice(r.take(4 * N)?),
            Bytes::copy_from_slice(r.take(N)?),
        )
    };
    let (objects, object_mask) = if flags & 2 == 2 {
        let p = prev("object rows")?;
        if p.num_classes != c {
            return Err(ReplayError::invalid(
                "encoded data",
                "shared object rows of another class count",
            ));
        }
        (p.objects.clone(), p.object_mask.clone())
    } else {
        (
            r.f32s(MAX_OBJECTS * (1 + c as usize + POSE_DIM))?.into(),
            r.take(MAX_OBJECTS)?.into(),
        )
    };
    let ee_history = r.f32s(EE_HISTORY * POSE_DIM)?;
    Ok(PackedObservation {
        num_classes: c,
        grasp_xy: [grasp[0], grasp[1]],
        heights,
        target_mask,
        objects,
        object_mask,
        ee_history,
    })
}

/// First bytes of an encoded step (format version 1).
pub const STEP_MAGIC: [u8; 4] = *b"SPS1";

/// Appends one step: magic, episode u64, step u32, action u32, reward f32,
/// terminal u8, policy version u64, flags u8 (bit 0: observation present,
/// bit 1: next observation present), then the present observations.
pub fn encode_step(out: &mut impl Sink, s: &crate::step::InsertStep) {
    out.put(&STEP_MAGIC);
    out.put(&s.episode.to_le_bytes());
    out.put(&s.step.to_le_bytes());
    out.put(&s.action.to_le_bytes());
    out.put(&s.reward.to_le_bytes());
    out.put(&[u8::from(s.terminal)]);
    out.put(&s.policy_version.to_le_bytes());
    out.put(&[u8::from(s.observation.is_some()) | (u8::from(s.next_observation.is_some()) << 1)]);
    for o in [&s.observation, &s.next_observation].into_iter().flatten() {
        encode_into(out, o, None);
    }
}

/// Bytes [`encode_step`] appends for `s`.
pub fn encoded_step_len(s: &crate::step::InsertStep) -> usize {
    4 + 8
        + 4
        + 4
        + 4
        + 1
        + 8
        + 1
        + [&s.observation, &s.next_observation]
            .into_iter()
            .flatten()
            .map(|o| encoded_len(o, None))
            .sum::<usize>()
}

/// Reads a step written by [`encode_step`]; the whole of `bytes` must be one step.
pub fn decode_step(bytes: &[u8]) -> Result<crate::step::InsertStep> {
    let mut r = Reader::new(bytes);
    if r.take(4)? != STEP_MAGIC {
        return Err(ReplayError::invalid(
            "encoded step",
            "bad magic (not a SafePicking step, or another format version)",
        ));
    }
    let episode = r.u64()?;
    let step = r.u32()?;
    let action = r.u32()?;
    let reward = r.f32()?;
    let terminal = r.u8()? == 1;
    let policy_version = r.u64()?;
    let flags = r.u8()?;
    let observation = (flags & 1 != 0).then(|| decode(&mut r, None)).transpose()?;
    let next_observation = (flags & 2 != 0).then(|| decode(&mut r, None)).transpose()?;
    if r.pos != bytes.len() {
        return Err(ReplayError::invalid(
            "encoded step",
            format!("{} trailing bytes", bytes.len() - r.pos),
        ));
    }
    Ok(crate::step::InsertStep {
        episode,
        step,
        observation,
        action,
        reward,
        terminal,
        next_observation,
        policy_version,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::step::InsertStep;

    #[test]
    fn step_round_trip_and_truncation() {
        let o = PackedObservation::pack(&testkit::full_observation(2));
        let s = InsertStep {
            episode: 9,
            step: 0,
            observation: Some(o.clone()),
            action: 17,
            reward: -0.25,
            terminal: false,
            next_observation: Some(o),
            policy_version: 4,
        };
        let mut b = Vec::new();
        encode_step(&mut b, &s);
        assert_eq!(b.len(), encoded_step_len(&s));
        let d = decode_step(&b).unwrap();
        assert_eq!(d.observation, s.observation);
        assert_eq!(d.next_observation, s.next_observation);
        assert_eq!(
            (
                d.episode,
                d.step,
                d.action,
                d.reward,
                d.terminal,
                d.policy_version
            ),
            (9, 0, 17, -0.25, false, 4)
        );
        assert!(decode_step(&b[..b.len() - 1]).is_err());
        b.push(0);
        assert!(decode_step(&b)
            .unwrap_err()
            .to_string()
            .contains("trailing"));
        assert!(decode_step(b"nope").is_err());
    }
}
