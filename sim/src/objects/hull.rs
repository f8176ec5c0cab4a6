//! [`FastHull`]: parry's [`ConvexPolyhedron`] with its per-contact scans laid
//! out for vector instructions, computing exactly what parry computes.
//!
//! A step of a mesh pile spends about a quarter of its time in three linear
//! scans of each convex part: the support point (the vertex furthest along
//! a direction, GJK's inner loop), the support face (the face whose normal is
//! closest to a direction, for each contact manifold) and the part's
//! bounding box at its pose (every vertex rotated and translated, for each
//! pair of parts whose boxes may touch). parry runs them one vertex at a
//! time over an array of points. `FastHull` keeps the same vertices and face
//! normals as separate x, y and z arrays, padded to whole blocks of
//! [`LANES`], and runs each scan over a block at a time (in AVX2 registers
//! where the CPU has them, as plain per-lane Rust elsewhere) with the same
//! arithmetic in the same order per element (no fused multiply-add, as in
//! parry), so every scan returns the same bits: the same vertex or face (the
//! first of equal ones, as parry's strict `>` gives), the same box. Piles and
//! episodes are therefore bit for bit those of parry's shape (piles are
//! compared in the tests).
//!
//! Everything else (ray casts, point projection, mass, feature normals) is
//! parry's own code, run on the wrapped polyhedron or with `FastHull` as the
//! support map.

use rapier3d::na::Unit;
use rapier3d::parry::bounding_volume::{Aabb, BoundingSphere};
use rapier3d::parry::mass_properties::MassProperties;
use rapier3d::parry::query::details::local_ray_intersection_with_support_map_with_params;
use rapier3d::parry::query::gjk::VoronoiSimplex;
use rapier3d::parry::query::{PointProjection, PointQuery, Ray, RayCast, RayIntersection};
use rapier3d::parry::shape::{
    ConvexPolyhedron, FeatureId, PackedFeatureId, PolygonalFeature, PolygonalFeatureMap, Shape,
    ShapeType, SupportMap, TypedShape,
};
use rapier3d::prelude::{Isometry, Point, Real, SharedShape, Vector};

/// Whether the AVX2 scans can run here (checked once by std, then cached).
#[inline]
fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx2");
    #[cfg(not(target_arch = "x86_64"))]
    return false;
}

/// Elements per block of every scan (one AVX register).
pub const LANES: usize = 8;

/// Points or normals as three coordinate arrays, padded with copies of the
/// first element to a multiple of [`LANES`].
#[derive(Clone, Debug)]
struct Soa {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
}

impl Soa {
    fn new(items: impl ExactSizeIterator<Item = [f32; 3]> + Clone) -> Self {
        let n = items.len().max(1);
        let padded = n.div_ceil(LANES) * LANES;
        let first = items.clone().next().unwrap_or([0.0; 3]);
        let all = items.chain(std::iter::repeat(first)).take(padded);
        Self {
            x: all.clone().map(|p| p[0]).collect(),
            y: all.clone().map(|p| p[1]).collect(),
            z: all.map(|p| p[2]).collect(),
        }
    }

    fn blocks(&self) -> usize {
        self.x.len() / LANES
    }

    /// The index of the first element whose dot product with `d` is the
    /// largest, computed as parry's `point_cloud_support_point_id` does:
    /// `(x * dx + y * dy) + z * dz`, a later element winning only when
    /// strictly larger (so NaN products never win and a NaN first product
    /// gives 0). Padding copies element 0 and so never wins over it.
    #[inline]
    fn first_argmax(&self, d: &Vector<Real>) -> usize {
        self.first_argmax_on(d, has_avx2())
    }

