//! An occupancy octree as OctoMap keeps one (Hornung et al. 2013), with the
//! numbers MoreFusion's object maps use: each leaf holds the log-odds of
//! being occupied, a hit adds `logit(hit)`, a miss adds `logit(miss)`, and
//! the result is clamped to `[logit(clamp_min), logit(clamp_max)]` so that
//! the map can change its mind. An inner node holds the largest log-odds
//! of its children (OctoMap's `updateInnerOccupancy`), so a query at any
//! depth is conservative. Cells nobody observed are unknown (`None`).
//!
//! Keys address the leaves of a 16-level tree: `key = floor(x / res) +
//! 2^15` per axis, so a tree of 0.01 m cells spans +-327 m around the
//! origin. Not thread-safe for writing (`&mut self`); reads are `&self`.

use std::collections::{HashMap, HashSet};
use std::hash::{BuildHasherDefault, Hasher};

use nalgebra::{Point3, Vector3};

/// Levels below the root; leaves are at this depth.
pub const DEPTH: u32 = 16;
const CENTER: i64 = 1 << (DEPTH - 1);

/// A leaf's address: one 16-bit index per axis.
pub type Key = [u16; 3];

/// Sets and maps of keys with a multiplicative hash of the packed key (the
/// keys are small integers: SipHash's protection against chosen keys buys
/// nothing here and costs most of a view's update time).
pub type KeySet = HashSet<Key, BuildHasherDefault<KeyHasher>>;
pub type KeyMap<V> = HashMap<Key, V, BuildHasherDefault<KeyHasher>>;

