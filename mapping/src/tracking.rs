//! Object tracking across views (MoreFusion's `track_instance_id`, with the
//! numbers of the SafePicking paper, section III): every detection of a new
//! view is compared with the mapped objects rendered into that view; it
//! joins the object whose rendered mask overlaps it best when the IoU is at
//! least `min_iou`, or when the detection covers at least `min_coverage`
//! of the rendered mask (an object seen partly before and wholly now);
//! otherwise it starts a new object. Detections below `min_confidence` are
//! ignored, and one lying mostly in the image's outer band (`edge_band` of
//! each side) starts nothing, since the object is probably cut by the
//! border. Unlike MoreFusion, matching is one to one (greedy in order of
//! IoU), so that two detections never merge into one object.

/// A binary image mask, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Mask {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<bool>,
}

impl Mask {
    /// An empty mask.
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            pixels: vec![false; width * height],
        }
    }

    /// Sets the pixels of the rectangle of columns `x0..x1`, rows `y0..y1`
    /// (clipped to the image).
    pub fn fill_rect(&mut self, x0: usize, y0: usize, x1: usize, y1: usize) {
        for y in y0..y1.min(self.height) {
            for x in x0..x1.min(self.width) {
                self.pixels[y * self.width + x] = true;
            }
        }
    }

    /// Every `stride`-th pixel of every `stride`-th row (the mask at
    /// `1 / stride` of the resolution, by sampling, not by pooling).
    pub fn subsampled(&self, stride: usize) -> Mask {
        let s = stride.max(1);
        let (w, h) = (self.width.div_ceil(s), self.height.div_ceil(s));
        let mut out = Mask::new(w, h);
        for y in 0..h {
            for x in 0..w {
                out.pixels[y * w + x] = self.pixels[y * s * self.width + x * s];
            }
        }
        out
    }

    /// Pixels set.
    pub fn area(&self) -> usize {
        self.pixels.iter().filter(|p| **p).count()
    }

    /// Pixels set in both. Panics if the sizes differ.
    pub fn intersection(&self, other: &Mask) -> usize {
        assert_eq!((self.width, self.height), (other.width, other.height));
        self.pixels
            .iter()
            .zip(&other.pixels)
            .filter(|(a, b)| **a && **b)
            .count()
    }

    /// Intersection over union (0 for two empty masks).
    pub fn iou(&self, other: &Mask) -> f64 {
        let i = self.intersection(other);
        let u = self.area() + other.area() - i;
        if u == 0 {
            0.0
        } else {
            i as f64 / u as f64
        }
    }

    /// Whether more of the mask lies in the outer band (`band` of the width
    /// and the height on each side) than inside it.
    pub fn mostly_at_edge(&self, band: f64) -> bool {
        let (bx, by) = (
            (self.width as f64 * band).round() as usize,
            (self.height as f64 * band).round() as usize,
        );
        let (mut edge, mut inner) = (0usize, 0usize);
        for (i, p) in self.pixels.iter().enumerate() {
            if !*p {
                continue;
            }
            let (x, y) = (i % self.width, i / self.width);
            let inside = x >= bx && x + bx < self.width && y >= by && y + by < self.height;
            if inside {
                inner += 1;
            } else {
                edge += 1;
            }
        }
        edge > inner
    }
}

/// One instance mask from the detector.
#[derive(Clone, Debug, PartialEq)]
pub struct Detection {
    pub mask: Mask,
    /// Class index in the object set.
    pub class: usize,
    pub confidence: f32,
}

/// The thresholds of [`Tracker`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackingConfig {
    pub min_iou: f64,
    /// Share of the rendered mask that the detection covers.
    pub min_coverage: f64,
    pub min_confidence: f32,
    /// Width of the image's outer band, as a share of each side.
    pub edge_band: f64,
    /// A detection covering at least this share of each of two mapped
    /// objects' masks is a merge ([`Assignment::Merged`]).
    pub merged_coverage: f64,
}

impl Default for TrackingConfig {
    /// The paper's numbers.
    fn default() -> Self {
        Self {
            min_iou: 0.4,
            min_coverage: 0.9,
            min_confidence: 0.75,
            edge_band: 0.1,
            merged_coverage: 0.5,
        }
    }
}

/// What became of one detection.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Assignment {
    /// It joins mapped object `id`.
    Existing(u32),
    /// It starts object `id`.
    New(u32),
    /// Below the confidence threshold.
    LowConfidence,
    /// Unmatched and mostly in the image's outer band: starts nothing.
    AtEdge,
    /// It covers most of two mapped objects' masks: two objects detected
    /// as one (a merged mask). Dropped, so that neither map takes the
    /// other's pixels.
    Merged,
}

/// Hands out object identities across views; see the module documentation.
#[derive(Clone, Debug, Default)]
pub struct Tracker {
    cfg: TrackingConfig,
    next_id: u32,
}

impl Tracker {
    pub fn new(cfg: TrackingConfig) -> Self {
        Self { cfg, next_id: 0 }
    }