    /// [`Self::first_argmax`] with AVX2 (which the caller checked the CPU
    /// has) or without.
    #[inline]
    fn first_argmax_on(&self, d: &Vector<Real>, avx2: bool) -> usize {
        #[cfg(not(target_arch = "x86_64"))]
        let _ = avx2;
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: the caller checked that the CPU has AVX2.
            return unsafe { self.first_argmax_avx2(d) };
        }
        let d0 = (self.x[0] * d.x + self.y[0] * d.y) + self.z[0] * d.z;
        let (best, index) = self.lane_maxima(d, d0);
        // Each lane holds the first occurrence of its largest value; the
        // first occurrence overall is the lowest index among the lanes
        // holding the overall largest.
        let mut k = 0;
        for j in 1..LANES {
            if best[j] > best[k] || (best[j] == best[k] && index[j] < index[k]) {
                k = j;
            }
        }
        index[k] as usize
    }

    /// [`Self::first_argmax`] in AVX registers, the lanes reduced in them too.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn first_argmax_avx2(&self, d: &Vector<Real>) -> usize {
        use std::arch::x86_64::*;
        let d0 = (self.x[0] * d.x + self.y[0] * d.y) + self.z[0] * d.z;
        let (best, index) = self.lane_maxima_avx2(d, d0);
        // The largest lane value (on +0 against -0 either: they compare
        // equal below), the lanes equal to it, their lowest index.
        let m = _mm256_max_ps(best, _mm256_permute2f128_ps::<1>(best, best));
        let m = _mm256_max_ps(m, _mm256_shuffle_ps::<0b01_00_11_10>(m, m));
        let m = _mm256_max_ps(m, _mm256_shuffle_ps::<0b10_11_00_01>(m, m));
        let at_max = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_EQ_OQ>(best, m));
        // Lanes not at the maximum get u32::MAX; NaN everywhere (a NaN first
        // product) leaves none, and parry then answers 0.
        let i = _mm256_or_si256(index, _mm256_xor_si256(at_max, _mm256_set1_epi32(-1)));
        let i = _mm256_min_epu32(i, _mm256_permute2x128_si256::<1>(i, i));
        let i = _mm256_min_epu32(i, _mm256_shuffle_epi32::<0b01_00_11_10>(i));
        let i = _mm256_min_epu32(i, _mm256_shuffle_epi32::<0b10_11_00_01>(i));
        let k = _mm256_cvtsi256_si32(i) as u32;
        if k == u32::MAX {
            0
        } else {
            k as usize
        }
    }

    /// Per lane, the largest dot product (starting from `d0`, replaced only
    /// by a strictly larger one) and the index of its first occurrence.
    #[inline]
    fn lane_maxima(&self, d: &Vector<Real>, d0: f32) -> ([f32; LANES], [u32; LANES]) {
        let mut best = [d0; LANES];
        let mut index = [0u32; LANES];
        for b in 0..self.blocks() {
            for j in 0..LANES {
                let i = b * LANES + j;
                let dot = (self.x[i] * d.x + self.y[i] * d.y) + self.z[i] * d.z;
                if dot > best[j] {
                    best[j] = dot;
                    index[j] = i as u32;
                }
            }
        }
        (best, index)
    }

    /// [`Self::lane_maxima`] with one AVX register per block.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn lane_maxima_avx2(
        &self,
        d: &Vector<Real>,
        d0: f32,
    ) -> (std::arch::x86_64::__m256, std::arch::x86_64::__m256i) {
        use std::arch::x86_64::*;
        let (dx, dy, dz) = (
            _mm256_set1_ps(d.x),
            _mm256_set1_ps(d.y),
            _mm256_set1_ps(d.z),
        );
        let mut best = _mm256_set1_ps(d0);
        let mut index = _mm256_setzero_si256();
        let mut at = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let step = _mm256_set1_epi32(LANES as i32);
        let (px, py, pz) = (self.x.as_ptr(), self.y.as_ptr(), self.z.as_ptr());
        for b in 0..self.blocks() {
            let o = b * LANES;
            // SAFETY (loads): within a whole block of the padded arrays.
            let x = _mm256_mul_ps(_mm256_loadu_ps(px.add(o)), dx);
            let y = _mm256_mul_ps(_mm256_loadu_ps(py.add(o)), dy);
            let z = _mm256_mul_ps(_mm256_loadu_ps(pz.add(o)), dz);
            let dot = _mm256_add_ps(_mm256_add_ps(x, y), z);
            // Ordered: false where either side is NaN, as parry's `>`.
            let gt = _mm256_cmp_ps::<_CMP_GT_OQ>(dot, best);
            best = _mm256_blendv_ps(best, dot, gt);
            index = _mm256_castps_si256(_mm256_blendv_ps(
                _mm256_castsi256_ps(index),
                _mm256_castsi256_ps(at),
                gt,
            ));
            at = _mm256_add_epi32(at, step);
        }
        (best, index)
    }
}