/// The hasher of [`KeySet`] and [`KeyMap`] (Fibonacci hashing of the 48
/// key bits).
#[derive(Clone, Copy, Debug, Default)]
pub struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        self.0 ^ (self.0 >> 29)
    }

    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 = (self.0.rotate_left(8) ^ *b as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        }
    }

    fn write_u16(&mut self, v: u16) {
        self.0 = (self.0.rotate_left(16) ^ v as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }

    fn write_usize(&mut self, v: usize) {
        self.0 = (self.0 ^ v as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
}

/// The log-odds of probability `p`.
pub fn logit(p: f32) -> f32 {
    (p / (1.0 - p)).ln()
}

/// The probability of log-odds `l`.
pub fn probability(l: f32) -> f32 {
    1.0 / (1.0 + (-l).exp())
}

/// How one measurement changes a cell (probabilities).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorModel {
    /// A ray ended in the cell.
    pub hit: f32,
    /// A ray passed through the cell.
    pub miss: f32,
    /// The clamping range of the cell's belief.
    pub clamp_min: f32,
    pub clamp_max: f32,
    /// Above this probability a cell counts as occupied.
    pub occupied: f32,
}

impl Default for SensorModel {
    /// OctoMap's and MoreFusion's numbers.
    fn default() -> Self {
        Self {
            hit: 0.7,
            miss: 0.4,
            clamp_min: 0.12,
            clamp_max: 0.97,
            occupied: 0.5,
        }
    }
}

#[derive(Clone, Debug, Default)]
struct Node {
    log_odds: f32,
    children: Option<Box<[Option<Node>; 8]>>,
}

/// The octree; see the module documentation.
#[derive(Clone, Debug)]
pub struct OccupancyOctree {
    resolution: f64,
    model: SensorModel,
    root: Option<Node>,
    leaves: usize,
}

impl OccupancyOctree {
    /// An empty map of `resolution`-metre cells. Panics unless the
    /// resolution is positive and finite and the model's probabilities are
    /// in (0, 1) with `clamp_min <= clamp_max`.
    pub fn new(resolution: f64, model: SensorModel) -> Self {
        assert!(
            resolution > 0.0 && resolution.is_finite(),
            "resolution {resolution}"
        );
        let p = [
            model.hit,
            model.miss,
            model.clamp_min,
            model.clamp_max,
            model.occupied,
        ];
        assert!(p.iter().all(|p| *p > 0.0 && *p < 1.0), "{model:?}");
        assert!(model.clamp_min <= model.clamp_max, "{model:?}");
        Self {
            resolution,
            model,
            root: None,
            leaves: 0,
        }
    }

    pub fn resolution(&self) -> f64 {
        self.resolution
    }

    /// Leaves observed at least once.
    pub fn len(&self) -> usize {
        self.leaves
    }

    pub fn is_empty(&self) -> bool {
        self.leaves == 0
    }

    /// The leaf holding `p`; `None` outside the tree's span.
    pub fn key(&self, p: &Point3<f64>) -> Option<Key> {
        let mut k = [0u16; 3];
        for (i, c) in p.iter().enumerate() {
            let v = (c / self.resolution).floor();
            if !v.is_finite() {
                return None;
            }
            k[i] = u16::try_from(v as i64 + CENTER).ok()?;
        }
        Some(k)
    }

    /// The centre of leaf `k`.
    pub fn center(&self, k: Key) -> Point3<f64> {
        let c = |i: usize| ((k[i] as i64 - CENTER) as f64 + 0.5) * self.resolution;
        Point3::new(c(0), c(1), c(2))
    }

    /// Adds one measurement to leaf `k` (a hit or a miss) and returns its
    /// new log-odds.
    pub fn update(&mut self, k: Key, hit: bool) -> f32 {
        let m = self.model;
        let delta = logit(if hit { m.hit } else { m.miss });
        let (lo, hi) = (logit(m.clamp_min), logit(m.clamp_max));
        let mut created = false;
        let root = self.root.get_or_insert_with(Node::default);
        let l = update_node(
            root,
            k,
            0,
            &mut |v: f32| (v + delta).clamp(lo, hi),
            &mut created,
        );
        self.leaves += usize::from(created);
        l
    }

    /// The log-odds of leaf `k`, `None` if it was never observed.
    pub fn log_odds(&self, k: Key) -> Option<f32> {
        let mut node = self.root.as_ref()?;
        for d in 0..DEPTH {
            node = node.children.as_ref()?[child_index(k, d)].as_ref()?;
        }
        Some(node.log_odds)
    }

    /// The log-odds at `p`, `None` where unknown or outside the tree.
    pub fn log_odds_at(&self, p: &Point3<f64>) -> Option<f32> {
        self.log_odds(self.key(p)?)
    }

    /// The occupancy probability at `p`, `None` where unknown.
    pub fn probability_at(&self, p: &Point3<f64>) -> Option<f32> {
        self.log_odds(self.key(p)?).map(probability)
    }

    /// Whether `p` is occupied, `None` where unknown.
    pub fn is_occupied(&self, p: &Point3<f64>) -> Option<bool> {
        self.probability_at(p).map(|q| q > self.model.occupied)
    }

    /// The largest log-odds in the subtree of depth `depth` (0 = root)
    /// that holds leaf `k`: what OctoMap answers at a coarser level.
    pub fn max_log_odds_at_depth(&self, k: Key, depth: u32) -> Option<f32> {
        let mut node = self.root.as_ref()?;
        for d in 0..depth.min(DEPTH) {
            node = node.children.as_ref()?[child_index(k, d)].as_ref()?;
        }
        Some(node.log_odds)
    }

    /// The leaves a ray from `origin` to `end` passes through before the
    /// one holding `end` (a 3-D digital differential analyser over the
    /// cells, Amanatides and Woo), in order. Empty when both are in one
    /// cell or either is outside the tree.
    pub fn ray_keys(&self, origin: &Point3<f64>, end: &Point3<f64>) -> Vec<Key> {
        let mut out = Vec::new();
        self.walk_ray(origin, end, |k| out.push(k));
        out
    }

    /// Calls `f` on each key [`OccupancyOctree::ray_keys`] lists, in order,
    /// without collecting them.
    pub fn walk_ray(&self, origin: &Point3<f64>, end: &Point3<f64>, mut f: impl FnMut(Key)) {
        let (Some(mut k), Some(k_end)) = (self.key(origin), self.key(end)) else {
            return;
        };
        let dir: Vector3<f64> = end - origin;
        let length = dir.norm();
        if k == k_end || length == 0.0 {
            return;
        }
        let dir = dir / length;
        let mut step = [0i32; 3];
        let mut t_max = [f64::INFINITY; 3];
        let mut t_delta = [f64::INFINITY; 3];
        for i in 0..3 {
            if dir[i] == 0.0 {
                continue;
            }
            step[i] = if dir[i] > 0.0 { 1 } else { -1 };
            let c = self.center(k)[i];
            let border = c + step[i] as f64 * self.resolution * 0.5;
            t_max[i] = (border - origin[i]) / dir[i];
            t_delta[i] = self.resolution / dir[i].abs();
        }
        // A DDA moves one cell along one axis per step: the end cell is
        // the Manhattan distance away (capped there if rounding strays).
        let steps: u32 = (0..3).map(|i| k[i].abs_diff(k_end[i]) as u32).sum();
        for _ in 0..steps {
            f(k);
            // The axis whose border comes first (selects, not branches:
            // the choice is unpredictable).
            let i01 = usize::from(t_max[1] < t_max[0]);
            let i = if t_max[2] < t_max[i01] { 2 } else { i01 };
            if t_max[i] > length {
                break;
            }
            k[i] = k[i].wrapping_add_signed(step[i] as i16);
            t_max[i] += t_delta[i];
        }
    }

    /// What one view measures, each cell at most once as in OctoMap's
    /// `insertPointCloud`: for every point (a ray from `origin` with a
    /// label below `labels`), the cells the ray passes are free and its end
    /// cell is a hit of that label; within `limits` (a ray longer than the
    /// range frees cells up to it and hits nothing; outside the box nothing
    /// counts). A cell that ends any ray is not free. As OctoMap's
    /// `discretize` option does, rays ending in the same cell are cast
    /// once, to its centre (a view's pixels are several per cell, and the
    /// cells near the camera are passed by thousands of rays). Panics on a
    /// label `>= labels`.
    pub fn view_cells(
        &self,
        origin: &Point3<f64>,
        points: impl IntoIterator<Item = (Point3<f64>, usize)>,
        labels: usize,
        limits: &Limits,
    ) -> ViewCells {
        let inside = |p: &Point3<f64>| {
            limits
                .bounds
                .is_none_or(|[lo, hi]| (0..3).all(|i| p[i] >= lo[i] && p[i] <= hi[i]))
        };
        let mut hits = vec![KeySet::default(); labels];
        let mut ends: Vec<Key> = Vec::new();
        for (p, label) in points {
            let d = p - origin;
            let end = match limits.max_range {
                Some(r) if d.norm() > r => origin + d * (r / d.norm()),
                _ => {
                    if inside(&p) {
                        hits[label].extend(self.key(&p));
                    }
                    p
                }
            };
            ends.extend(self.key(&end));
        }
        ends.sort_unstable();
        ends.dedup();
        // Each ray's part inside the box.
        let segments: Vec<(Point3<f64>, Point3<f64>)> = ends
            .iter()
            .filter_map(|k| {
                let end = self.center(*k);
                match &limits.bounds {
                    None => Some((*origin, end)),
                    Some(b) => clip(origin, &end, b),
                }
            })
            .collect();
        let corners: Vec<Point3<f64>> = segments.iter().flat_map(|(a, b)| [*a, *b]).collect();
        let mut marks = CellMarks::around(self, &corners);
        marks.free_along(self, &segments);
        for k in hits.iter().flatten() {
            marks.mark(*k, HIT);
        }
        ViewCells {
            free: marks.with(FREE),
            hits,
        }
    }

    /// Integrates one view of unlabelled points ([`OccupancyOctree::view_cells`]):
    /// the free cells are missed, the end cells hit.
    pub fn insert_view(
        &mut self,
        origin: &Point3<f64>,
        points: &[Point3<f64>],
        max_range: Option<f64>,
    ) {
        let limits = Limits {
            max_range,
            bounds: None,
        };
        let cells = self.view_cells(origin, points.iter().map(|p| (*p, 0)), 1, &limits);
        self.apply_view(&cells.free, false);
        for hits in &cells.hits {
            self.apply_view(hits, true);
        }
    }

    /// One measurement for each distinct key of `keys` (a repeated key
    /// counts once), the same as [`OccupancyOctree::update`] on each but in
    /// one pass over the tree: the keys in Morton order are the tree's
    /// depth-first order, so each node on their paths is visited and its
    /// largest child recomputed once, not once per leaf below it.
    pub fn apply_view<'a>(&mut self, keys: impl IntoIterator<Item = &'a Key>, hit: bool) {
        let mut keys: Vec<Key> = keys.into_iter().copied().collect();
        if keys.is_empty() {
            return;
        }
        let mut coded: Vec<(u64, Key)> = keys.iter().map(|k| (morton(*k), *k)).collect();
        coded.sort_unstable();
        coded.dedup();
        keys = coded.into_iter().map(|(_, k)| k).collect();
        let m = self.model;
        let delta = logit(if hit { m.hit } else { m.miss });
        let (lo, hi) = (logit(m.clamp_min), logit(m.clamp_max));
        let mut created = 0;
        let root = self.root.get_or_insert_with(Node::default);
        update_batch(
            root,
            &keys,
            0,
            &|v: f32| (v + delta).clamp(lo, hi),
            &mut created,
        );
        self.leaves += created;
    }

    /// Every observed leaf whose probability is above the occupied
    /// threshold, with its log-odds.
    pub fn occupied_leaves(&self) -> Vec<(Key, f32)> {
        let mut out = Vec::new();
        if let Some(root) = &self.root {
            collect(root, [0; 3], 0, logit(self.model.occupied), &mut out);
        }
        out
    }
}