    /// Assigns each of `detections` (in order) given the mapped objects
    /// rendered into the same view, `rendered` as (object id, mask).
    pub fn assign(
        &mut self,
        rendered: &[(u32, Mask)],
        detections: &[Detection],
    ) -> Vec<Assignment> {
        let c = self.cfg;
        let mut out = vec![Assignment::LowConfidence; detections.len()];
        // Every acceptable (detection, object) pair, best IoU first.
        let mut pairs = Vec::new();
        for (d, det) in detections.iter().enumerate() {
            if det.confidence < c.min_confidence {
                continue;
            }
            let covered = rendered
                .iter()
                .filter(|(_, mask)| {
                    let area = mask.area();
                    area > 0
                        && det.mask.intersection(mask) as f64 >= c.merged_coverage * area as f64
                })
                .count();
            if covered >= 2 {
                out[d] = Assignment::Merged;
                continue;
            }
            for (o, (_, mask)) in rendered.iter().enumerate() {
                let iou = det.mask.iou(mask);
                let area = mask.area();
                let coverage = if area == 0 {
                    0.0
                } else {
                    det.mask.intersection(mask) as f64 / area as f64
                };
                if iou >= c.min_iou || coverage >= c.min_coverage {
                    pairs.push((iou, coverage, d, o));
                }
            }
        }
        pairs.sort_by(|a, b| b.0.total_cmp(&a.0).then(b.1.total_cmp(&a.1)));
        let mut taken = vec![false; rendered.len()];
        let mut matched = vec![false; detections.len()];
        for (_, _, d, o) in pairs {
            if !matched[d] && !taken[o] {
                matched[d] = true;
                taken[o] = true;
                out[d] = Assignment::Existing(rendered[o].0);
            }
        }
        for (d, det) in detections.iter().enumerate() {
            if matched[d] || det.confidence < c.min_confidence || out[d] == Assignment::Merged {
                continue;
            }
            out[d] = if det.mask.mostly_at_edge(c.edge_band) {
                Assignment::AtEdge
            } else {
                self.next_id += 1;
                Assignment::New(self.next_id - 1)
            };
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rect(x0: usize, y0: usize, x1: usize, y1: usize) -> Mask {
        let mut m = Mask::new(100, 80);
        m.fill_rect(x0, y0, x1, y1);
        m
    }

    fn det(mask: Mask, confidence: f32) -> Detection {
        Detection {
            mask,
            class: 2,
            confidence,
        }
    }

    #[test]
    fn iou_and_the_edge_band_by_hand() {
        let a = rect(20, 20, 40, 40); // 400 px
        let b = rect(30, 20, 50, 40); // 400 px, 200 shared
        assert_eq!(a.intersection(&b), 200);
        assert!((a.iou(&b) - 200.0 / 600.0).abs() < 1e-12);
        assert_eq!(Mask::new(4, 4).iou(&Mask::new(4, 4)), 0.0);
        // The band is 10 px of the width and 8 of the height.
        assert!(!a.mostly_at_edge(0.1));
        assert!(rect(0, 30, 12, 40).mostly_at_edge(0.1)); // 100 of 120 px in the band
        assert!(!rect(4, 30, 16, 40).mostly_at_edge(0.1)); // 60 and 60: not more
    }

    #[test]
    fn identities_last_across_views_and_unmatched_detections_start_objects() {
        let mut t = Tracker::new(TrackingConfig::default());
        // First view: nothing mapped yet; two objects are seen.
        let view1 = [
            det(rect(20, 20, 40, 40), 0.9),
            det(rect(60, 30, 80, 50), 0.8),
        ];
        assert_eq!(
            t.assign(&[], &view1),
            [Assignment::New(0), Assignment::New(1)]
        );
        // Second view from elsewhere: both moved in the image a little, and a
        // third object appears; detections come in another order.
        let rendered = [(0, rect(20, 20, 40, 40)), (1, rect(60, 30, 80, 50))];
        let view2 = [
            det(rect(64, 32, 84, 52), 0.95),
            det(rect(35, 55, 50, 70), 0.9),
            det(rect(22, 21, 42, 41), 0.9),
        ];
        assert_eq!(
            t.assign(&rendered, &view2),
            [
                Assignment::Existing(1),
                Assignment::New(2),
                Assignment::Existing(0)
            ]
        );
    }

    #[test]
    fn coverage_confidence_edges_and_one_to_one_matching() {
        let mut t = Tracker::new(TrackingConfig::default());
        // Seen partly before (a 10 x 10 corner), wholly now (30 x 30): IoU
        // 0.11 but the detection covers all of the rendered mask.
        let rendered = [(7, rect(30, 30, 40, 40))];
        let whole = det(rect(30, 30, 60, 60), 0.9);
        assert!(whole.mask.iou(&rendered[0].1) < 0.4);
        assert_eq!(t.assign(&rendered, &[whole]), [Assignment::Existing(7)]);
        // Too unsure, or cut by the border: nothing starts.
        let unsure = det(rect(40, 20, 60, 40), 0.5);
        let at_edge = det(rect(0, 30, 12, 40), 0.9);
        assert_eq!(
            t.assign(&[], &[unsure, at_edge]),
            [Assignment::LowConfidence, Assignment::AtEdge]
        );
        // Two detections over one object: the better one joins it, the
        // other starts an object of its own.
        let rendered = [(3, rect(20, 20, 40, 40))];
        let good = det(rect(21, 20, 41, 40), 0.9);
        let worse = det(rect(26, 20, 46, 40), 0.9);
        assert_eq!(
            t.assign(&rendered, &[worse, good]),
            [Assignment::New(0), Assignment::Existing(3)]
        );
        // One detection over most of two mapped objects: a merge, dropped;
        // one over all of one and a sliver of the other joins the first.
        let rendered = [(4, rect(20, 20, 40, 40)), (5, rect(40, 20, 60, 40))];
        let merged = det(rect(22, 20, 60, 40), 0.9);
        let mostly_one = det(rect(20, 20, 44, 40), 0.9);
        assert_eq!(
            t.assign(&rendered, &[merged, mostly_one]),
            [Assignment::Merged, Assignment::Existing(4)]
        );
    }
}
