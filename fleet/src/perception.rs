//! Perception in the loop (issue 17): a pile scanned by the simulated
//! wrist camera along its scan trajectory, detections from the simulated
//! detector, fused into an object-level map ([`mapping::ObjectMap`]) whose
//! objects are registered against their classes' models and replaced by
//! them once successive estimates agree; [`MappedPerceiver`] turns that map
//! into the policy's observation ([`sim::perception::Perceiver`]).

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use mapping::pose::axis_rotations;
use mapping::{
    Agreement, Assignment, DetectorNoise, Frame, MapConfig, Model, ObjectMap, PoseConfig,
};
use rand::{Rng, SeedableRng};
use rapier3d::na::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rapier3d::prelude::ColliderHandle;
use sim::camera::{
    arm_views, default_hand_eye, look_at, render, scan_trajectory, DepthNoise, Intrinsics,
};
use sim::objects::ObjectSet;
use sim::observation::{pose_observation, ObjectState, MAX_OBJECTS};
use sim::perception::{PerceivedPile, Perceiver, Scene};
use sim::pile::{spawn_pile, PileObject, Spawn};
use sim::world::PhysicsWorld;

/// How a pile is scanned.
#[derive(Clone, Copy, Debug)]
pub struct ScanConfig {
    /// Views: the first straight above the bin, the rest around it.
    pub views: usize,
    /// Radius of the circle around the bin (m) and the camera's height.
    pub radius: f64,
    pub height: f64,
    /// Each view looks at the bin's middle moved this share of the way
    /// towards the camera's own position over the bin (0: every view at
    /// the middle; 1, the default: straight down, which on piles 9000-9006
    /// detected 47 of 48 visible objects against 42 at 0.5, and took the
    /// perfect camera's heightmap error on pile 9001 from 27 to 7 mm: views
    /// at the middle saw its border objects only at the image's edge).
    pub look_out: f64,
    /// The camera (a D435 at a reduced resolution, for speed).
    pub intrinsics: Intrinsics,
    /// The camera on the arm: each view's pose is the forward kinematics
    /// of the joints that reach it, with this hand-eye transform (views
    /// out of reach are skipped); `None`: the trajectory's poses as they
    /// are (a free-flying camera).
    pub hand_eye: Option<Isometry3<f64>>,
    pub depth_noise: Option<DepthNoise>,
    pub detector: DetectorNoise,
    pub map: MapConfig,
    /// Pose estimation rounds every this many views (and after the last).
    pub estimate_every: usize,
    /// Objects seen in fewer views are not estimated yet.
    pub min_views: usize,
    pub pose: PoseConfig,
    pub agreement: Agreement,
}

impl Default for ScanConfig {
    /// 25 views 4 cm apart at 0.6 m (the highest circle of radius 0.15 m
    /// that the Panda reaches with the camera on its wrist: at 0.7 m it
    /// reaches 16 of the 25 views), 160 x 120 pixels, a noisy camera and an
    /// imperfect detector.
    fn default() -> Self {
        Self {
            views: 25,
            radius: 0.15,
            height: 0.6,
            look_out: 1.0,
            intrinsics: Intrinsics::d435(160, 120),
            hand_eye: Some(default_hand_eye()),
            depth_noise: Some(DepthNoise::default()),
            detector: DetectorNoise::default(),
            map: MapConfig::default(),
            estimate_every: 5,
            min_views: 5,
            pose: PoseConfig::default(),
            agreement: Agreement::default(),
        }
    }
}

/// A scanned pile.
pub struct Scan {
    pub map: ObjectMap,
    /// The map identities each pile object was given, with the views each
    /// was given in (more than one identity: the tracking lost it; none:
    /// never detected away from the image border).
    pub identities: Vec<BTreeMap<u32, usize>>,
    /// Seconds spent rendering the views, fusing them into the map, and
    /// estimating poses.
    pub render_s: f64,
    pub map_s: f64,
    pub pose_s: f64,
    /// Rays fused (pixels that returned).
    pub rays: usize,
    /// Views taken (those the arm reached).
    pub views: usize,
    /// Each pile object's most pixels in one view.
    pub seen: Vec<usize>,
}

impl Scan {
    /// Which pile object each mapped object (an index into the map's
    /// objects) stands for: the one whose detections it was given most
    /// often.
    pub fn truth_of(&self) -> Vec<Option<usize>> {
        self.map
            .objects()
            .iter()
            .map(|m| {
                (0..self.identities.len())
                    .filter_map(|o| Some((o, *self.identities[o].get(&m.id)?)))
                    .max_by_key(|(o, n)| (*n, std::cmp::Reverse(*o)))
                    .map(|(o, _)| o)
            })
            .collect()
    }
}

