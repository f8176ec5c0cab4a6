//! The object-level map on a simulated pile (`fleet::perception`): the
//! wrist camera's scan trajectory over the bin, detections from the
//! simulated detector over the simulator's instance images, fused by
//! `mapping::ObjectMap`. With a
//! perfect camera and detector every object keeps one identity over the
//! views and the map's heightmap matches the simulator's; with depth noise
//! and an imperfect detector the map still follows the pile.

use std::collections::{BTreeMap, BTreeSet};

use fleet::perception::{class_models, scan_pile, ScanConfig};
use mapping::{Agreement, DetectorNoise};
use rand::SeedableRng;
use sim::camera::DepthNoise;
use sim::objects::ObjectSetSpec;
use sim::pile::{generate_pile, spawn_pile, PileConfig, PileObject, Spawn};

/// What a scan of pile `seed` gave: the identities each pile object got,
/// and the heightmap's error against the simulator's over the object
/// pixels (mean, share within 1.5 cm).
struct Scanned {
    identities: Vec<BTreeSet<u32>>,
    mapped: usize,
    mean_error: f32,
    within: f32,
}

impl Scanned {
    /// The heightmap's mean error is below `mean` (m) and more than
    /// `within` of the object pixels are within 1.5 cm.
    fn assert_heightmap(&self, mean: f32, within: f32) {
        assert!(
            self.mean_error < mean && self.within > within,
            "mean error {} m, {} within 1.5 cm",
            self.mean_error,
            self.within
        );
    }
}

