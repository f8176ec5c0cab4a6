//! A simulated instance detector (standing in for the Mask R-CNN of the
//! paper's system): masks from the simulator's instance image, made
//! imperfect as a real detector is. Each visible object is missed with
//! probability `miss`; with probability `merge` its mask is merged with a
//! touching neighbour's into one detection (of the larger one's class; the
//! neighbour is then not detected on its own); a kept mask is eroded by
//! `erode` pixels (detectors cut masks short at object borders) and gets a
//! confidence drawn uniformly from `confidence`; masks smaller than
//! `min_area` pixels after that are not reported.

use rand::Rng;

use crate::tracking::{Detection, Mask};

/// The detector's imperfections.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DetectorNoise {
    pub miss: f64,
    pub merge: f64,
    pub erode: usize,
    pub confidence: [f32; 2],
    pub min_area: usize,
}

impl Default for DetectorNoise {
    /// A good detector: 5 % missed, 3 % merged with a neighbour, masks a
    /// pixel short, confidences from 0.6 to 1 (so that some fall below the
    /// map's 0.75).
    fn default() -> Self {
        Self {
            miss: 0.05,
            merge: 0.03,
            erode: 1,
            confidence: [0.6, 1.0],
            min_area: 20,
        }
    }
}

impl DetectorNoise {
    /// A perfect detector (every visible object, exact masks, confidence 1).
    pub fn perfect() -> Self {
        Self {
            miss: 0.0,
            merge: 0.0,
            erode: 0,
            confidence: [1.0, 1.0],
            min_area: 20,
        }
    }

    /// The detections of one view: `instance` says which object each pixel
    /// (row-major, `width` wide) sees, `classes[k]` is object `k`'s class.
    /// Returns them with the object each came from.
    pub fn detect<R: Rng>(
        &self,
        instance: &[Option<usize>],
        width: usize,
        classes: &[usize],
        rng: &mut R,
    ) -> Vec<(usize, Detection)> {
        let height = instance.len() / width;
        let mut masks: Vec<Mask> = (0..classes.len())
            .map(|k| {
                let mut mask = Mask::new(width, height);
                for (m, i) in mask.pixels.iter_mut().zip(instance) {
                    *m = *i == Some(k);
                }
                mask
            })
            .collect();
        // Merges: object k takes in a touching neighbour's mask.
        let mut gone = vec![false; classes.len()];
        let mut class_of: Vec<usize> = classes.to_vec();
        for k in 0..classes.len() {
            if gone[k] || masks[k].area() == 0 || rng.gen::<f64>() >= self.merge {
                continue;
            }
            let Some(j) = touching(instance, width, k).into_iter().find(|j| !gone[*j]) else {
                continue;
            };
            if masks[j].area() > masks[k].area() {
                class_of[k] = class_of[j];
            }
            let other = std::mem::replace(&mut masks[j], Mask::new(width, height));
            for (a, b) in masks[k].pixels.iter_mut().zip(other.pixels) {
                *a |= b;
            }
            gone[j] = true;
        }
        let mut out = Vec::new();
        for (k, mask) in masks.iter().enumerate() {
            if gone[k] || mask.area() == 0 || rng.gen::<f64>() < self.miss {
                continue;
            }
            let mask = eroded(mask, self.erode);
            if mask.area() < self.min_area {
                continue;
            }
            let [lo, hi] = self.confidence;
            let confidence = lo + (hi - lo) * rng.gen::<f32>();
            out.push((
                k,
                Detection {
                    mask,
                    class: class_of[k],
                    confidence,
                },
            ));
        }
        out
    }
}

/// The objects whose pixels touch object `k`'s (4-neighbours), ascending.
fn touching(instance: &[Option<usize>], width: usize, k: usize) -> Vec<usize> {
    let mut out = std::collections::BTreeSet::new();
    for (i, v) in instance.iter().enumerate() {
        if *v != Some(k) {
            continue;
        }
        let (x, y) = (i % width, i / width);
        let mut near = vec![];
        if x > 0 {
            near.push(i - 1);
        }
        if x + 1 < width {
            near.push(i + 1);
        }
        if y > 0 {
            near.push(i - width);
        }
        if i + width < instance.len() {
            near.push(i + width);
        }
        out.extend(
            near.into_iter()
                .filter_map(|n| instance[n])
                .filter(|o| *o != k),
        );
    }
    out.into_iter().collect()
}

/// `mask` without the pixels within `r` pixels (a square neighbourhood) of
/// its outside or of the image border.
pub fn eroded(mask: &Mask, r: usize) -> Mask {
    if r == 0 {
        return mask.clone();
    }
    let (w, h) = (mask.width, mask.height);
    let mut out = Mask::new(w, h);
    for y in 0..h {
        for x in 0..w {
            if !mask.pixels[y * w + x] || x < r || y < r || x + r >= w || y + r >= h {
                continue;
            }
            out.pixels[y * w + x] =
                (y - r..=y + r).all(|yy| (x - r..=x + r).all(|xx| mask.pixels[yy * w + xx]));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn erosion_peels_the_border() {
        let mut m = Mask::new(10, 10);
        m.fill_rect(2, 2, 8, 8); // 6 x 6
        assert_eq!(eroded(&m, 1).area(), 16);
        assert_eq!(eroded(&m, 3).area(), 0);
        assert_eq!(eroded(&m, 0), m);
    }

    #[test]
    fn the_detector_misses_some_objects_and_draws_confidences() {
        // 50 objects in a row of 10 x 10 squares.
        let (w, h) = (500, 10);
        let instance: Vec<Option<usize>> = (0..w * h).map(|i| Some((i % w) / 10)).collect();
        let classes = vec![3; 50];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let perfect = DetectorNoise::perfect().detect(&instance, w, &classes, &mut rng);
        assert_eq!(perfect.len(), 50);
        assert!(perfect
            .iter()
            .all(|(k, d)| d.confidence == 1.0 && d.mask.area() == 100 && d.class == 3 && *k < 50));
        let noisy = DetectorNoise {
            miss: 0.2,
            ..DetectorNoise::default()
        };
        let got = noisy.detect(&instance, w, &classes, &mut rng);
        assert!(got.len() < 50 && got.len() > 30, "{}", got.len());
        // Eroded by one pixel: 8 x 8 inside the image (rows 0 and 9 are the border).
        assert!(got.iter().all(|(_, d)| d.mask.area() == 64));
        assert!(got.iter().all(|(_, d)| (0.6..=1.0).contains(&d.confidence)));
        assert!(got.iter().any(|(_, d)| d.confidence < 0.75));
        // Every object merged with its right neighbour: 25 masks of 200
        // pixels (one of two adjacent squares), none missed.
        let merging = DetectorNoise {
            merge: 1.0,
            ..DetectorNoise::perfect()
        };
        let got = merging.detect(&instance, w, &classes, &mut rng);
        assert_eq!(got.len(), 25);
        assert!(got.iter().all(|(k, d)| d.mask.area() == 200 && k % 2 == 0));
    }
}
