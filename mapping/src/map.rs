//! The object-level map (MoreFusion's `OctomapServer`): one occupancy
//! octree for the background and one per mapped object. Each view's rays
//! mark free space in the background map; a ray's end marks the object
//! its pixel's detection belongs to (after [`Tracker`] matched the
//! detection with the map rendered into the view), or the background.
//! From the map come the outputs the planner reads: the heightmap with the
//! target's mask, and each object's occupied cells.

use nalgebra::{Isometry3, Point3, Vector3};
use types::Intrinsics;

use crate::octree::{Key, KeyGrid, Limits, OccupancyOctree, SensorModel};
use crate::pose::{rank_poses, Agreement, Model, PoseConfig, PoseEstimate};
use crate::tracking::{Assignment, Detection, Mask, Tracker, TrackingConfig};

/// How views are fused.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MapConfig {
    /// Cell size (m); MoreFusion's object maps: 0.01.
    pub resolution: f64,
    pub sensor: SensorModel,
    pub tracking: TrackingConfig,
    /// Longer rays mark free space up to this range only (m).
    pub max_range: f64,
    /// Only this box (world frame, min and max corners, m) is mapped, as
    /// with OctoMap's bounding-box limit: rays count only where they pass
    /// through it. The default holds the bin and what stands in it.
    pub bounds: Option<[[f64; 3]; 2]>,
    /// The map is rendered into a view (for tracking) at every this many
    /// pixels along each axis, and tracking compares it with the
    /// detections sampled at the same pixels (2, the default: a quarter
    /// of the rays).
    pub render_stride: usize,
}

impl MapConfig {
    /// The range and box limits of one view's update.
    pub fn limits(&self) -> Limits {
        Limits {
            max_range: Some(self.max_range),
            bounds: self.bounds.map(|[a, b]| [Point3::from(a), Point3::from(b)]),
        }
    }
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            resolution: 0.01,
            sensor: SensorModel::default(),
            tracking: TrackingConfig::default(),
            max_range: 2.0,
            bounds: Some([[0.15, -0.35, -0.05], [0.85, 0.35, 0.45]]),
            render_stride: 2,
        }
    }
}

/// One depth view with its detections.
#[derive(Clone, Copy, Debug)]
pub struct Frame<'a> {
    pub intrinsics: Intrinsics,
    /// Optical frame to world.
    pub pose: Isometry3<f64>,
    /// Each pixel's world point (row-major), `None` where the camera
    /// returned nothing.
    pub points: &'a [Option<Point3<f64>>],
    pub detections: &'a [Detection],
}

/// A mapped object.
#[derive(Clone, Debug)]
pub struct MappedObject {
    pub id: u32,
    /// The class of its first detection.
    pub class: usize,
    pub cells: OccupancyOctree,
    /// Views it was detected in.
    pub views: usize,
    /// The latest pose estimate against its class's model.
    pub estimate: Option<PoseEstimate>,
    /// Replaced by its model: two successive estimates agreed and the
    /// latter was unambiguous ([`Agreement::replace`]); the pose is
    /// [`MappedObject::estimate`]'s from then on.
    pub replaced: bool,
    /// The latest estimate's score lead over the best disagreeing
    /// hypothesis ([`Agreement::margin`]; infinite when none disagrees).
    pub margin: Option<f64>,
}

impl MappedObject {
    /// The centres of its occupied cells (its mapped surface).
    pub fn surface(&self) -> Vec<Point3<f64>> {
        self.cells
            .occupied_leaves()
            .into_iter()
            .map(|(k, _)| self.cells.center(k))
            .collect()
    }
}

/// The map; see the module documentation.
#[derive(Clone, Debug)]
pub struct ObjectMap {
    cfg: MapConfig,
    background: OccupancyOctree,
    objects: Vec<MappedObject>,
    tracker: Tracker,
}

impl ObjectMap {
    pub fn new(cfg: MapConfig) -> Self {
        Self {
            cfg,
            background: OccupancyOctree::new(cfg.resolution, cfg.sensor),
            objects: Vec::new(),
            tracker: Tracker::new(cfg.tracking),
        }
    }

    pub fn objects(&self) -> &[MappedObject] {
        &self.objects
    }

    /// Free space and the background's surfaces.
    pub fn background(&self) -> &OccupancyOctree {
        &self.background
    }