/// Scans the objects `colliders` of `world` (object `k` of class
/// `classes[k]`) around the bin at (0.5, 0) with the noise drawn from `rng`,
/// estimating the mapped objects' poses against `models` (one per class;
/// none: no pose estimation).
pub fn scan_pile(
    world: &PhysicsWorld,
    colliders: &[ColliderHandle],
    classes: &[usize],
    models: &[Model],
    cfg: &ScanConfig,
    rng: &mut impl Rng,
) -> Scan {
    let k = cfg.intrinsics;
    let mut map = ObjectMap::new(cfg.map);
    let mut identities = vec![BTreeMap::new(); colliders.len()];
    let mut seen = vec![0usize; colliders.len()];
    let (mut render_s, mut map_s, mut pose_s, mut rays) = (0.0, 0.0, 0.0, 0);
    let at = Point3::new(0.5, 0.0, 0.05);
    let mut views = scan_trajectory(at, cfg.radius, cfg.height, cfg.views);
    if cfg.look_out > 0.0 {
        // Each view looks at a point moved out towards it, to see the
        // bin's borders as well as its middle.
        for v in views.iter_mut() {
            let eye = Point3::from(v.translation.vector);
            let out = Vector3::new(eye.x - at.x, eye.y - at.y, 0.0) * cfg.look_out;
            *v = look_at(eye, at + out);
        }
    }
    if let Some(hand_eye) = &cfg.hand_eye {
        let panda = sim::panda::Panda::default();
        views = arm_views(&panda, hand_eye, &views)
            .into_iter()
            .map(|(_, pose)| pose)
            .collect();
    }
    let last = views.len();
    for (v, pose) in views.into_iter().enumerate() {
        let t = Instant::now();
        let mut view = render(world, colliders, &pose, k, cfg.map.max_range);
        if let Some(noise) = cfg.depth_noise {
            noise.apply(&mut view, rng);
        }
        let points: Vec<_> = (0..view.range.len()).map(|i| view.point(i)).collect();
        let (objects, detections): (Vec<usize>, Vec<_>) = cfg
            .detector
            .detect(&view.instance, k.width, classes, rng)
            .into_iter()
            .unzip();
        render_s += t.elapsed().as_secs_f64();
        rays += points.iter().flatten().count();
        let mut pixels = vec![0usize; colliders.len()];
        for o in view.instance.iter().flatten() {
            pixels[*o] += 1;
        }
        for (s, n) in seen.iter_mut().zip(pixels) {
            *s = (*s).max(n);
        }
        let frame = Frame {
            intrinsics: k,
            pose,
            points: &points,
            detections: &detections,
        };
        let t = Instant::now();
        let assigned = map.integrate(&frame);
        map_s += t.elapsed().as_secs_f64();
        for (obj, a) in objects.iter().zip(assigned) {
            if let Assignment::Existing(id) | Assignment::New(id) = a {
                *identities[*obj].entry(id).or_insert(0) += 1;
            }
        }
        if !models.is_empty() && ((v + 1) % cfg.estimate_every.max(1) == 0 || v + 1 == last) {
            let t = Instant::now();
            map.estimate_poses(models, &cfg.pose, &cfg.agreement, cfg.min_views);
            pose_s += t.elapsed().as_secs_f64();
        }
    }
    Scan {
        map,
        identities,
        render_s,
        map_s,
        pose_s,
        rays,
        views: last,
        seen,
    }
}