/// A convex part: parry's [`ConvexPolyhedron`] with vectorised support
/// point, support face and posed bounding box (the module documentation says
/// why and what stays the same). Cheap to clone only through [`SharedShape`].
#[derive(Clone, Debug)]
pub struct FastHull {
    poly: ConvexPolyhedron,
    points: Soa,
    normals: Soa,
}

impl FastHull {
    /// Wraps `poly`.
    pub fn new(poly: ConvexPolyhedron) -> Self {
        let points = Soa::new(poly.points().iter().map(|p| [p.x, p.y, p.z]));
        let normals = Soa::new(
            poly.faces()
                .iter()
                .map(|f| [f.normal.x, f.normal.y, f.normal.z]),
        );
        Self {
            poly,
            points,
            normals,
        }
    }

    /// The wrapped polyhedron.
    pub fn polyhedron(&self) -> &ConvexPolyhedron {
        &self.poly
    }

    /// `shape` as a shared `FastHull` when it is a convex polyhedron (a
    /// compound's parts each); any other shape unchanged.
    pub fn wrap(shape: SharedShape) -> SharedShape {
        if let Some(poly) = shape.as_convex_polyhedron() {
            return SharedShape::new(FastHull::new(poly.clone()));
        }
        match shape.as_compound() {
            Some(c) => SharedShape::compound(
                c.shapes()
                    .iter()
                    .map(|(pose, part)| (*pose, Self::wrap(part.clone())))
                    .collect(),
            ),
            None => shape,
        }
    }

    /// The convex polyhedron of `shape`: a parry polyhedron or a `FastHull`'s.
    pub fn polyhedron_of(shape: &dyn Shape) -> Option<&ConvexPolyhedron> {
        shape
            .as_convex_polyhedron()
            .or_else(|| shape.as_shape::<FastHull>().map(|h| &h.poly))
    }

    /// The bounding box of the vertices at `pos`, as parry's
    /// `point_cloud_aabb`: each vertex rotated by nalgebra's quaternion
    /// formula (`t = 2 q x v`, `v + w t + q x t`) and translated, then the
    /// running minimum and maximum with parry's comparisons (`<=` keeps the
    /// earlier). Only where a bound comes out as zero can the order of the
    /// comparisons matter (+0 against -0); such an axis is folded again in
    /// parry's order. (With NaN coordinates, a simulation already broken,
    /// the box may differ from parry's.)
    fn posed_aabb(&self, pos: &Isometry<Real>) -> Aabb {
        self.posed_aabb_on(pos, has_avx2())
    }

    /// [`Self::posed_aabb`] with AVX2 (which the caller checked the CPU
    /// has) or without.
    fn posed_aabb_on(&self, pos: &Isometry<Real>, avx2: bool) -> Aabb {
        let posed = |vx: f32, vy: f32, vz: f32| posed_point(pos, vx, vy, vz);
        let s = &self.points;
        let p0 = posed(s.x[0], s.y[0], s.z[0]);
        let (lo, hi) = self.lane_bounds(pos, p0, avx2);
        let mut mins = [0.0f32; 3];
        let mut maxs = [0.0f32; 3];
        for a in 0..3 {
            let fold = |v: &[f32; LANES], keep: fn(f32, f32) -> bool| {
                v.iter()
                    .skip(1)
                    .fold(v[0], |m, x| if keep(m, *x) { m } else { *x })
            };
            mins[a] = fold(&lo[a], |m, x| m <= x);
            maxs[a] = fold(&hi[a], |m, x| m >= x);
            if mins[a] == 0.0 || maxs[a] == 0.0 {
                // Signed zeros: the sequential fold decides which one stays.
                let n = self.poly.points().len();
                let (mut m, mut h) = (p0[a], p0[a]);
                for i in 1..n {
                    let v = posed(s.x[i], s.y[i], s.z[i])[a];
                    m = if m <= v { m } else { v };
                    h = if h >= v { h } else { v };
                }
                mins[a] = m;
                maxs[a] = h;
            }
        }
        Aabb::new(Point::from(mins), Point::from(maxs))
    }
}

