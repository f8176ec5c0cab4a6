//! The object-level map on a simulated pile (`fleet::perception`): the
//! wrist camera's scan trajectory over the bin, detections from the
//! simulated detector over the simulator's instance images, fused by
//! `mapping::ObjectMap`. With a
//! perfect camera and detector every object keeps one identity over the
//! views and the map's heightmap matches the simulator's; with depth noise
//! and an imperfect detector the map still follows the pile.

use std::collections::{BTreeMap, BTreeSet};

use fleet::perception::{scan_pile, ScanConfig};
use mapping::DetectorNoise;
use rand::SeedableRng;
use sim::camera::DepthNoise;
use sim::objects::ObjectSetSpec;
use sim::pile::{generate_pile, spawn_pile, PileConfig, Spawn};

/// What a scan of pile `seed` gave: the identities each pile object got,
/// and the heightmap's error against the simulator's over the object
/// pixels (mean, share within 1.5 cm).
struct Scanned {
    identities: Vec<BTreeSet<u32>>,
    mapped: usize,
    mean_error: f32,
    within: f32,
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
    let s = scan_pile(&world, &colliders, &classes, &cfg, &mut rng);
    let truth =
        sim::observation::render_heightmap(&world, &colliders, None, [0.5, 0.0], 128, 0.004);
    let (mapped, _) = s.map.heightmap([0.5, 0.0], 128, 0.004);
    let object_pixels: Vec<usize> = (0..128 * 128).filter(|i| truth[*i] > 0.01).collect();
    let errors: Vec<f32> = object_pixels
        .iter()
        .map(|i| (mapped[*i] - truth[*i]).abs())
        .collect();
    let out = Scanned {
        mapped: s.map.objects().len(),
        mean_error: errors.iter().sum::<f32>() / errors.len() as f32,
        within: errors.iter().filter(|e| **e <= 0.015).count() as f32 / errors.len() as f32,
        identities: s.identities,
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
    assert!(
        s.mean_error < 0.01 && s.within > 0.85,
        "{} {}",
        s.mean_error,
        s.within
    );
}

#[test]
fn depth_noise_and_an_imperfect_detector_still_map_the_pile() {
    let s = scan(9001, Some(DepthNoise::default()), DetectorNoise::default());
    let split = s.identities.iter().filter(|ids| ids.len() > 1).count();
    assert!(split <= 1, "{:?}", s.identities);
    assert!(
        s.mean_error < 0.015 && s.within > 0.75,
        "{} {}",
        s.mean_error,
        s.within
    );
}