/// What of a view counts ([`OccupancyOctree::view_cells`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Limits {
    /// Longer rays free space up to this range and hit nothing (m).
    pub max_range: Option<f64>,
    /// Min and max corners of the box that is mapped (world frame, m).
    pub bounds: Option<[Point3<f64>; 2]>,
}

/// The part of the segment `a`-`b` inside the box `[lo, hi]` (slab
/// method), `None` if it misses the box.
fn clip(
    a: &Point3<f64>,
    b: &Point3<f64>,
    [lo, hi]: &[Point3<f64>; 2],
) -> Option<(Point3<f64>, Point3<f64>)> {
    let d = b - a;
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for i in 0..3 {
        if d[i].abs() < 1e-12 {
            if a[i] < lo[i] || a[i] > hi[i] {
                return None;
            }
            continue;
        }
        let (u, v) = ((lo[i] - a[i]) / d[i], (hi[i] - a[i]) / d[i]);
        t0 = t0.max(u.min(v));
        t1 = t1.min(u.max(v));
    }
    (t0 <= t1).then(|| (a + d * t0, a + d * t1))
}

/// One view's measurements ([`OccupancyOctree::view_cells`]).
#[derive(Clone, Debug, Default)]
pub struct ViewCells {
    /// Cells some ray passed and none ended in.
    pub free: Vec<Key>,
    /// Per label, the cells its rays ended in.
    pub hits: Vec<KeySet>,
}