/// Each class's model for pose estimation: the class alone, rendered by the
/// simulated camera (the scan's intrinsics, noise-free) from 42 directions
/// around it at 0.5 m, its surface points kept one per 5 mm cell, in the
/// object's frame. A class counts as symmetric when a half or quarter
/// turn about one of its axes through its centre maps the surface onto
/// itself (ADD-S under 4 mm, about the spacing of the points): a
/// depth-only estimator cannot tell those poses apart (in the built-in
/// set: both boxes, the bleach bottle and the wood block).
pub fn class_models(set: &ObjectSet, intrinsics: Intrinsics) -> Vec<Model> {
    (0..set.len())
        .map(|class| {
            let centre = Vector3::new(0.0, 0.0, 1.0);
            let object = PileObject {
                class: class as u16,
                position: [0.0, 0.0, 1.0],
                rotation: [0.0, 0.0, 0.0, 1.0],
                visibility: 1.0,
            };
            let (world, handles) = spawn_pile(set, &[object], Spawn::Asleep);
            let colliders = [handles[0].1];
            let mut cells: HashMap<[i64; 3], Point3<f64>> = HashMap::new();
            let n = 42;
            for i in 0..n {
                // A Fibonacci sphere of directions.
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let a = i as f64 * std::f64::consts::PI * (3.0 - 5f64.sqrt());
                let r = (1.0 - z * z).sqrt();
                let dir = Vector3::new(r * a.cos(), r * a.sin(), z);
                let eye = Point3::from(centre + dir * 0.5);
                let pose = look_at(eye, Point3::from(centre));
                let view = render(&world, &colliders, &pose, intrinsics, 1.0);
                for p in (0..view.range.len())
                    .filter(|i| view.instance[*i] == Some(0))
                    .filter_map(|i| view.point(i))
                {
                    let p = p - centre;
                    let key = [0, 1, 2].map(|a| (p[a] / 0.005).floor() as i64);
                    cells.entry(key).or_insert(p);
                }
            }
            let mut points: Vec<Point3<f64>> = cells.into_values().collect();
            points.sort_by(|a, b| {
                a.coords
                    .as_slice()
                    .partial_cmp(b.coords.as_slice())
                    .unwrap()
            });
            let mut model = Model::new(points, false);
            let points = model.points();
            let c = points.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / points.len() as f64;
            let about_centre =
                |r: UnitQuaternion<f64>| Isometry3::from_parts(Translation3::from(c - r * c), r);
            let symmetric = axis_rotations()
                .into_iter()
                .map(|r| UnitQuaternion::from_rotation_matrix(&r))
                .filter(|r| r.angle() > 1e-6)
                .any(|r| model.add_s(&Isometry3::identity(), &about_centre(r)) < 0.004);
            model.symmetric = symmetric;
            model
        })
        .collect()
}

/// One mapped object as the observation needs it.
#[derive(Clone, Debug)]
pub struct PerceivedObject {
    pub class: usize,
    /// The pile object it stands for (see [`Scan::truth_of`]).
    pub truth: Option<usize>,
    pub views: usize,
    /// Its pose estimate (object frame to world), if one was made.
    pub pose: Option<Isometry3<f64>>,
    pub replaced: bool,
    /// The estimate's score lead over the best disagreeing hypothesis
    /// ([`mapping::Agreement::margin`]).
    pub margin: Option<f64>,
    /// Its mapped surface: the centres of its occupied cells.
    pub surface: Vec<Point3<f64>>,
}

/// How well one pile was mapped, against the simulator's truth.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MappingQuality {
    /// Pile objects with at least [`VISIBLE_PIXELS`] pixels in some view.
    pub visible: usize,
    /// Visible objects some mapped object stands for.
    pub detected: usize,
    /// Mapped objects, and those replaced by their model.
    pub mapped: usize,
    pub replaced: usize,
    /// Pile objects given more than one identity.
    pub split: usize,
    /// ADD and ADD-S (m) of each replaced object's pose against the truth,
    /// and whether its class is symmetric (ADD(-S), the usual summary,
    /// takes ADD-S for those and ADD for the others).
    pub add: Vec<f64>,
    pub add_s: Vec<f64>,
    pub symmetric: Vec<bool>,
    /// ADD(-S) (m) of every mapped object with an estimate and a pile
    /// object it stands for, replaced or not: what the pose rows carry.
    #[serde(default)]
    pub estimated_add_or_add_s: Vec<f64>,
    /// Seconds the scan took (render, map, pose estimation).
    pub seconds: f64,
}

impl MappingQuality {
    /// ADD(-S) of each replaced object: ADD-S for symmetric classes, ADD
    /// for the others.
    pub fn add_or_add_s(&self) -> Vec<f64> {
        self.symmetric
            .iter()
            .zip(self.add.iter().zip(&self.add_s))
            .map(|(s, (a, b))| if *s { *b } else { *a })
            .collect()
    }
}

/// Fewer pixels of an object in every view: not visible to the scan.
pub const VISIBLE_PIXELS: usize = 20;

/// A pile scanned and mapped: what the observation and the quality table
/// are made from (the map's octrees are dropped: they are large).
#[derive(Clone, Debug)]
pub struct MappedPile {
    pub objects: Vec<PerceivedObject>,
    /// The map's cell size (m).
    pub resolution: f64,
    pub quality: MappingQuality,
}

