//! Pose estimation of a mapped object against its class's model (paper
//! section III-B, after MoreFusion's registration and its CAD alignment):
//! point-to-point ICP of the object's mapped surface onto the model's
//! surface from several starting orientations, each result scored by the
//! share of mapped points the posed model explains (inliers) less the
//! share of the posed model that lies in space the map knows is free.
//! Agreeing estimates from successive rounds let the map replace the object
//! by its model ([`Agreement`]).
//!
//! Everything is synchronous and deterministic.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// A class's model: points on its outer surface in the object's frame.
#[derive(Clone, Debug)]
pub struct Model {
    points: Vec<Point3<f64>>,
    /// At most [`Model::SPARSE`] of them, evenly strided: the free-space test.
    sparse: Vec<Point3<f64>>,
    /// Geometrically symmetric: poses compare by ADD-S instead of ADD.
    pub symmetric: bool,
    nearest: NearestGrid,
}

/// At most `n` of `points`, evenly strided.
fn strided(points: &[Point3<f64>], n: usize) -> Vec<Point3<f64>> {
    let step = points.len().div_ceil(n.max(1)).max(1);
    points.iter().step_by(step).copied().collect()
}

impl Model {
    /// Points of a model the free-space test looks at.
    pub const SPARSE: usize = 400;

    /// A model from surface points (object frame). Panics on no points.
    pub fn new(points: Vec<Point3<f64>>, symmetric: bool) -> Self {
        assert!(!points.is_empty(), "a model needs surface points");
        let nearest = NearestGrid::new(&points, 0.004, 0.08);
        Self {
            sparse: strided(&points, Self::SPARSE),
            points,
            symmetric,
            nearest,
        }
    }

    pub fn points(&self) -> &[Point3<f64>] {
        &self.points
    }

    /// The model point nearest to `p` (object frame) and its distance. Exact
    /// within a few millimetres near the model, an upper bound far from it.
    pub fn nearest(&self, p: &Point3<f64>) -> (Point3<f64>, f64) {
        let q = self.points[self.nearest.get(p)];
        (q, (q - p).norm())
    }

    /// Mean distance between the model's points posed by `a` and by `b`
    /// (ADD, Hinterstoisser et al.).
    pub fn add(&self, a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
        let d = a.inverse() * b;
        self.points.iter().map(|p| (d * p - p).norm()).sum::<f64>() / self.points.len() as f64
    }

    /// Mean distance from each point posed by `b` to the nearest point
    /// posed by `a` (ADD-S, for symmetric objects).
    pub fn add_s(&self, a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
        let d = a.inverse() * b;
        self.points
            .iter()
            .map(|p| self.nearest(&(d * p)).1)
            .sum::<f64>()
            / self.points.len() as f64
    }

    /// ADD-S for symmetric models, ADD otherwise.
    pub fn distance(&self, a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
        if self.symmetric {
            self.add_s(a, b)
        } else {
            self.add(a, b)
        }
    }
}

/// For each cell of a grid around the model, the index of (about) the
/// nearest model point: seeded with the points' own cells, then spread by
/// two raster sweeps over the 26-neighbourhood (a vector-propagation
/// distance transform, Danielsson 1980).
#[derive(Clone, Debug)]
struct NearestGrid {
    min: Point3<f64>,
    cell: f64,
    dims: [usize; 3],
    nearest: Vec<u32>,
}