    /// Renders the mapped objects into a view by casting each pixel's ray
    /// through the map's cells (as MoreFusion casts rays into its object
    /// octrees): the first occupied cell of any object owns the pixel. With
    /// `observed` (each pixel's depth along the optical axis, NaN for no
    /// return), only the cells within two cells of the observed surface
    /// count: objects hidden by something unmapped do not show, and the
    /// corner of a neighbour's cell that a ray grazes on its way does not
    /// take the pixel. One mask per object that shows, at `1 /
    /// render_stride` of the view's resolution (every `render_stride`-th
    /// pixel's ray, as [`Mask::subsampled`] samples a mask).
    pub fn render(
        &self,
        intrinsics: &Intrinsics,
        pose: &Isometry3<f64>,
        observed: Option<&[f64]>,
    ) -> Vec<(u32, Mask)> {
        let (w, h) = (intrinsics.width, intrinsics.height);
        // Each occupied cell's object (the most certain one where two
        // claim it), in a dense grid over the mapped cells.
        let leaves: Vec<Vec<(Key, f32)>> = self
            .objects
            .iter()
            .map(|o| o.cells.occupied_leaves())
            .collect();
        let keys = leaves.iter().flatten().map(|(k, _)| *k);
        let Some(mut owner_of) = KeyGrid::around(keys, None::<(usize, f32)>, 1 << 24) else {
            return Vec::new();
        };
        for (o, cells) in leaves.iter().enumerate() {
            for (k, l) in cells {
                let e = owner_of.get_mut(*k).expect("in the grid");
                if e.is_none_or(|(_, best)| *l > best) {
                    *e = Some((o, *l));
                }
            }
        }
        let mut masks: Vec<Option<Mask>> = vec![None; self.objects.len()];
        let origin = Point3::from(pose.translation.vector);
        let slack = 2.0 * self.cfg.resolution;
        // Every `stride`-th pixel along each axis: the masks are at
        // 1 / stride of the image's resolution.
        let stride = self.cfg.render_stride.max(1);
        let (mw, mh) = (w.div_ceil(stride), h.div_ceil(stride));
        for v in (0..h).step_by(stride) {
            for u in (0..w).step_by(stride) {
                let i = v * w + u;
                let ray = intrinsics.ray(u, v);
                let seen = observed.map(|z| z[i] / ray[2]).filter(|r| r.is_finite());
                let range =
                    seen.map_or(self.cfg.max_range, |r| (r + slack).min(self.cfg.max_range));
                let near = seen.map_or(0.0, |r| r - slack);
                let dir = pose.rotation * Vector3::from(ray);
                let end = origin + dir * range;
                // The walk starts a cell before `near`, so that the cell
                // holding `near` is among those tested.
                let start = origin + dir * (near - self.cfg.resolution).max(0.0);
                let mut owner = None;
                let mut test = |k: Key| {
                    if owner.is_none() && (self.background.center(k) - origin).norm() >= near {
                        owner = owner_of.get(k).copied().flatten().map(|(o, _)| o);
                    }
                };
                self.background.walk_ray(&start, &end, &mut test);
                if let Some(k) = self.background.key(&end) {
                    test(k);
                }
                if let Some(o) = owner {
                    masks[o].get_or_insert_with(|| Mask::new(mw, mh)).pixels
                        [(v / stride) * mw + u / stride] = true;
                }
            }
        }
        masks
            .into_iter()
            .enumerate()
            .filter_map(|(o, m)| Some((self.objects[o].id, m?)))
            .collect()
    }