impl MappedPile {
    /// Scans and maps the pile of `scene` (noise drawn from its seed).
    pub fn scan(scene: &Scene<'_>, models: &[Model], cfg: &ScanConfig) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(scene.seed);
        rng.set_stream(3);
        let s = scan_pile(
            scene.world,
            scene.colliders,
            scene.classes,
            models,
            cfg,
            &mut rng,
        );
        let truth = s.truth_of();
        let objects: Vec<PerceivedObject> = s
            .map
            .objects()
            .iter()
            .zip(&truth)
            .map(|(m, t)| PerceivedObject {
                class: m.class,
                truth: *t,
                views: m.views,
                pose: m.estimate.map(|e| e.pose),
                replaced: m.replaced,
                margin: m.margin,
                surface: m.surface(),
            })
            .collect();
        let true_pose = |o: usize| {
            let body = scene.world.colliders[scene.colliders[o]]
                .parent()
                .expect("pile objects have bodies");
            scene.world.bodies[body].position().cast::<f64>()
        };
        let mut q = MappingQuality {
            visible: s.seen.iter().filter(|n| **n >= VISIBLE_PIXELS).count(),
            detected: (0..scene.colliders.len())
                .filter(|o| s.seen[*o] >= VISIBLE_PIXELS && truth.contains(&Some(*o)))
                .count(),
            mapped: objects.len(),
            replaced: objects.iter().filter(|o| o.replaced).count(),
            split: s.identities.iter().filter(|i| i.len() > 1).count(),
            seconds: s.render_s + s.map_s + s.pose_s,
            ..MappingQuality::default()
        };
        for o in &objects {
            let (Some(t), Some(pose), Some(model)) = (o.truth, o.pose, models.get(o.class)) else {
                continue;
            };
            let (add, add_s) = (
                model.add(&true_pose(t), &pose),
                model.add_s(&true_pose(t), &pose),
            );
            q.estimated_add_or_add_s
                .push(if model.symmetric { add_s } else { add });
            if o.replaced {
                q.add.push(add);
                q.add_s.push(add_s);
                q.symmetric.push(model.symmetric);
            }
        }
        Self {
            objects,
            resolution: cfg.map.resolution,
            quality: q,
        }
    }

    /// The mapped object standing for pile object `target` (most views).
    pub fn find(&self, target: usize) -> Option<usize> {
        (0..self.objects.len())
            .filter(|i| self.objects[*i].truth == Some(target))
            .max_by_key(|i| (self.objects[*i].views, std::cmp::Reverse(*i)))
    }

    /// Heights and owners (indices into `objects`) of the mapped surfaces,
    /// as [`mapping::map::heightmap_of`] makes them.
    pub fn heightmap(
        &self,
        center: [f64; 2],
        size: usize,
        resolution: f64,
    ) -> (Vec<f32>, Vec<Option<usize>>) {
        let surfaces: Vec<&[Point3<f64>]> =
            self.objects.iter().map(|o| o.surface.as_slice()).collect();
        mapping::map::heightmap_of(&surfaces, self.resolution, center, size, resolution)
    }

    /// The grasp point of mapped object `o`: the centroid of its surface
    /// seen from above (its pixels of a 4 mm heightmap), moved onto the
    /// nearest of those points, and the surface normal there (the least
    /// principal axis of the points within 2 cm, pointing up).
    pub fn grasp_point(&self, o: usize) -> Option<(Point3<f64>, Vector3<f64>)> {
        let s = &self.objects[o].surface;
        if s.is_empty() {
            return None;
        }
        let c = s.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / s.len() as f64;
        let (size, res) = (96, 0.004);
        let (h, owner) = self.heightmap([c.x, c.y], size, res);
        let half = size as f64 / 2.0;
        let top: Vec<Point3<f64>> = (0..size * size)
            .filter(|i| owner[*i] == Some(o))
            .map(|i| {
                let (r, col) = ((i / size) as f64, (i % size) as f64);
                Point3::new(
                    c.x + (col + 0.5 - half) * res,
                    c.y - (r + 0.5 - half) * res,
                    h[i] as f64,
                )
            })
            .collect();
        if top.is_empty() {
            return None;
        }
        let m = top.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / top.len() as f64;
        let at = *top
            .iter()
            .min_by(|a, b| (a.coords - m).norm().total_cmp(&(b.coords - m).norm()))
            .expect("non-empty");
        let near: Vec<&Point3<f64>> = top.iter().filter(|p| (*p - at).norm() < 0.02).collect();
        let mean = near.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / near.len() as f64;
        let cov = near.iter().fold(rapier3d::na::Matrix3::zeros(), |a, p| {
            let d = p.coords - mean;
            a + d * d.transpose()
        });
        let eig = cov.symmetric_eigen();
        let k = eig.eigenvalues.imin();
        let mut n: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
        if n.z < 0.0 {
            n = -n;
        }
        Some((at, n))
    }