impl NearestGrid {
    fn new(points: &[Point3<f64>], cell: f64, margin: f64) -> Self {
        let mut lo = points[0];
        let mut hi = points[0];
        for p in points {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        let min = lo - Vector3::repeat(margin);
        let dims = [0, 1, 2].map(|i| ((hi[i] - lo[i] + 2.0 * margin) / cell).ceil() as usize + 1);
        let n = dims[0] * dims[1] * dims[2];
        let mut g = Self {
            min,
            cell,
            dims,
            nearest: vec![u32::MAX; n],
        };
        let centre = |g: &Self, i: usize| {
            let (x, y, z) = (
                i % g.dims[0],
                (i / g.dims[0]) % g.dims[1],
                i / (g.dims[0] * g.dims[1]),
            );
            g.min + Vector3::new(x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5) * g.cell
        };
        let mut dist = vec![f64::INFINITY; n];
        for (k, p) in points.iter().enumerate() {
            let i = g.index(p);
            let d = (centre(&g, i) - p).norm();
            if d < dist[i] {
                dist[i] = d;
                g.nearest[i] = k as u32;
            }
        }
        let [nx, ny, nz] = dims;
        for pass in 0..2 {
            let order: Box<dyn Iterator<Item = usize>> = if pass == 0 {
                Box::new(0..n)
            } else {
                Box::new((0..n).rev())
            };
            for i in order {
                let (x, y, z) = (i % nx, (i / nx) % ny, i / (nx * ny));
                let c = centre(&g, i);
                for dz in -1i64..=1 {
                    for dy in -1i64..=1 {
                        for dx in -1i64..=1 {
                            let (a, b, e) = (x as i64 + dx, y as i64 + dy, z as i64 + dz);
                            if a < 0
                                || b < 0
                                || e < 0
                                || a >= nx as i64
                                || b >= ny as i64
                                || e >= nz as i64
                            {
                                continue;
                            }
                            let j = (e as usize * ny + b as usize) * nx + a as usize;
                            let k = g.nearest[j];
                            if k == u32::MAX || k == g.nearest[i] {
                                continue;
                            }
                            let d = (points[k as usize] - c).norm();
                            if d < dist[i] {
                                dist[i] = d;
                                g.nearest[i] = k;
                            }
                        }
                    }
                }
            }
        }
        g
    }

    /// The cell holding `p`, clamped to the grid.
    fn index(&self, p: &Point3<f64>) -> usize {
        let c = |i: usize| {
            let v = ((p[i] - self.min[i]) / self.cell).floor();
            (v.max(0.0) as usize).min(self.dims[i] - 1)
        };
        (c(2) * self.dims[1] + c(1)) * self.dims[0] + c(0)
    }

    fn get(&self, p: &Point3<f64>) -> usize {
        self.nearest[self.index(p)] as usize
    }
}

/// How poses are searched and scored.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseConfig {
    /// Rotations about the vertical tried for each of the 24 axis-aligned
    /// starting orientations.
    pub yaw_starts: usize,
    /// ICP iterations per start.
    pub iterations: usize,
    /// Correspondences farther than this are dropped; it shrinks linearly
    /// to `inlier_distance` over the iterations (m).
    pub max_correspondence: f64,
    /// A mapped point within this of the posed model is explained (m).
    pub inlier_distance: f64,
    /// Weight of the share of model points in known-free space.
    pub free_weight: f64,
    /// Mapped points used, at most (evenly strided).
    pub max_points: usize,
    /// Starts whose result (best by inliers) is scored in full.
    pub scored_starts: usize,
}

impl Default for PoseConfig {
    /// 48 starts of 20 iterations on 150 points: on piles 9003-9012 as
    /// good as 72 starts on 250 points (mean ADD-S of the replaced objects
    /// 7.9 mm both) at about half the time; 12 or 15 iterations were worse
    /// (9.7-10.3 mm).
    fn default() -> Self {
        Self {
            yaw_starts: 2,
            iterations: 20,
            max_correspondence: 0.04,
            inlier_distance: 0.01,
            free_weight: 1.0,
            max_points: 150,
            scored_starts: 8,
        }
    }
}

/// One pose estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseEstimate {
    /// Object frame to world.
    pub pose: Isometry3<f64>,
    /// Share of mapped points within `inlier_distance` of the posed model.
    pub inliers: f64,
    /// Share of the posed model's points in known-free space.
    pub in_free: f64,
    /// `inliers - free_weight * in_free`.
    pub score: f64,
}

/// The 24 rotations that map the coordinate axes onto each other.
pub fn axis_rotations() -> Vec<Rotation3<f64>> {
    let axes: [Vector3<f64>; 6] = [
        Vector3::x(),
        -Vector3::x(),
        Vector3::y(),
        -Vector3::y(),
        Vector3::z(),
        -Vector3::z(),
    ];
    let mut out = Vec::with_capacity(24);
    for a in &axes {
        for b in &axes {
            if a.dot(b).abs() > 0.5 {
                continue;
            }
            let c = a.cross(b);
            out.push(Rotation3::from_basis_unchecked(&[*a, *b, c]));
        }
    }
    out
}

/// Estimates the pose of `model` that explains `observed` (the object's
/// mapped surface points, world frame). `is_free(p)` says whether the map
/// knows the world point `p` to be free. Uses at most `cfg.max_points` of
/// the points; of the ICP results from all starts, the
/// `cfg.scored_starts` with the most inliers are scored in full and the
/// best-scoring one is returned. `None` for fewer than 3 observed points.
pub fn estimate_pose(
    observed: &[Point3<f64>],
    model: &Model,
    is_free: impl Fn(&Point3<f64>) -> bool,
    cfg: &PoseConfig,
) -> Option<PoseEstimate> {
    rank_poses(observed, model, is_free, cfg).into_iter().next()
}

