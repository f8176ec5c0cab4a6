//! Grasp geometry: the suction orientation formula and candidate points.

use rapier3d::na::{Quaternion, UnitQuaternion, Vector3};

/// The paper's minimal rotation taking `v_g` onto `v_s`:
/// `[qx, qy, qz] = v_g x v_s`, `qw = sqrt(|v_g|^2 |v_s|^2) + v_g . v_s`,
/// normalised (DESIGN.md: the product, not the sum of squares). For exactly
/// opposite vectors the formula degenerates; a half turn about an axis
/// perpendicular to `v_g` is returned.
pub fn minimal_rotation(v_g: &Vector3<f64>, v_s: &Vector3<f64>) -> UnitQuaternion<f64> {
    let xyz = v_g.cross(v_s);
    let w = (v_g.norm_squared() * v_s.norm_squared()).sqrt() + v_g.dot(v_s);
    let q = Quaternion::new(w, xyz.x, xyz.y, xyz.z);
    if q.norm() < 1e-12 * v_g.norm() * v_s.norm() || q.norm() < 1e-15 {
        let perp = if v_g.x.abs() < 0.9 {
            v_g.cross(&Vector3::x())
        } else {
            v_g.cross(&Vector3::y())
        };
        return UnitQuaternion::from_axis_angle(
            &rapier3d::na::Unit::new_normalize(perp),
            std::f64::consts::PI,
        );
    }
    UnitQuaternion::new_normalize(q)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formula_aligns_vectors_minimally() {
        let cases = [
            (Vector3::z(), Vector3::new(0.3, -0.2, 0.9)),
            (Vector3::new(1.0, 2.0, 3.0), Vector3::new(-0.5, 0.1, 2.0)),
            (Vector3::z(), Vector3::z()),
            (Vector3::z(), -Vector3::z()),
        ];
        for (a, b) in cases {
            let q = minimal_rotation(&a, &b);
            let rotated = q * a.normalize();
            assert!(
                (rotated - b.normalize()).norm() < 1e-9,
                "{a} -> {b}: {rotated}"
            );
            if a.cross(&b).norm() > 1e-9 {
                // Minimal: the rotation angle equals the angle between the vectors,
                // and the axis is perpendicular to both.
                assert!((q.angle() - a.angle(&b)).abs() < 1e-9);
                let axis = q.axis().unwrap().into_inner();
                assert!(axis.dot(&a).abs() < 1e-9 && axis.dot(&b).abs() < 1e-9);
            }
        }
        // The literal formula, checked on one case by hand: z onto x is a
        // quarter turn about +y: q = (0, 1, 0, 1)/sqrt(2) in (x, y, z, w).
        let q = minimal_rotation(&Vector3::z(), &Vector3::x());
        let s = 0.5f64.sqrt();
        assert!((q.j - s).abs() < 1e-12 && (q.w - s).abs() < 1e-12 && q.i.abs() < 1e-12);
    }
}