const FREE: u8 = 1;
const HIT: u8 = 2;

/// A dense grid of values over the box of keys that holds some given
/// keys: a byte store or load per cell where a hash map would hash.
#[derive(Clone, Debug)]
pub struct KeyGrid<T> {
    min: [u16; 3],
    dims: [usize; 3],
    cells: Vec<T>,
}

impl<T: Clone> KeyGrid<T> {
    /// The grid over the box of `keys` filled with `fill`; `None` for no
    /// keys or a box of more than `max_cells` cells.
    pub fn around(keys: impl IntoIterator<Item = Key>, fill: T, max_cells: usize) -> Option<Self> {
        let (mut lo, mut hi) = ([u16::MAX; 3], [0u16; 3]);
        for k in keys {
            for i in 0..3 {
                lo[i] = lo[i].min(k[i]);
                hi[i] = hi[i].max(k[i]);
            }
        }
        if lo[0] > hi[0] {
            return None;
        }
        let dims = [0, 1, 2].map(|i| (hi[i] - lo[i]) as usize + 1);
        let n = dims.iter().product::<usize>();
        (n <= max_cells).then(|| Self {
            min: lo,
            dims,
            cells: vec![fill; n],
        })
    }

    fn index(&self, k: Key) -> Option<usize> {
        let x = k[0].wrapping_sub(self.min[0]) as usize;
        let y = k[1].wrapping_sub(self.min[1]) as usize;
        let z = k[2].wrapping_sub(self.min[2]) as usize;
        (x < self.dims[0] && y < self.dims[1] && z < self.dims[2])
            .then(|| (z * self.dims[1] + y) * self.dims[0] + x)
    }