fn scan(seed: u64, depth_noise: Option<DepthNoise>, detector: DetectorNoise) -> Scanned {
    let set = ObjectSetSpec::Ycb7.load().unwrap();
    let pile = generate_pile(&set, seed, &PileConfig::default()).unwrap();
    let (world, handles) = spawn_pile(&set, &pile.objects, Spawn::Asleep);
    let colliders: Vec<_> = handles.iter().map(|h| h.1).collect();
    let classes: Vec<usize> = pile.objects.iter().map(|o| o.class as usize).collect();
    let cfg = ScanConfig {
        depth_noise,
        detector,
        ..ScanConfig::default()
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let s = scan_pile(&world, &colliders, &classes, &[], &cfg, &mut rng);
    let truth =
        sim::observation::render_heightmap(&world, &colliders, None, [0.5, 0.0], 128, 0.004);
    let surfaces: Vec<_> = s.map.objects().iter().map(|o| o.surface()).collect();
    let refs: Vec<&[_]> = surfaces.iter().map(Vec::as_slice).collect();
    let (mapped, _) = mapping::map::heightmap_of(&refs, cfg.map.resolution, [0.5, 0.0], 128, 0.004);
    let object_pixels: Vec<usize> = (0..128 * 128).filter(|i| truth[*i] > 0.01).collect();
    let errors: Vec<f32> = object_pixels
        .iter()
        .map(|i| (mapped[*i] - truth[*i]).abs())
        .collect();
    let out = Scanned {
        mapped: s.map.objects().len(),
        mean_error: errors.iter().sum::<f32>() / errors.len() as f32,
        within: errors.iter().filter(|e| **e <= 0.015).count() as f32 / errors.len() as f32,
        identities: s
            .identities
            .iter()
            .map(|ids| ids.keys().copied().collect())
            .collect(),
    };
    eprintln!(
        "pile {seed}: {} objects mapped for {} in the pile; identities {:?}; heightmap over {} object pixels: mean error {:.4} m, {:.1} % within 1.5 cm",
        out.mapped,
        colliders.len(),
        out.identities,
        object_pixels.len(),
        out.mean_error,
        100.0 * out.within
    );
    out
}

#[test]
fn a_scanned_pile_is_mapped_with_stable_identities_and_its_heightmap() {
    let s = scan(9000, None, DetectorNoise::perfect());
    // One identity per object, none shared, every object but at most one
    // (always at the image's border) mapped.
    let mut owner = BTreeMap::new();
    for (obj, ids) in s.identities.iter().enumerate() {
        assert!(ids.len() <= 1, "object {obj} changed identity: {ids:?}");
        for id in ids {
            assert_eq!(owner.insert(*id, obj), None, "identity {id} shared");
        }
    }
    assert_eq!(s.mapped, owner.len());
    assert!(owner.len() + 1 >= s.identities.len(), "{:?}", s.identities);
    // 4 mm pixels, 1 cm cells: a cell's centre is within 5 mm of the
    // surface in it; pixels never seen count as errors.
    s.assert_heightmap(0.01, 0.85);
}

#[test]
fn depth_noise_and_an_imperfect_detector_still_map_the_pile() {
    let s = scan(9001, Some(DepthNoise::default()), DetectorNoise::default());
    let split = s.identities.iter().filter(|ids| ids.len() > 1).count();
    assert!(split <= 1, "{:?}", s.identities);
    s.assert_heightmap(0.015, 0.75);
}

/// Each class alone at a known pose above the ground, scanned with a
/// perfect camera and detector and registered against its model: the
/// estimate is within tolerance of the truth (ADD-S for the classes the
/// models say are symmetric), and it replaces the object by its model only
/// after two estimation rounds agreed (the ambiguity check off); with the
/// default check it is replaced exactly when the estimate leads every
/// disagreeing hypothesis by the margin, and so for most classes.
#[test]
fn each_class_pose_is_recovered_and_replaced_only_after_agreeing_estimates() {
    use rand::Rng;
    use rapier3d::na::{Isometry3, Translation3, UnitQuaternion};
    let set = ObjectSetSpec::Ycb7.load().unwrap();
    let cfg = ScanConfig {
        depth_noise: None,
        detector: DetectorNoise::perfect(),
        ..ScanConfig::default()
    };
    let models = class_models(&set, cfg.intrinsics);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let gate = Agreement::default();
    let off = Agreement {
        min_margin: 0.0,
        ..gate
    };
    let mut gated_replaced = 0;
    for class in 0..set.len() {
        let truth = Isometry3::from_parts(
            Translation3::new(0.5, 0.01, 0.12),
            UnitQuaternion::from_euler_angles(
                rng.gen_range(-3.0..3.0),
                rng.gen_range(-1.5..1.5),
                rng.gen_range(-3.0..3.0),
            ),
        );
        let q = truth.rotation.cast::<f32>().into_inner();
        let object = PileObject {
            class: class as u16,
            position: [0.5, 0.01, 0.12],
            rotation: [q.i, q.j, q.k, q.w],
            visibility: 1.0,
        };
        let (world, handles) = spawn_pile(&set, &[object], Spawn::Asleep);
        let colliders = [handles[0].1];
        let scan = |every: usize, agreement: Agreement, rng: &mut rand_chacha::ChaCha8Rng| {
            let cfg = ScanConfig {
                estimate_every: every,
                agreement,
                ..cfg
            };
            scan_pile(&world, &colliders, &[class], &models, &cfg, rng)
        };
        let s = scan(5, off, &mut rng);
        let name = &set.classes()[class].name;
        let obj = &s.map.objects()[0];
        let e = obj.estimate.expect("estimated");
        let model = &models[class];
        let (add, add_s) = (model.add(&truth, &e.pose), model.add_s(&truth, &e.pose));
        eprintln!(
            "{name}: symmetric {}, replaced {}, inliers {:.2}, in free {:.3}, margin {:?}, ADD {add:.4} m, ADD-S {add_s:.4} m",
            model.symmetric, obj.replaced, e.inliers, e.in_free, obj.margin
        );
        if model.symmetric {
            assert!(add_s < 0.01, "{name}: ADD-S {add_s}");
        } else {
            assert!(add < 0.02, "{name}: ADD {add}");
        }
        assert!(obj.replaced, "{name}: estimates from 5 rounds never agreed");
        // The default check refuses only an ambiguous estimate.
        // (Its own generator, so the poses drawn for the next classes stay
        // those the test was written with.)
        let s = scan(
            5,
            gate,
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(class as u64),
        );
        let obj = &s.map.objects()[0];
        let margin = obj.margin.expect("estimated");
        eprintln!(
            "{name} with the ambiguity check: replaced {}, margin {margin:.3}",
            obj.replaced
        );
        assert!(
            obj.replaced || margin < gate.min_margin,
            "{name}: margin {margin}"
        );
        gated_replaced += obj.replaced as usize;
        // One round only (after the last view): nothing to agree with.
        let s = scan(25, gate, &mut rng);
        assert!(s.map.objects()[0].estimate.is_some());
        assert!(
            !s.map.objects()[0].replaced,
            "{name}: replaced after one estimate"
        );
    }
    assert!(
        gated_replaced >= 5,
        "{gated_replaced} of 7 classes replaced with the check"
    );
}