/// The hypotheses [`estimate_pose`] scores in full (`cfg.scored_starts`
/// of them, fewer only with fewer starts), best score first; empty for
/// fewer than 3 observed points. The runners-up tell how ambiguous the
/// best one is ([`Agreement::margin`]).
pub fn rank_poses(
    observed: &[Point3<f64>],
    model: &Model,
    is_free: impl Fn(&Point3<f64>) -> bool,
    cfg: &PoseConfig,
) -> Vec<PoseEstimate> {
    if observed.len() < 3 {
        return Vec::new();
    }
    let observed = strided(observed, cfg.max_points);
    let observed = &observed[..];
    let centroid =
        observed.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / observed.len() as f64;
    let model_centroid = model
        .points
        .iter()
        .fold(Vector3::zeros(), |a, p| a + p.coords)
        / model.points.len() as f64;
    // Every start's ICP result by its inliers; the free-space test (the
    // costly part of the score) only for the best few.
    let mut results: Vec<(f64, Isometry3<f64>)> = Vec::new();
    for r in axis_rotations() {
        for y in 0..cfg.yaw_starts.max(1) {
            let yaw = std::f64::consts::FRAC_PI_2 * y as f64 / cfg.yaw_starts.max(1) as f64;
            let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
                * UnitQuaternion::from_rotation_matrix(&r);
            let t = centroid - rot * model_centroid;
            let start = Isometry3::from_parts(Translation3::from(t), rot);
            let pose = icp(observed, model, start, cfg);
            results.push((inlier_share(observed, model, &pose, cfg), pose));
        }
    }
    results.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut scored: Vec<PoseEstimate> = results
        .iter()
        .take(cfg.scored_starts.max(1))
        .map(|(_, pose)| score(observed, model, pose, &is_free, cfg))
        .collect();
    // Among equal scores the later start first (as `max_by` picked it
    // before the runners-up were kept).
    scored.reverse();
    scored.sort_by(|a, b| b.score.total_cmp(&a.score));
    scored
}

/// Point-to-point ICP from `start`: each observed point is matched to its
/// nearest model point, and the rigid motion that best aligns the pairs
/// (Kabsch) becomes the next pose.
pub fn icp(
    observed: &[Point3<f64>],
    model: &Model,
    start: Isometry3<f64>,
    cfg: &PoseConfig,
) -> Isometry3<f64> {
    let mut pose = start;
    let n = cfg.iterations.max(1);
    for it in 0..n {
        let f = it as f64 / (n - 1).max(1) as f64;
        let max_d = cfg.max_correspondence + (cfg.inlier_distance - cfg.max_correspondence) * f;
        let inv = pose.inverse();
        let pairs: Vec<(Point3<f64>, Point3<f64>)> = observed
            .iter()
            .filter_map(|o| {
                let (m, d) = model.nearest(&(inv * o));
                (d <= max_d).then_some((m, *o))
            })
            .collect();
        let Some(next) = kabsch(&pairs) else { break };
        pose = next;
    }
    pose
}