/// `pos * (vx, vy, vz)` as nalgebra computes it for a unit quaternion and a
/// translation: `t = (q x v) * 2`, `((t * w) + q x t) + v`, plus the translation.
#[inline]
fn posed_point(pos: &Isometry<Real>, vx: f32, vy: f32, vz: f32) -> [f32; 3] {
    let q = pos.rotation.as_ref();
    let (qx, qy, qz, w) = (q.i, q.j, q.k, q.w);
    let t = pos.translation.vector;
    let two: f32 = 2.0;
    let tx = (qy * vz - qz * vy) * two;
    let ty = (qz * vx - qx * vz) * two;
    let tz = (qx * vy - qy * vx) * two;
    let cx = qy * tz - qz * ty;
    let cy = qz * tx - qx * tz;
    let cz = qx * ty - qy * tx;
    [
        (tx * w + cx + vx) + t.x,
        (ty * w + cy + vy) + t.y,
        (tz * w + cz + vz) + t.z,
    ]
}

impl FastHull {
    /// [`Self::lane_bounds`] with one AVX register per block.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn lane_bounds_avx2(
        &self,
        pos: &Isometry<Real>,
        p0: [f32; 3],
    ) -> ([[f32; LANES]; 3], [[f32; LANES]; 3]) {
        use std::arch::x86_64::*;
        let q = pos.rotation.as_ref();
        let t = pos.translation.vector;
        let s = &self.points;
        let (qx, qy, qz, w) = (
            _mm256_set1_ps(q.i),
            _mm256_set1_ps(q.j),
            _mm256_set1_ps(q.k),
            _mm256_set1_ps(q.w),
        );
        let (tx0, ty0, tz0) = (
            _mm256_set1_ps(t.x),
            _mm256_set1_ps(t.y),
            _mm256_set1_ps(t.z),
        );
        let two = _mm256_set1_ps(2.0);
        let mut lo = [
            _mm256_set1_ps(p0[0]),
            _mm256_set1_ps(p0[1]),
            _mm256_set1_ps(p0[2]),
        ];
        let mut hi = lo;
        let (px, py, pz) = (s.x.as_ptr(), s.y.as_ptr(), s.z.as_ptr());
        for b in 0..s.blocks() {
            let o = b * LANES;
            // SAFETY (loads): within a whole block of the padded arrays.
            let (vx, vy, vz) = (
                _mm256_loadu_ps(px.add(o)),
                _mm256_loadu_ps(py.add(o)),
                _mm256_loadu_ps(pz.add(o)),
            );
            let tx = _mm256_mul_ps(
                _mm256_sub_ps(_mm256_mul_ps(qy, vz), _mm256_mul_ps(qz, vy)),
                two,
            );
            let ty = _mm256_mul_ps(
                _mm256_sub_ps(_mm256_mul_ps(qz, vx), _mm256_mul_ps(qx, vz)),
                two,
            );
            let tz = _mm256_mul_ps(
                _mm256_sub_ps(_mm256_mul_ps(qx, vy), _mm256_mul_ps(qy, vx)),
                two,
            );
            let cx = _mm256_sub_ps(_mm256_mul_ps(qy, tz), _mm256_mul_ps(qz, ty));
            let cy = _mm256_sub_ps(_mm256_mul_ps(qz, tx), _mm256_mul_ps(qx, tz));
            let cz = _mm256_sub_ps(_mm256_mul_ps(qx, ty), _mm256_mul_ps(qy, tx));
            let p = [
                _mm256_add_ps(
                    _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(tx, w), cx), vx),
                    tx0,
                ),
                _mm256_add_ps(
                    _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(ty, w), cy), vy),
                    ty0,
                ),
                _mm256_add_ps(
                    _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(tz, w), cz), vz),
                    tz0,
                ),
            ];
            for a in 0..3 {
                // vminps/vmaxps return the second operand on a tie.
                lo[a] = _mm256_min_ps(p[a], lo[a]);
                hi[a] = _mm256_max_ps(p[a], hi[a]);
            }
        }
        let mut l = [[0.0f32; LANES]; 3];
        let mut u = [[0.0f32; LANES]; 3];
        for a in 0..3 {
            _mm256_storeu_ps(l[a].as_mut_ptr(), lo[a]);
            _mm256_storeu_ps(u[a].as_mut_ptr(), hi[a]);
        }
        (l, u)
    }

    /// Per lane and axis, the running minimum and maximum of the posed
    /// vertices from `p0`, with parry's rule (the earlier value stays on a
    /// tie), with AVX2 (which the caller checked the CPU has) or without.
    #[inline]
    fn lane_bounds(
        &self,
        pos: &Isometry<Real>,
        p0: [f32; 3],
        avx2: bool,
    ) -> ([[f32; LANES]; 3], [[f32; LANES]; 3]) {
        #[cfg(not(target_arch = "x86_64"))]
        let _ = avx2;
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: the caller checked that the CPU has AVX2.
            return unsafe { self.lane_bounds_avx2(pos, p0) };
        }
        let s = &self.points;
        let mut lo = [[p0[0]; LANES], [p0[1]; LANES], [p0[2]; LANES]];
        let mut hi = lo;
        for b in 0..s.blocks() {
            for j in 0..LANES {
                let i = b * LANES + j;
                let p = posed_point(pos, s.x[i], s.y[i], s.z[i]);
                for a in 0..3 {
                    lo[a][j] = if lo[a][j] <= p[a] { lo[a][j] } else { p[a] };
                    hi[a][j] = if hi[a][j] >= p[a] { hi[a][j] } else { p[a] };
                }
            }
        }
        (lo, hi)
    }
}

