//! The paper's real-world safety metric (section V-C): how much the pile
//! changed, from heightmaps scanned before and after an extraction, with
//! the target's own region left out (its mask dilated, since the target
//! leaves and its neighbours' edges move with it).

/// The change between two scans.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct HeightmapDifference {
    /// Area whose height changed by more than the threshold (m^2).
    pub area: f64,
    /// Volume of those changes, |after - before| summed over that area
    /// (m^3).
    pub volume: f64,
    /// Pixels compared (outside the dilated target mask).
    pub pixels: usize,
}

/// Compares `before` and `after` (`size x size` heights, metres, pixels of
/// `resolution` m) outside `target` dilated by `dilate` pixels (a square
/// neighbourhood), counting pixels that changed by more than `threshold` m
/// (the paper: 0.01). Panics if the lengths differ from `size * size`.
pub fn heightmap_difference(
    before: &[f32],
    after: &[f32],
    target: &[bool],
    size: usize,
    resolution: f64,
    dilate: usize,
    threshold: f64,
) -> HeightmapDifference {
    let n = size * size;
    assert!(
        before.len() == n && after.len() == n && target.len() == n,
        "size x size maps"
    );
    let excluded = dilated(target, size, dilate);
    let pixel = resolution * resolution;
    let mut d = HeightmapDifference::default();
    for i in (0..n).filter(|i| !excluded[*i]) {
        d.pixels += 1;
        let change = (after[i] as f64 - before[i] as f64).abs();
        if change > threshold {
            d.area += pixel;
            d.volume += change * pixel;
        }
    }
    d
}

/// `mask` grown by `r` pixels in every direction (a square neighbourhood).
pub fn dilated(mask: &[bool], size: usize, r: usize) -> Vec<bool> {
    let mut out = vec![false; size * size];
    for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
        let (row, col) = (i / size, i % size);
        for y in row.saturating_sub(r)..(row + r + 1).min(size) {
            for x in col.saturating_sub(r)..(col + r + 1).min(size) {
                out[y * size + x] = true;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: usize = 20;

    fn block(map: &mut [f32], rows: std::ops::Range<usize>, cols: std::ops::Range<usize>, h: f32) {
        for r in rows {
            for c in cols.clone() {
                map[r * S + c] = h;
            }
        }
    }

    #[test]
    fn an_untouched_pile_scores_zero_and_a_moved_object_more_the_further_it_moved() {
        let mut before = vec![0.0f32; S * S];
        block(&mut before, 2..6, 2..6, 0.05); // the target
        block(&mut before, 10..14, 10..14, 0.08); // a neighbour
        let mut target = vec![false; S * S];
        for r in 2..6 {
            for c in 2..6 {
                target[r * S + c] = true;
            }
        }
        // The target is gone: nothing counts, its region is excluded.
        let mut after = before.clone();
        block(&mut after, 2..6, 2..6, 0.0);
        let d = heightmap_difference(&before, &after, &target, S, 0.01, 1, 0.01);
        assert_eq!((d.area, d.volume), (0.0, 0.0));
        assert_eq!(d.pixels, S * S - 36);
        // The neighbour slid by one pixel, then by three.
        let moved = |by: usize| {
            let mut a = after.clone();
            block(&mut a, 10..14, 10..14, 0.0);
            block(&mut a, 10..14, 10 + by..14 + by, 0.08);
            heightmap_difference(&before, &a, &target, S, 0.01, 1, 0.01)
        };
        let (one, three) = (moved(1), moved(3));
        // One column left and one appeared: 8 pixels of 0.08 m.
        assert!((one.area - 8e-4).abs() < 1e-12 && (one.volume - 8.0 * 0.08e-4).abs() < 1e-9);
        assert!(three.area > one.area && three.volume > one.volume);
        // Changes below the threshold do not count.
        let mut jitter = after.clone();
        block(&mut jitter, 10..14, 10..14, 0.085);
        assert_eq!(
            heightmap_difference(&before, &jitter, &target, S, 0.01, 1, 0.01).area,
            0.0
        );
    }

    #[test]
    fn dilation_grows_by_the_radius_and_stops_at_the_border() {
        let mut m = vec![false; S * S];
        m[0] = true;
        m[5 * S + 5] = true;
        let d = dilated(&m, S, 2);
        assert_eq!(d.iter().filter(|x| **x).count(), 9 + 25);
    }
}