    /// The pose rows with mapped object `target` flagged: one row per
    /// object with a pose estimate, at most [`MAX_OBJECTS`] (the target
    /// first, then those seen in most views), in map order.
    pub fn pose_rows(
        &self,
        target: Option<usize>,
        grasp_xy: [f32; 2],
        num_classes: usize,
    ) -> (Vec<f32>, Vec<bool>) {
        let mut keep: Vec<usize> = (0..self.objects.len())
            .filter(|i| self.objects[*i].pose.is_some())
            .collect();
        keep.sort_by_key(|i| {
            (
                Some(*i) != target,
                std::cmp::Reverse(self.objects[*i].views),
            )
        });
        keep.truncate(MAX_OBJECTS);
        keep.sort();
        let states: Vec<ObjectState> = keep
            .iter()
            .map(|i| ObjectState {
                class: self.objects[*i].class,
                pose: self.objects[*i]
                    .pose
                    .expect("kept for its pose")
                    .cast::<f32>(),
                visibility: 1.0,
            })
            .collect();
        // No row is the target's when the map did not find it.
        let flagged = target
            .and_then(|t| keep.iter().position(|i| *i == t))
            .unwrap_or(usize::MAX);
        pose_observation::<rand_chacha::ChaCha8Rng>(&states, flagged, grasp_xy, num_classes, None)
    }
}

/// One pile's map with the episode's target found in it.
struct Perceived {
    pile: Arc<MappedPile>,
    target: Option<usize>,
}

impl PerceivedPile for Perceived {
    fn grasp_point(&self) -> Option<[f32; 3]> {
        let (p, _) = self.pile.grasp_point(self.target?)?;
        Some([p.x as f32, p.y as f32, p.z as f32])
    }

    fn heightmap(&self, center: [f32; 2], size: usize, resolution: f32) -> Vec<f32> {
        let (h, owner) = self.pile.heightmap(
            [center[0] as f64, center[1] as f64],
            size,
            resolution as f64,
        );
        let mut out = h;
        out.extend(owner.iter().map(|o| {
            if o.is_some() && *o == self.target {
                1.0
            } else {
                0.0
            }
        }));
        out
    }

    fn pose_rows(&self, grasp_xy: [f32; 2], num_classes: usize) -> (Vec<f32>, Vec<bool>) {
        self.pile.pose_rows(self.target, grasp_xy, num_classes)
    }
}

/// The mapping pipeline as the environment's perception stack: the pile
/// scanned by the wrist camera and mapped (default [`ScanConfig`]), the
/// target being the mapped object that stands for the episode's target.
/// Each pile (by seed) is mapped once and kept, so that every method
/// evaluated on it sees the same map; one perceiver serves one pile source.
pub struct MappedPerceiver {
    models: Arc<Vec<Model>>,
    cfg: ScanConfig,
    piles: Mutex<BTreeMap<u64, Arc<MappedPile>>>,
}

impl MappedPerceiver {
    /// A perceiver for the piles of `set`, scanning with `cfg`.
    pub fn new(set: &ObjectSet, cfg: ScanConfig) -> Self {
        Self {
            models: Arc::new(class_models(set, cfg.intrinsics)),
            cfg,
            piles: Mutex::new(BTreeMap::new()),
        }
    }

    /// The class models poses are estimated against.
    pub fn models(&self) -> &[Model] {
        &self.models
    }

    /// The map of pile `seed`, if it was mapped.
    pub fn pile(&self, seed: u64) -> Option<Arc<MappedPile>> {
        self.piles
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&seed)
            .cloned()
    }

    /// The quality of every pile mapped so far, by seed.
    pub fn qualities(&self) -> BTreeMap<u64, MappingQuality> {
        self.piles
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
            .map(|(s, p)| (*s, p.quality.clone()))
            .collect()
    }
}

impl Perceiver for MappedPerceiver {
    fn perceive(&self, scene: &Scene<'_>) -> sim::Result<Box<dyn PerceivedPile>> {
        let known = self
            .piles
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&scene.seed)
            .cloned();
        let pile = match known {
            Some(p) => p,
            None => {
                // Mapped outside the lock: piles map in parallel.
                let p = Arc::new(MappedPile::scan(scene, &self.models, &self.cfg));
                self.piles
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .entry(scene.seed)
                    .or_insert(p)
                    .clone()
            }
        };
        let target = pile.find(scene.target);
        Ok(Box::new(Perceived { pile, target }))
    }
}