impl SupportMap for FastHull {
    #[inline]
    fn local_support_point(&self, dir: &Vector<Real>) -> Point<Real> {
        self.poly.points()[self.points.first_argmax(dir)]
    }
}

impl PolygonalFeatureMap for FastHull {
    /// parry's `ConvexPolyhedron::local_support_feature` with the face search
    /// vectorised: the same face, the same first four vertices and edges.
    fn local_support_feature(&self, dir: &Unit<Vector<Real>>, out_feature: &mut PolygonalFeature) {
        let best_fid = self.normals.first_argmax(dir.as_ref());
        let face = &self.poly.faces()[best_fid];
        let i1 = face.first_vertex_or_edge as usize;
        let num_vertices = (face.num_vertices_or_edges as usize).min(4);
        let i2 = i1 + num_vertices;
        let vertices = &self.poly.vertices_adj_to_face()[i1..i2];
        let edges = &self.poly.edges_adj_to_face()[i1..i2];
        for (i, (vid, eid)) in vertices.iter().zip(edges).enumerate() {
            out_feature.vertices[i] = self.poly.points()[*vid as usize];
            out_feature.vids[i] = PackedFeatureId::vertex(*vid);
            out_feature.eids[i] = PackedFeatureId::edge(*eid);
        }
        out_feature.fid = PackedFeatureId::face(best_fid as u32);
        out_feature.num_vertices = num_vertices;
    }

    fn is_convex_polyhedron(&self) -> bool {
        true
    }
}

