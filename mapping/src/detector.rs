//! A simulated instance detector (standing in for the Mask R-CNN of the
//! paper's system): masks from the simulator's instance image, made
//! imperfect as a real detector is. Each visible object is missed with
//! probability `miss`; a kept mask is eroded by `erode` pixels (detectors
//! cut masks short at object borders) and gets a confidence drawn
//! uniformly from `confidence`; masks smaller than `min_area` pixels after
//! that are not reported.

use rand::Rng;

use crate::tracking::{Detection, Mask};

/// The detector's imperfections.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DetectorNoise {
    pub miss: f64,
    pub erode: usize,
    pub confidence: [f32; 2],
    pub min_area: usize,
}

impl Default for DetectorNoise {
    /// A good detector: 5 % missed, masks a pixel short, confidences from
    /// 0.6 to 1 (so that some fall below the map's 0.75).
    fn default() -> Self {
        Self {
            miss: 0.05,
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
        let mut out = Vec::new();
        for (k, class) in classes.iter().enumerate() {
            let mut mask = Mask::new(width, height);
            for (m, i) in mask.pixels.iter_mut().zip(instance) {
                *m = *i == Some(k);
            }
            if mask.area() == 0 || rng.gen::<f64>() < self.miss {
                continue;
            }
            let mask = eroded(&mask, self.erode);
            if mask.area() < self.min_area {
                continue;
            }
            let [lo, hi] = self.confidence;
            let confidence = lo + (hi - lo) * rng.gen::<f32>();
            out.push((
                k,
                Detection {
                    mask,
                    class: *class,
                    confidence,
                },
            ));
        }
        out
    }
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
    }
}