    /// The value at `k`, `None` outside the grid.
    pub fn get(&self, k: Key) -> Option<&T> {
        self.index(k).map(|i| &self.cells[i])
    }

    /// The value at `k` to change, `None` outside the grid.
    pub fn get_mut(&mut self, k: Key) -> Option<&mut T> {
        self.index(k).map(|i| &mut self.cells[i])
    }

    /// Every cell's key and value, x fastest.
    pub fn iter(&self) -> impl Iterator<Item = (Key, &T)> {
        let [nx, ny, _] = self.dims;
        let min = self.min;
        self.cells.iter().enumerate().map(move |(j, c)| {
            let (x, y, z) = (j % nx, (j / nx) % ny, j / (nx * ny));
            ([min[0] + x as u16, min[1] + y as u16, min[2] + z as u16], c)
        })
    }
}

/// A view's marks per cell (the larger mark wins): a [`KeyGrid`] over the
/// box that holds every ray of the view when that box is small (the usual
/// case: a camera over a bin), a hash map otherwise.
enum CellMarks {
    Dense(KeyGrid<u8>),
    Sparse(KeyMap<u8>),
}

impl CellMarks {
    /// Most cells of a dense grid (16 MB).
    const DENSE_MAX: usize = 1 << 24;

    fn around(tree: &OccupancyOctree, points: &[Point3<f64>]) -> Self {
        let keys = points.iter().filter_map(|p| tree.key(p));
        match KeyGrid::around(keys, 0u8, Self::DENSE_MAX) {
            Some(g) => CellMarks::Dense(g),
            None => CellMarks::Sparse(KeyMap::default()),
        }
    }

    /// Marks `FREE` along each segment ([`OccupancyOctree::walk_ray`]).
    fn free_along(&mut self, tree: &OccupancyOctree, segments: &[(Point3<f64>, Point3<f64>)]) {
        // One loop per kind, so that the walk's step is a plain store.
        match self {
            CellMarks::Dense(g) => {
                for (a, b) in segments {
                    tree.walk_ray(a, b, |k| {
                        if let Some(c) = g.get_mut(k) {
                            *c = (*c).max(FREE);
                        }
                    });
                }
            }
            CellMarks::Sparse(m) => {
                for (a, b) in segments {
                    tree.walk_ray(a, b, |k| {
                        let c = m.entry(k).or_insert(0);
                        *c = (*c).max(FREE);
                    });
                }
            }
        }
    }

    fn mark(&mut self, k: Key, mark: u8) {
        let c = match self {
            CellMarks::Dense(g) => g.get_mut(k),
            CellMarks::Sparse(m) => Some(m.entry(k).or_insert(0)),
        };
        if let Some(c) = c {
            *c = (*c).max(mark);
        }
    }