impl RayCast for FastHull {
    /// parry's ray cast of a convex polyhedron (GJK on its support map).
    fn cast_local_ray_and_get_normal(
        &self,
        ray: &Ray,
        max_time_of_impact: Real,
        solid: bool,
    ) -> Option<RayIntersection> {
        local_ray_intersection_with_support_map_with_params(
            self,
            &mut VoronoiSimplex::new(),
            ray,
            max_time_of_impact,
            solid,
        )
    }
}

impl PointQuery for FastHull {
    fn project_local_point(&self, point: &Point<Real>, solid: bool) -> PointProjection {
        self.poly.project_local_point(point, solid)
    }

    fn project_local_point_and_get_feature(
        &self,
        point: &Point<Real>,
    ) -> (PointProjection, FeatureId) {
        self.poly.project_local_point_and_get_feature(point)
    }
}

impl Shape for FastHull {
    fn compute_local_aabb(&self) -> Aabb {
        self.poly.compute_local_aabb()
    }

    fn compute_local_bounding_sphere(&self) -> BoundingSphere {
        self.poly.compute_local_bounding_sphere()
    }

    fn compute_aabb(&self, position: &Isometry<Real>) -> Aabb {
        self.posed_aabb(position)
    }

    fn clone_dyn(&self) -> Box<dyn Shape> {
        Box::new(self.clone())
    }

    fn scale_dyn(&self, scale: &Vector<Real>, _num_subdivisions: u32) -> Option<Box<dyn Shape>> {
        Some(Box::new(FastHull::new(self.poly.clone().scaled(scale)?)))
    }

    fn mass_properties(&self, density: Real) -> MassProperties {
        self.poly.mass_properties(density)
    }

    fn is_convex(&self) -> bool {
        true
    }

    fn shape_type(&self) -> ShapeType {
        ShapeType::Custom
    }