    /// Fuses one view: tracks its detections against the map, then marks
    /// free space along every ray and each ray's end in its object's map
    /// (or the background's). Returns what became of each detection.
    /// Panics if `frame.points` or a detection's mask is not of the
    /// image's size.
    pub fn integrate(&mut self, frame: &Frame) -> Vec<Assignment> {
        let (w, h) = (frame.intrinsics.width, frame.intrinsics.height);
        assert_eq!(frame.points.len(), w * h, "one point per pixel");
        let inv = frame.pose.inverse();
        let observed: Vec<f64> = frame
            .points
            .iter()
            .map(|p| p.map_or(f64::NAN, |p| (inv * p).z))
            .collect();
        let rendered = self.render(&frame.intrinsics, &frame.pose, Some(&observed));
        // Tracking compares masks at the rendering's resolution.
        let stride = self.cfg.render_stride.max(1);
        let sampled: Vec<Detection> = frame
            .detections
            .iter()
            .map(|d| Detection {
                mask: d.mask.subsampled(stride),
                ..d.clone()
            })
            .collect();
        let assigned = self.tracker.assign(&rendered, &sampled);
        // Each pixel's object (an index into `self.objects`).
        let mut label: Vec<Option<usize>> = vec![None; w * h];
        for (det, a) in frame.detections.iter().zip(&assigned) {
            let id = match *a {
                Assignment::Existing(id) | Assignment::New(id) => id,
                Assignment::LowConfidence | Assignment::AtEdge | Assignment::Merged => continue,
            };
            let o = match self.objects.iter().position(|m| m.id == id) {
                Some(o) => o,
                None => {
                    self.objects.push(MappedObject {
                        id,
                        class: det.class,
                        cells: OccupancyOctree::new(self.cfg.resolution, self.cfg.sensor),
                        views: 0,
                        estimate: None,
                        replaced: false,
                        margin: None,
                    });
                    self.objects.len() - 1
                }
            };
            self.objects[o].views += 1;
            assert_eq!(det.mask.pixels.len(), w * h, "mask of the image's size");
            for (l, m) in label.iter_mut().zip(&det.mask.pixels) {
                if *m {
                    *l = Some(o);
                }
            }
        }
        let origin = Point3::from(frame.pose.translation.vector);
        let background = self.objects.len();
        let points = frame
            .points
            .iter()
            .zip(&label)
            .filter_map(|(p, l)| Some((*p.as_ref()?, l.unwrap_or(background))));
        let mut cells =
            self.background
                .view_cells(&origin, points, background + 1, &self.cfg.limits());
        self.background.apply_view(&cells.free, false);
        let bg = cells.hits.pop().expect("the background's slot");
        self.background.apply_view(&bg, true);
        for (obj, hits) in self.objects.iter_mut().zip(&cells.hits) {
            obj.cells.apply_view(hits, true);
        }
        assigned
    }

    /// One round of pose estimation (MoreFusion's CAD alignment): every
    /// object seen in at least `min_views` views and not yet replaced is
    /// registered against `models[class]` (objects of a class without a
    /// model are skipped); it is replaced by its model when this estimate
    /// agrees with the previous round's. Space counts as known free where
    /// the background map says free and the object's own map does not say
    /// occupied.
    pub fn estimate_poses(
        &mut self,
        models: &[Model],
        cfg: &PoseConfig,
        agreement: &Agreement,
        min_views: usize,
    ) {
        let background = &self.background;
        for obj in self.objects.iter_mut() {
            if obj.replaced || obj.views < min_views {
                continue;
            }
            let Some(model) = models.get(obj.class) else {
                continue;
            };
            let cells = &obj.cells;
            let is_free = |p: &Point3<f64>| {
                background.log_odds_at(p).is_some_and(|l| l < 0.0)
                    && cells.is_occupied(p) != Some(true)
            };
            let ranked = rank_poses(&obj.surface(), model, is_free, cfg);
            let Some(&e) = ranked.first() else {
                continue;
            };
            if let Some(prev) = obj.estimate {
                obj.replaced = agreement.replace(model, &prev.pose, &ranked);
            }
            obj.margin = agreement.margin(model, &ranked);
            obj.estimate = Some(e);
        }
    }
}

/// The `size x size` heightmap centred at `center` with `resolution`-metre
/// pixels (rows along -y, columns along +x, as the simulator's) of cells of
/// size `cell` centred at the points of `surfaces` (one list per object):
/// the centre height of the highest cell over each pixel (an unbiased
/// estimate of the surface in it, within half a cell; 0 where none is), and
/// which object that cell belongs to (an index into `surfaces`).
pub fn heightmap_of(
    surfaces: &[&[Point3<f64>]],
    cell: f64,
    center: [f64; 2],
    size: usize,
    resolution: f64,
) -> (Vec<f32>, Vec<Option<usize>>) {
    let mut heights = vec![0.0f32; size * size];
    let mut owner = vec![None; size * size];
    let half = size as f64 / 2.0;
    let r = cell / 2.0;
    // The pixels whose centres lie over a cell.
    let col = |x: f64| (x - center[0]) / resolution + half - 0.5;
    let row = |y: f64| (center[1] - y) / resolution + half - 0.5;
    let span = |a: f64, b: f64| {
        let (lo, hi) = (a.ceil().max(0.0), b.floor().min(size as f64 - 1.0));
        (lo <= hi).then_some(lo as usize..=hi as usize)
    };
    for (o, points) in surfaces.iter().enumerate() {
        for c in points.iter() {
            let top = c.z as f32;
            let (Some(cols), Some(rows)) = (
                span(col(c.x - r), col(c.x + r)),
                span(row(c.y + r), row(c.y - r)),
            ) else {
                continue;
            };
            for row in rows {
                for col in cols.clone() {
                    let i = row * size + col;
                    if top > heights[i] {
                        heights[i] = top;
                        owner[i] = Some(o);
                    }
                }
            }
        }
    }
    (heights, owner)
}