    fn with(&self, mark: u8) -> Vec<Key> {
        match self {
            CellMarks::Dense(g) => g
                .iter()
                .filter(|(_, c)| **c == mark)
                .map(|(k, _)| k)
                .collect(),
            CellMarks::Sparse(m) => m
                .iter()
                .filter(|(_, c)| **c == mark)
                .map(|(k, _)| *k)
                .collect(),
        }
    }
}

/// The Morton (Z-order) code of a key: leaves close in the tree are close
/// in this order.
fn morton(k: Key) -> u64 {
    // Two zero bits after each of the 16 bits (the classic magic masks).
    let spread = |v: u16| {
        let mut x = v as u64;
        x = (x | (x << 16)) & 0x0000_FF00_00FF;
        x = (x | (x << 8)) & 0x00F0_0F00_F00F;
        x = (x | (x << 4)) & 0x0C30_C30C_30C3;
        (x | (x << 2)) & 0x2492_4924_9249
    };
    spread(k[0]) | (spread(k[1]) << 1) | (spread(k[2]) << 2)
}

/// Which child of a node at depth `d` holds leaf `k`.
fn child_index(k: Key, d: u32) -> usize {
    let bit = DEPTH - 1 - d;
    (0..3).map(|i| (((k[i] >> bit) & 1) as usize) << i).sum()
}

fn update_node(
    node: &mut Node,
    k: Key,
    d: u32,
    f: &mut impl FnMut(f32) -> f32,
    created: &mut bool,
) -> f32 {
    if d == DEPTH {
        node.log_odds = f(node.log_odds);
        return node.log_odds;
    }
    let children = node.children.get_or_insert_with(Default::default);
    let slot = &mut children[child_index(k, d)];
    if slot.is_none() {
        *created |= d + 1 == DEPTH;
        *slot = Some(Node::default());
    }
    let l = update_node(slot.as_mut().expect("just made"), k, d + 1, f, created);
    node.log_odds = children
        .iter()
        .flatten()
        .map(|c| c.log_odds)
        .fold(f32::NEG_INFINITY, f32::max);
    l
}

/// [`update_node`] for every key of `keys` below `node` (at depth `d`;
/// distinct, in Morton order, so each child's keys are one run).
fn update_batch(
    node: &mut Node,
    keys: &[Key],
    d: u32,
    f: &impl Fn(f32) -> f32,
    created: &mut usize,
) {
    if d == DEPTH {
        node.log_odds = f(node.log_odds);
        return;
    }
    let children = node.children.get_or_insert_with(Default::default);
    let mut i = 0;
    while i < keys.len() {
        let c = child_index(keys[i], d);
        let run = keys[i..]
            .iter()
            .position(|k| child_index(*k, d) != c)
            .map_or(keys.len(), |n| i + n);
        let slot = &mut children[c];
        if slot.is_none() {
            *created += usize::from(d + 1 == DEPTH);
            *slot = Some(Node::default());
        }
        update_batch(
            slot.as_mut().expect("just made"),
            &keys[i..run],
            d + 1,
            f,
            created,
        );
        i = run;
    }
    node.log_odds = children
        .iter()
        .flatten()
        .map(|c| c.log_odds)
        .fold(f32::NEG_INFINITY, f32::max);
}