    fn as_typed_shape(&self) -> TypedShape<'_> {
        TypedShape::Custom(self)
    }

    fn ccd_thickness(&self) -> Real {
        self.poly.ccd_thickness()
    }

    fn ccd_angular_thickness(&self) -> Real {
        self.poly.ccd_angular_thickness()
    }

    fn as_support_map(&self) -> Option<&dyn SupportMap> {
        Some(self as &dyn SupportMap)
    }

    fn as_polygonal_feature_map(&self) -> Option<(&dyn PolygonalFeatureMap, Real)> {
        Some((self as &dyn PolygonalFeatureMap, 0.0))
    }

    fn feature_normal_at_point(
        &self,
        feature: FeatureId,
        _point: &Point<Real>,
    ) -> Option<Unit<Vector<Real>>> {
        self.poly.feature_normal(feature)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rapier3d::na::UnitQuaternion;
    use rapier3d::parry::bounding_volume::details::point_cloud_aabb;

    fn random_hull(rng: &mut ChaCha8Rng, n: usize) -> ConvexPolyhedron {
        let pts: Vec<Point<f32>> = (0..n)
            .map(|_| {
                Point::new(
                    rng.gen_range(-0.1..0.1),
                    rng.gen_range(-0.05..0.05),
                    rng.gen_range(-0.02..0.2),
                )
            })
            .collect();
        ConvexPolyhedron::from_convex_hull(&pts).expect("a hull")
    }

    fn directions(rng: &mut ChaCha8Rng) -> Vec<Vector<f32>> {
        let mut d: Vec<Vector<f32>> = (0..200)
            .map(|_| {
                Vector::new(
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                )
            })
            .collect();
        // Axis directions and zero: where ties between vertices are common.
        for a in 0..3 {
            let mut v = Vector::zeros();
            v[a] = 1.0;
            d.push(v);
            d.push(-v);
        }
        d.push(Vector::zeros());
        d
    }

    /// The scan paths this CPU can run: without AVX2, and with it where present.
    fn paths() -> Vec<bool> {
        let mut p = vec![false];
        if has_avx2() {
            p.push(true);
        }
        p
    }

    fn same_aabb(a: &Aabb, b: &Aabb) -> bool {
        a.mins.iter().chain(a.maxs.iter()).map(|v| v.to_bits()).eq(b
            .mins
            .iter()
            .chain(b.maxs.iter())
            .map(|v| v.to_bits()))
    }

    #[test]
    fn scans_return_parrys_bits() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        // A box (ties in axis directions) and hulls of several sizes, some
        // not a whole number of blocks.
        let cube: Vec<Point<f32>> = (0..8)
            .map(|i| {
                let s = |k: usize| if i >> k & 1 == 1 { 0.05 } else { -0.05 };
                Point::new(s(0), s(1), s(2))
            })
            .collect();
        let mut hulls = vec![ConvexPolyhedron::from_convex_hull(&cube).expect("cube")];
        for n in [5, 9, 16, 31, 48, 120] {
            hulls.push(random_hull(&mut rng, n));
        }
        for poly in hulls {
            let fast = FastHull::new(poly.clone());
            for d in directions(&mut rng) {
                let a = poly.local_support_point(&d);
                let b = fast.local_support_point(&d);
                assert_eq!(
                    a.coords.map(f32::to_bits),
                    b.coords.map(f32::to_bits),
                    "dir {d:?}"
                );
                if let Some(u) = Unit::try_new(d, 1e-6) {
                    let (mut fa, mut fb) =
                        (PolygonalFeature::default(), PolygonalFeature::default());
                    poly.local_support_feature(&u, &mut fa);
                    fast.local_support_feature(&u, &mut fb);
                    assert_eq!(fa.fid, fb.fid);
                    assert_eq!(fa.num_vertices, fb.num_vertices);
                    assert_eq!(fa.vids, fb.vids);
                    assert_eq!(fa.eids, fb.eids);
                    assert_eq!(fa.vertices, fb.vertices);
                    for avx2 in paths() {
                        let face = fast.normals.first_argmax_on(&d, avx2);
                        assert_eq!(PackedFeatureId::face(face as u32), fa.fid, "avx2 {avx2}");
                    }
                }
                for avx2 in paths() {
                    let i = fast.points.first_argmax_on(&d, avx2);
                    assert_eq!(poly.points()[i], a, "avx2 {avx2}, dir {d:?}");
                }
            }
            let mut poses = vec![Isometry::identity(), Isometry::translation(0.0, 0.0, -0.05)];
            for _ in 0..200 {
                let rot = UnitQuaternion::from_euler_angles(
                    rng.gen_range(-3.2..3.2),
                    rng.gen_range(-1.6..1.6),
                    rng.gen_range(-3.2..3.2),
                );
                let t = Vector::new(
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(0.0..0.5),
                );
                poses.push(Isometry::from_parts(t.into(), rot));
            }
            for pos in poses {
                let want = point_cloud_aabb(&pos, poly.points());
                assert!(same_aabb(&want, &poly.compute_aabb(&pos)));
                assert!(same_aabb(&want, &fast.compute_aabb(&pos)), "pose {pos:?}");
                for avx2 in paths() {
                    assert!(
                        same_aabb(&want, &fast.posed_aabb_on(&pos, avx2)),
                        "avx2 {avx2}"
                    );
                }
            }
        }
    }

    #[test]
    fn wrapping_keeps_parts_and_poses() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let a = SharedShape::new(random_hull(&mut rng, 20));
        let b = SharedShape::new(random_hull(&mut rng, 30));
        let pose = Isometry::translation(0.01, 0.0, 0.02);
        let c = FastHull::wrap(SharedShape::compound(vec![
            (Isometry::identity(), a),
            (pose, b),
        ]));
        let parts = c.as_compound().expect("a compound").shapes();
        assert_eq!(parts.len(), 2);
        assert_eq!(parts[1].0, pose);
        for (_, p) in parts {
            assert!(p.as_shape::<FastHull>().is_some());
            assert!(FastHull::polyhedron_of(&**p).is_some());
        }
        let ball = FastHull::wrap(SharedShape::ball(0.1));
        assert!(ball.as_ball().is_some());
    }
}
