//! The built-in `ycb7` set: the seven SafePicking classes as compounds of
//! boxes and cylinders, sized after the real objects (`../shared/ycb7.md`)
//! with their real masses spread uniformly over the parts' volume. Each
//! object's bounding box is centred on its frame's origin, tallest side on z.

use std::f32::consts::FRAC_PI_2;

use rapier3d::prelude::{Isometry, SharedShape, Vector};

use super::{ObjectClass, ObjectSet, ObjectSource};
use crate::error::Result;

/// Class names of the SafePicking set, in one-hot order.
pub const YCB7_NAMES: [&str; 7] = [
    "003_cracker_box",
    "004_sugar_box",
    "006_mustard_bottle",
    "019_pitcher_base",
    "021_bleach_cleanser",
    "035_power_drill",
    "036_wood_block",
];

/// Masses in kg (YCB paper), in [`YCB7_NAMES`] order.
pub const YCB7_MASSES: [f32; 7] = [0.411, 0.514, 0.603, 0.244, 1.131, 0.895, 0.729];

/// Friction coefficient of every built-in object (PyBullet's default lateral friction).
pub const FRICTION: f32 = 0.5;

/// Builds the built-in set; needs no files.
#[derive(Clone, Copy, Debug, Default)]
pub struct Ycb7Primitives;

fn cuboid(c: [f32; 3], h: [f32; 3]) -> (Isometry<f32>, SharedShape) {
    (
        Isometry::translation(c[0], c[1], c[2]),
        SharedShape::cuboid(h[0], h[1], h[2]),
    )
}

fn cylinder_z(c: [f32; 3], radius: f32, half_height: f32) -> (Isometry<f32>, SharedShape) {
    // parry's cylinders run along local y; turn them onto z.
    (
        Isometry::new(
            Vector::new(c[0], c[1], c[2]),
            Vector::new(FRAC_PI_2, 0.0, 0.0),
        ),
        SharedShape::cylinder(half_height, radius),
    )
}

/// The shape of each built-in class, in [`YCB7_NAMES`] order.
pub fn ycb7_shapes() -> Vec<SharedShape> {
    vec![
        // 003 cracker box: 62 x 157 x 207 mm.
        SharedShape::cuboid(0.031, 0.0785, 0.1035),
        // 004 sugar box: 38 x 89 x 175 mm.
        SharedShape::cuboid(0.019, 0.0445, 0.0875),
        // 006 mustard bottle: 99 x 59 x 191 mm, flattened body with an off-centre cap.
        SharedShape::compound(vec![
            cuboid([0.0, 0.0, -0.0205], [0.0495, 0.0295, 0.075]),
            cylinder_z([0.015, 0.0, 0.075], 0.016, 0.0205),
        ]),
        // 019 pitcher base: about 108 wide, 235 tall; body, neck, handle, spout.
        SharedShape::compound(vec![
            cylinder_z([0.0, 0.0, -0.0175], 0.04, 0.1),
            cylinder_z([0.0, 0.0, 0.1], 0.032, 0.0175),
            cuboid([0.048, 0.0, 0.03], [0.007, 0.012, 0.06]),
            cuboid([-0.045, 0.0, 0.105], [0.008, 0.01, 0.0125]),
        ]),
        // 021 bleach cleanser: 98 x 65 x 250 mm; body, neck, nozzle cap.
        SharedShape::compound(vec![
            cuboid([0.0, 0.0, -0.025], [0.049, 0.0325, 0.1]),
            cylinder_z([0.0, 0.0, 0.09], 0.017, 0.015),
            cuboid([0.01, 0.0, 0.115], [0.02, 0.012, 0.01]),
        ]),
        // 035 power drill: 165 x 124 x 188 mm; barrel, handle, battery block.
        SharedShape::compound(vec![
            cuboid([0.0, 0.0, 0.059], [0.0825, 0.03, 0.035]),
            cuboid([-0.025, 0.0, -0.013], [0.025, 0.022, 0.037]),
            cuboid([-0.02, 0.0, -0.072], [0.05, 0.062, 0.022]),
        ]),
        // 036 wood block: 85 x 85 x 200 mm.
        SharedShape::cuboid(0.0425, 0.0425, 0.1),
    ]
}

impl ObjectSource for Ycb7Primitives {
    fn load(&self) -> Result<ObjectSet> {
        let classes = ycb7_shapes()
            .into_iter()
            .zip(YCB7_NAMES.iter().zip(YCB7_MASSES))
            .map(|(shape, (name, mass))| ObjectClass::uniform(*name, shape, mass, FRICTION))
            .collect();
        ObjectSet::new("ycb7", classes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_and_masses_match_the_real_objects() {
        let set = Ycb7Primitives.load().unwrap();
        assert_eq!(set.len(), 7);
        // Outer sizes in mm, sorted, from ycb7.md (pitcher: about 108 x 235).
        let expected: [[f32; 3]; 7] = [
            [62.0, 157.0, 207.0],
            [38.0, 89.0, 175.0],
            [59.0, 99.0, 191.0],
            [24.0, 108.0, 235.0],
            [65.0, 98.0, 250.0],
            [124.0, 165.0, 188.0],
            [85.0, 85.0, 200.0],
        ];
        for (i, c) in set.classes().iter().enumerate() {
            assert_eq!(c.name, YCB7_NAMES[i]);
            assert!(
                (c.mass_properties.mass() - YCB7_MASSES[i]).abs() < 1e-4,
                "{}",
                c.name
            );
            let aabb = c.shape.compute_local_aabb();
            let mut size: Vec<f32> = (aabb.extents() * 1000.0).iter().copied().collect();
            size.sort_by(f32::total_cmp);
            let mut want = expected[i].to_vec();
            if i == 3 {
                // Pitcher: only width and height are known; check those two.
                assert!((size[1] - want[1]).abs() < 2.0 && (size[2] - want[2]).abs() < 2.0);
                continue;
            }
            want.sort_by(f32::total_cmp);
            for k in 0..3 {
                assert!(
                    (size[k] - want[k]).abs() < 1.0,
                    "{}: {size:?} vs {want:?}",
                    c.name
                );
            }
        }
    }
}