/// The rigid motion `T` minimising `sum |T a - b|^2` over the pairs
/// `(a, b)`; `None` for fewer than 3 pairs.
pub fn kabsch(pairs: &[(Point3<f64>, Point3<f64>)]) -> Option<Isometry3<f64>> {
    if pairs.len() < 3 {
        return None;
    }
    let n = pairs.len() as f64;
    let ca = pairs
        .iter()
        .fold(Vector3::zeros(), |s, (a, _)| s + a.coords)
        / n;
    let cb = pairs
        .iter()
        .fold(Vector3::zeros(), |s, (_, b)| s + b.coords)
        / n;
    let mut h = Matrix3::zeros();
    for (a, b) in pairs {
        h += (a.coords - ca) * (b.coords - cb).transpose();
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (v_t.transpose() * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = v_t.transpose() * d * u.transpose();
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = cb - rot * ca;
    Some(Isometry3::from_parts(Translation3::from(t), rot))
}

/// The share of `observed` within `inlier_distance` of the model posed by `pose`.
fn inlier_share(
    observed: &[Point3<f64>],
    model: &Model,
    pose: &Isometry3<f64>,
    cfg: &PoseConfig,
) -> f64 {
    let inv = pose.inverse();
    observed
        .iter()
        .filter(|o| model.nearest(&(inv * *o)).1 <= cfg.inlier_distance)
        .count() as f64
        / observed.len() as f64
}

/// Scores `pose` (see [`PoseEstimate`]; the free-space share over the
/// model's sparse points).
pub fn score(
    observed: &[Point3<f64>],
    model: &Model,
    pose: &Isometry3<f64>,
    is_free: impl Fn(&Point3<f64>) -> bool,
    cfg: &PoseConfig,
) -> PoseEstimate {
    let inliers = inlier_share(observed, model, pose, cfg);
    let in_free = model
        .sparse
        .iter()
        .filter(|p| is_free(&(pose * *p)))
        .count() as f64
        / model.sparse.len() as f64;
    PoseEstimate {
        pose: *pose,
        inliers,
        in_free,
        score: inliers - cfg.free_weight * in_free,
    }
}

/// Successive estimates of one object, and whether they agree enough for
/// the map to replace the object by its model: the last two estimates
/// within `add` (ADD) of each other, or `add_s` (ADD-S) for symmetric
/// classes (MoreFusion: 0.02 and 0.01 m), and the last one unambiguous:
/// no hypothesis that disagrees with it scores within `min_margin` of it.
/// (Two rounds on the same growing map agree on a wrong pose as readily as
/// on a right one when the part that tells them apart, such as a handle,
/// is hidden; such an object keeps its estimate but is not replaced.)
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Agreement {
    pub add: f64,
    pub add_s: f64,
    /// Score lead over the best disagreeing hypothesis (see
    /// [`PoseEstimate::score`]; 0 turns the check off).
    pub min_margin: f64,
}

impl Default for Agreement {
    fn default() -> Self {
        Self {
            add: 0.02,
            add_s: 0.01,
            min_margin: 0.1,
        }
    }
}

impl Agreement {
    /// Whether estimates `a` and `b` of `model` agree.
    pub fn agree(&self, model: &Model, a: &Isometry3<f64>, b: &Isometry3<f64>) -> bool {
        if model.symmetric {
            model.add_s(a, b) < self.add_s
        } else {
            model.add(a, b) < self.add
        }
    }

    /// The best hypothesis's score lead over the best one of `ranked`
    /// (best first, as [`rank_poses`] gives them) that disagrees with it;
    /// infinite when none does, `None` when `ranked` is empty.
    pub fn margin(&self, model: &Model, ranked: &[PoseEstimate]) -> Option<f64> {
        let best = ranked.first()?;
        Some(
            ranked[1..]
                .iter()
                .find(|h| !self.agree(model, &best.pose, &h.pose))
                .map_or(f64::INFINITY, |h| best.score - h.score),
        )
    }

    /// Whether the object may be replaced: `prev` and the best of `ranked`
    /// agree and the best is unambiguous by `min_margin`.
    pub fn replace(&self, model: &Model, prev: &Isometry3<f64>, ranked: &[PoseEstimate]) -> bool {
        match (ranked.first(), self.margin(model, ranked)) {
            (Some(best), Some(margin)) => {
                self.agree(model, prev, &best.pose) && margin >= self.min_margin
            }
            _ => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points on the surface of a `2a x 2b x 2c` box, `step` apart.
    fn box_points(a: f64, b: f64, c: f64, step: f64) -> Vec<Point3<f64>> {
        let mut out = Vec::new();
        let range = |h: f64| {
            let n = (2.0 * h / step).round() as usize;
            (0..=n).map(move |i| -h + 2.0 * h * i as f64 / n as f64)
        };
        for x in range(a) {
            for y in range(b) {
                out.push(Point3::new(x, y, c));
                out.push(Point3::new(x, y, -c));
            }
            for z in range(c) {
                out.push(Point3::new(x, b, z));
                out.push(Point3::new(x, -b, z));
            }
        }
        for y in range(b) {
            for z in range(c) {
                out.push(Point3::new(a, y, z));
                out.push(Point3::new(-a, y, z));
            }
        }
        out
    }

    #[test]
    fn kabsch_recovers_a_known_motion() {
        let t = Isometry3::new(Vector3::new(0.1, -0.2, 0.3), Vector3::new(0.3, -0.5, 1.1));
        let pts = box_points(0.05, 0.03, 0.02, 0.01);
        let pairs: Vec<_> = pts.iter().map(|p| (*p, t * p)).collect();
        let got = kabsch(&pairs).unwrap();
        assert!((got.translation.vector - t.translation.vector).norm() < 1e-9);
        assert!(got.rotation.angle_to(&t.rotation) < 1e-9);
    }

    #[test]
    fn the_nearest_grid_finds_the_nearest_model_point() {
        let m = Model::new(box_points(0.05, 0.03, 0.02, 0.005), false);
        for p in [[0.0, 0.0, 0.021], [0.07, 0.01, 0.0], [-0.02, 0.05, -0.01]] {
            let p = Point3::new(p[0], p[1], p[2]);
            let exact = m
                .points()
                .iter()
                .map(|q| (q - p).norm())
                .fold(f64::INFINITY, f64::min);
            let (_, d) = m.nearest(&p);
            assert!(d <= exact + 0.003, "{p}: {d} vs {exact}");
        }
    }

    #[test]
    fn add_and_add_s() {
        let m = Model::new(box_points(0.05, 0.03, 0.02, 0.005), true);
        let a = Isometry3::identity();
        let b = Isometry3::translation(0.01, 0.0, 0.0);
        assert!((m.add(&a, &b) - 0.01).abs() < 1e-9);
        // A box turned half a turn about z is the same box: ADD is large,
        // ADD-S about zero.
        let c = Isometry3::rotation(Vector3::z() * std::f64::consts::PI);
        assert!(m.add(&a, &c) > 0.03);
        assert!(m.add_s(&a, &c) < 0.002);
        assert!(Agreement::default().agree(&m, &a, &c));
    }

    #[test]
    fn a_partial_view_of_a_box_is_registered_from_the_starts() {
        // Only the top and two sides are seen, as from a camera above.
        let model = Model::new(box_points(0.08, 0.05, 0.03, 0.005), false);
        let truth = Isometry3::from_parts(
            Translation3::new(0.5, 0.02, 0.03),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 0.7),
        );
        let observed: Vec<Point3<f64>> = model
            .points()
            .iter()
            .filter(|p| p.z > 0.029 || p.x > 0.079 || p.y > 0.049)
            .map(|p| truth * p)
            .collect();
        // Below the ground is free only where nothing is (no free space
        // known here): the inliers decide.
        let e = estimate_pose(&observed, &model, |_| false, &PoseConfig::default()).unwrap();
        assert!(e.inliers > 0.95, "{e:?}");
        // A box has four poses that explain a view of it equally well;
        // the estimate is one of them, so compare as a symmetric shape.
        let sym = Model::new(model.points().to_vec(), true);
        assert!(sym.add_s(&truth, &e.pose) < 0.005, "{e:?}");
    }

    /// A box's top face seen from above is explained as well by its half
    /// turns: as a non-symmetric model the estimate is ambiguous (margin near 0, not
    /// replaced even when two rounds agree); as a symmetric one every
    /// runner-up that explains the view agrees with it, so it is replaced.
    #[test]
    fn an_ambiguous_estimate_is_not_replaced_and_a_symmetric_one_is() {
        let points = box_points(0.08, 0.05, 0.03, 0.005);
        let truth = Isometry3::from_parts(
            Translation3::new(0.5, 0.02, 0.03),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 0.7),
        );
        let observed: Vec<Point3<f64>> = points
            .iter()
            .filter(|p| p.z > 0.029)
            .map(|p| truth * p)
            .collect();
        // Seen from above: the space over the top face (z = 0.06) is known
        // free, which rules out the box flipped up off its top face.
        let free = |p: &Point3<f64>| p.z > 0.065;
        let agreement = Agreement::default();
        let plain = Model::new(points.clone(), false);
        let ranked = rank_poses(&observed, &plain, free, &PoseConfig::default());
        assert_eq!(ranked.len(), PoseConfig::default().scored_starts);
        assert!(ranked.windows(2).all(|w| w[0].score >= w[1].score));
        let margin = agreement.margin(&plain, &ranked).unwrap();
        assert!(margin < agreement.min_margin, "margin {margin}");
        assert!(!agreement.replace(&plain, &ranked[0].pose, &ranked));
        // The margin is the lead over the first disagreeing runner-up.
        let rival = ranked[1..]
            .iter()
            .find(|h| !agreement.agree(&plain, &ranked[0].pose, &h.pose))
            .unwrap();
        assert_eq!(margin, ranked[0].score - rival.score);
        // With the check off, agreeing rounds replace it.
        let off = Agreement {
            min_margin: 0.0,
            ..agreement
        };
        assert!(off.replace(&plain, &ranked[0].pose, &ranked));

        let sym = Model::new(points, true);
        let ranked = rank_poses(&observed, &sym, free, &PoseConfig::default());
        let margin = agreement.margin(&sym, &ranked).unwrap();
        assert!(margin >= agreement.min_margin, "margin {margin}");
        assert!(agreement.replace(&sym, &ranked[0].pose, &ranked));
        // Not when the previous round disagrees, and never without hypotheses.
        let away = Isometry3::translation(0.1, 0.0, 0.0) * ranked[0].pose;
        assert!(!agreement.replace(&sym, &away, &ranked));
        assert!(!agreement.replace(&sym, &ranked[0].pose, &[]));
        assert_eq!(agreement.margin(&sym, &[]), None);
    }
}
