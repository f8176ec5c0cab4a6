//! The data every part of SafePicking exchanges, without the physics that
//! makes it: the observation the policy sees (DESIGN.md section 2,
//! "Observations") and its dimensions. `sim` renders observations, `replay`
//! stores them, `qnet` batches them; none of those needs the others for it.
//! Also the observation's JSON layout for the Python client and the checks
//! that every configuration section uses ([`check`]).

use std::sync::Arc;

/// Heightmap side in pixels.
pub const HEIGHTMAP_SIZE: usize = 128;
/// Heightmap pixel size (m); the map spans +-0.256 m.
pub const HEIGHTMAP_RESOLUTION: f32 = 0.004;
/// Object rows in the pose observation (O).
pub const MAX_OBJECTS: usize = 8;
/// Tool poses in the end-effector history.
pub const EE_HISTORY: usize = 5;
/// Position (3) + quaternion xyzw (4).
pub const POSE_DIM: usize = 7;

/// One observation. Cheap to clone: the heightmap is shared.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// `2 x H x W`, channel-major: channel 0 = surface height above the ground
    /// (m), channel 1 = target mask (1 where the target is the visible
    /// surface). Pixel (row r, column c) looks down at
    /// x = gx + (c + 0.5 - W/2) * res, y = gy - (r + 0.5 - H/2) * res,
    /// so columns run along +x and rows along -y (image convention).
    pub heightmap: Arc<[f32]>,
    /// `O x (1 + C + 7)` rows: target flag, class one-hot (C classes),
    /// position with the grasp xy subtracted (m), quaternion (x, y, z, w).
    /// Missing objects are zero rows.
    pub objects: Vec<f32>,
    /// `O` flags: which rows hold an object.
    pub object_mask: Vec<bool>,
    /// `EE_HISTORY x 7`, oldest first: tool tip position (grasp xy
    /// subtracted) and orientation quaternion (x, y, z, w). Before the first
    /// steps the older rows are zero (as in the reference code).
    pub ee_history: Vec<f32>,
    /// Number of classes C (width of the one-hot).
    pub num_classes: usize,
    /// The grasp point's xy (m), the origin of the relative positions.
    pub grasp_xy: [f32; 2],
}

impl Observation {
    /// Width of one object row (1 + C + 7).
    pub fn object_row_len(&self) -> usize {
        1 + self.num_classes + POSE_DIM
    }
}

/// Pinhole camera intrinsics (pixels). Rays and points are in the optical
/// frame: x right, y down, z forward.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    pub width: usize,
    pub height: usize,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// The RealSense D435's colour-aligned depth (615 px focal length at
    /// 640 x 480, a 55 x 43 degree field of view), scaled to `width` x
    /// `height` (the same aspect ratio keeps the field of view).
    pub fn d435(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            fx: 615.0 * width as f64 / 640.0,
            fy: 615.0 * height as f64 / 480.0,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
        }
    }

    /// The unit ray through the centre of pixel (column `u`, row `v`).
    pub fn ray(&self, u: usize, v: usize) -> [f64; 3] {
        let d = [
            (u as f64 + 0.5 - self.cx) / self.fx,
            (v as f64 + 0.5 - self.cy) / self.fy,
            1.0,
        ];
        let n = (d[0] * d[0] + d[1] * d[1] + 1.0).sqrt();
        d.map(|c| c / n)
    }

    /// The pixel (column, row) that point `p` projects to, if it is in
    /// front of the camera and inside the image.
    pub fn project(&self, p: [f64; 3]) -> Option<(usize, usize)> {
        if p[2] <= 0.0 {
            return None;
        }
        let u = self.fx * p[0] / p[2] + self.cx;
        let v = self.fy * p[1] / p[2] + self.cy;
        (u >= 0.0 && v >= 0.0 && u < self.width as f64 && v < self.height as f64)
            .then_some((u as usize, v as usize))
    }
}

/// An observation in the JSON layout of the Python client's `Observation`
/// (the proto's fields, with the heightmap's two channels apart: `heights`
/// in metres, `target_mask` as 0/1 bytes). Used by `safepicking piles scene`
/// and by the client's test cases.
#[derive(Debug, serde::Serialize)]
pub struct ObservationJson<'a> {
    pub grasp_xy: [f32; 2],
    pub heights: &'a [f32],
    pub target_mask: Vec<u8>,
    pub objects: &'a [f32],
    pub object_mask: &'a [bool],
    pub ee_history: &'a [f32],
}

impl Observation {
    /// This observation in the client's JSON layout ([`ObservationJson`]).
    pub fn to_json(&self) -> ObservationJson<'_> {
        let n = HEIGHTMAP_SIZE * HEIGHTMAP_SIZE;
        ObservationJson {
            grasp_xy: self.grasp_xy,
            heights: &self.heightmap[..n],
            target_mask: self.heightmap[n..2 * n]
                .iter()
                .map(|v| u8::from(*v > 0.5))
                .collect(),
            objects: &self.objects,
            object_mask: &self.object_mask,
            ee_history: &self.ee_history,
        }
    }
}

/// Configuration checks whose messages name the field. Each returns the
/// message as `Err`; callers wrap it in their error type with their
/// section's prefix (`actor.`, `learner.`, ...).
pub mod check {
    /// `name` is at least 1.
    pub fn at_least_one(name: &str, v: u64) -> Result<(), String> {
        if v >= 1 {
            Ok(())
        } else {
            Err(format!("{name} must be at least 1"))
        }
    }

    /// `name` is a positive finite number.
    pub fn positive(name: &str, v: f64) -> Result<(), String> {
        if v > 0.0 && v.is_finite() {
            Ok(())
        } else {
            Err(format!("{name} {v} must be > 0"))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checks_name_the_field() {
        assert_eq!(check::at_least_one("envs", 1), Ok(()));
        assert_eq!(
            check::at_least_one("envs", 0),
            Err("envs must be at least 1".into())
        );
        assert_eq!(check::positive("t", 0.5), Ok(()));
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let e = check::positive("t", bad).unwrap_err();
            assert!(e.starts_with("t ") && e.ends_with("must be > 0"), "{e}");
        }
    }

    #[test]
    fn the_json_layout_splits_the_heightmap_channels() {
        let n = HEIGHTMAP_SIZE * HEIGHTMAP_SIZE;
        let mut map = vec![0.25f32; 2 * n];
        map[n..].fill(0.0);
        map[n + 7] = 1.0;
        let obs = Observation {
            heightmap: map.into(),
            objects: vec![0.0; MAX_OBJECTS * (1 + 7 + POSE_DIM)],
            object_mask: vec![false; MAX_OBJECTS],
            ee_history: vec![0.0; EE_HISTORY * POSE_DIM],
            num_classes: 7,
            grasp_xy: [0.5, -0.1],
        };
        let j = obs.to_json();
        assert_eq!(j.heights.len(), n);
        assert!(j.heights.iter().all(|h| *h == 0.25));
        assert_eq!(j.target_mask.len(), n);
        assert_eq!(j.target_mask.iter().map(|m| *m as usize).sum::<usize>(), 1);
        assert_eq!(j.target_mask[7], 1);
        assert_eq!(j.grasp_xy, [0.5, -0.1]);
    }
}