fn collect(node: &Node, k: Key, d: u32, threshold: f32, out: &mut Vec<(Key, f32)>) {
    if node.log_odds <= threshold {
        return; // the largest value below: nothing occupied here
    }
    let Some(children) = &node.children else {
        out.push((k, node.log_odds));
        return;
    };
    let bit = DEPTH - 1 - d;
    for (i, c) in children.iter().enumerate() {
        if let Some(c) = c {
            let mut ck = k;
            for (a, key) in ck.iter_mut().enumerate() {
                *key |= (((i >> a) & 1) as u16) << bit;
            }
            collect(c, ck, d + 1, threshold, out);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map() -> OccupancyOctree {
        OccupancyOctree::new(0.01, SensorModel::default())
    }

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-4
    }

    #[test]
    fn log_odds_updates_and_clamping_match_hand_computed_values() {
        let mut m = map();
        let k = m.key(&Point3::new(0.1, 0.2, 0.3)).unwrap();
        assert_eq!(m.log_odds(k), None);
        // logit(0.7) = ln(7/3) = 0.847298
        assert!(close(m.update(k, true), 0.847_298));
        assert!(close(m.update(k, true), 1.694_596));
        // A miss: + logit(0.4) = ln(2/3) = -0.405465.
        assert!(close(m.update(k, false), 1.289_131));
        // Hits saturate at logit(0.97) = ln(97/3) = 3.476099.
        for _ in 0..10 {
            m.update(k, true);
        }
        assert!(close(m.log_odds(k).unwrap(), 3.476_099));
        // One miss after saturation: 3.476099 - 0.405465.
        assert!(close(m.update(k, false), 3.070_634));
        // Misses saturate at logit(0.12) = ln(12/88) = -1.992430.
        for _ in 0..20 {
            m.update(k, false);
        }
        assert!(close(m.log_odds(k).unwrap(), -1.992_43));
        assert_eq!(m.is_occupied(&Point3::new(0.1, 0.2, 0.3)), Some(false));
        assert_eq!(m.len(), 1);
    }

    #[test]
    fn keys_and_centres_round_trip() {
        let m = map();
        for p in [[0.0, 0.0, 0.0], [-0.005, 0.123, 4.56], [-3.0, 2.0, -0.001]] {
            let p = Point3::new(p[0], p[1], p[2]);
            let c = m.center(m.key(&p).unwrap());
            assert!((c - p).abs().max() <= 0.005 + 1e-12, "{p} -> {c}");
            assert_eq!(m.key(&c), m.key(&p));
        }
        assert_eq!(m.key(&Point3::new(400.0, 0.0, 0.0)), None);
        assert_eq!(m.key(&Point3::new(f64::NAN, 0.0, 0.0)), None);
    }

    #[test]
    fn a_ray_frees_the_cells_it_passes_and_stops_before_its_end() {
        let m = map();
        let o = Point3::new(0.0005, 0.0055, 0.0055);
        let e = Point3::new(0.1005, 0.0055, 0.0055);
        let keys = m.ray_keys(&o, &e);
        assert_eq!(keys.len(), 10);
        for (i, k) in keys.iter().enumerate() {
            assert_eq!(
                *k,
                m.key(&Point3::new(0.005 + 0.01 * i as f64, 0.005, 0.005))
                    .unwrap()
            );
        }
        // Diagonal rays: consecutive cells touch by a face, and the end is excluded.
        let e = Point3::new(-0.0731, 0.0423, -0.0587);
        let keys = m.ray_keys(&o, &e);
        assert_eq!(keys[0], m.key(&o).unwrap());
        assert!(!keys.contains(&m.key(&e).unwrap()));
        for w in keys.windows(2) {
            let d: i32 = (0..3)
                .map(|i| (w[0][i] as i32 - w[1][i] as i32).abs())
                .sum();
            assert_eq!(d, 1, "{:?} -> {:?}", w[0], w[1]);
        }
        let last = keys.last().unwrap();
        let ke = m.key(&e).unwrap();
        let d: i32 = (0..3).map(|i| (last[i] as i32 - ke[i] as i32).abs()).sum();
        assert_eq!(d, 1);
        assert!(m.ray_keys(&o, &o).is_empty());
    }

    #[test]
    fn a_view_marks_free_space_and_hits_once_each_and_hits_win() {
        let mut m = map();
        let o = Point3::new(0.0, 0.0, 0.5);
        // Two rays: one ends at a surface at z = 0.1; the second passes
        // through that cell on its way to z = 0.0, in the same view.
        let hit = Point3::new(0.0, 0.0, 0.1);
        let deeper = Point3::new(0.0, 0.0, 0.0);
        m.insert_view(&o, &[hit, deeper, hit], None);
        let kh = m.key(&hit).unwrap();
        assert!(
            close(m.log_odds(kh).unwrap(), logit(0.7)),
            "hit once, not missed"
        );
        let free = m.key(&Point3::new(0.0, 0.0, 0.3)).unwrap();
        assert!(close(m.log_odds(free).unwrap(), logit(0.4)), "missed once");
        assert_eq!(m.is_occupied(&deeper), Some(true));
        // Outside max range: free space up to the range only, no hit.
        let mut m = map();
        m.insert_view(&o, &[deeper], Some(0.2));
        assert_eq!(m.log_odds(m.key(&deeper).unwrap()), None);
        assert!(m
            .log_odds(m.key(&Point3::new(0.0, 0.0, 0.35)).unwrap())
            .is_some());
        assert_eq!(
            m.log_odds(m.key(&Point3::new(0.0, 0.0, 0.25)).unwrap()),
            None
        );
        assert!(m.occupied_leaves().is_empty());
    }

    #[test]
    fn a_batch_of_updates_equals_them_one_by_one() {
        let mut one = map();
        let mut batch = map();
        let keys: Vec<Key> = (0..500u32)
            .map(|i| {
                let h = i.wrapping_mul(2_654_435_761);
                [
                    32768 + (h % 37) as u16,
                    32760 + ((h >> 8) % 23) as u16,
                    32700 + ((h >> 16) % 41) as u16,
                ]
            })
            .collect();
        for (round, hit) in [true, false, true, true].into_iter().enumerate() {
            let part = &keys[round * 50..];
            let mut distinct = part.to_vec();
            distinct.sort();
            distinct.dedup();
            for k in &distinct {
                one.update(*k, hit);
            }
            batch.apply_view(part, hit);
        }
        assert_eq!(one.len(), batch.len());
        for k in &keys {
            assert_eq!(one.log_odds(*k), batch.log_odds(*k));
            for d in [0, 5, 12, DEPTH - 1] {
                assert_eq!(
                    one.max_log_odds_at_depth(*k, d),
                    batch.max_log_odds_at_depth(*k, d)
                );
            }
        }
        assert_eq!(one.occupied_leaves(), batch.occupied_leaves());
    }

    #[test]
    fn morton_codes_interleave_the_key_bits() {
        let slow = |k: Key| {
            (0..16).fold(0u64, |acc, b| {
                (0..3).fold(acc, |acc, a| {
                    acc | (((k[a] as u64 >> b) & 1) << (3 * b + a))
                })
            })
        };
        for k in [
            [0, 0, 0],
            [1, 0, 0],
            [0, 1, 0],
            [0, 0, 1],
            [0xFFFF, 0x1234, 0x8001],
            [32768, 32767, 12345],
        ] {
            assert_eq!(morton(k), slow(k), "{k:?}");
        }
    }

    #[test]
    fn inner_nodes_hold_the_largest_child_and_occupied_leaves_are_listed() {
        let mut m = map();
        let a = m.key(&Point3::new(0.001, 0.001, 0.001)).unwrap();
        let b = m.key(&Point3::new(0.011, 0.001, 0.001)).unwrap();
        m.update(a, true);
        m.update(b, false);
        // a and b share their parent (depth 15).
        assert!(close(
            m.max_log_odds_at_depth(a, DEPTH - 1).unwrap(),
            logit(0.7)
        ));
        assert!(close(m.max_log_odds_at_depth(b, 0).unwrap(), logit(0.7)));
        m.update(a, false);
        m.update(a, false);
        let l = logit(0.7) + 2.0 * logit(0.4);
        assert!(close(
            m.max_log_odds_at_depth(b, DEPTH - 1).unwrap(),
            l.max(logit(0.4))
        ));
        let c = m.key(&Point3::new(-0.2, 0.3, 0.1)).unwrap();
        m.update(c, true);
        m.update(a, true);
        let mut occ: Vec<Key> = m.occupied_leaves().into_iter().map(|(k, _)| k).collect();
        occ.sort();
        let mut want = vec![a, c];
        want.sort();
        assert_eq!(occ, want);
        assert_eq!(m.len(), 3);
    }
}
