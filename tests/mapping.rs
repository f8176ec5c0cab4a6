//! The object-level map on a simulated pile: views from the wrist camera's
//! scan positions with the simulator's own instance masks as detections
//! (a perfect detector), fused; each object keeps one identity across the
//! views and the map's heightmap matches the simulator's.

use mapping::{Assignment, Detection, Frame, MapConfig, Mask, ObjectMap};
use rapier3d::na::Point3;
use sim::camera::{render, scan_trajectory, Intrinsics};
use sim::objects::ObjectSetSpec;
use sim::pile::{generate_pile, spawn_pile, PileConfig, Spawn};

#[test]
fn a_scanned_pile_is_mapped_with_stable_identities_and_its_heightmap() {
    let set = ObjectSetSpec::Ycb7.load().unwrap();
    let pile = generate_pile(&set, 9000, &PileConfig::default()).unwrap();
    let (world, handles) = spawn_pile(&set, &pile.objects, Spawn::Asleep);
    let colliders: Vec<_> = handles.iter().map(|h| h.1).collect();
    let k = Intrinsics::d435(160, 120);
    let at = Point3::new(0.5, 0.0, 0.05);
    let mut map = ObjectMap::new(MapConfig::default());
    // Which mapped identity each pile object got, view after view.
    let mut identity = vec![None; colliders.len()];
    // The first view from straight above, then 24 around a circle of
    // 0.15 m (4 cm apart).
    for pose in scan_trajectory(at, 0.15, 0.7, 25) {
        let view = render(&world, &colliders, &pose, k, 2.0);
        let points: Vec<_> = (0..view.range.len())
            .map(|i| view.point(i).map(|p| Point3::new(p.x, p.y, p.z)))
            .collect();
        let mut seen = Vec::new();
        let mut detections = Vec::new();
        for obj in 0..colliders.len() {
            let mut mask = Mask::new(k.width, k.height);
            for (m, i) in mask.pixels.iter_mut().zip(&view.instance) {
                *m = *i == Some(obj);
            }
            if mask.area() >= 20 {
                seen.push(obj);
                detections.push(Detection {
                    mask,
                    class: pile.objects[obj].class as usize,
                    confidence: 1.0,
                });
            }
        }
        let frame = Frame {
            intrinsics: k,
            pose,
            points: &points,
            detections: &detections,
        };
        for (obj, a) in seen.iter().zip(map.integrate(&frame)) {
            let id = match a {
                Assignment::Existing(id) | Assignment::New(id) => id,
                Assignment::AtEdge => continue,
                Assignment::LowConfidence => unreachable!("confidence 1"),
            };
            let was = identity[*obj].get_or_insert(id);
            assert_eq!(*was, id, "object {obj} changed identity");
        }
    }
    // One identity per object, none shared.
    let ids: Vec<u32> = identity.iter().flatten().copied().collect();
    let mut unique = ids.clone();
    unique.sort();
    unique.dedup();
    assert_eq!(unique.len(), ids.len(), "{identity:?}");
    assert_eq!(map.objects().len(), ids.len());
    assert!(ids.len() >= colliders.len() - 1, "{identity:?}");
    // The map's heightmap against the simulator's (4 mm pixels, 1 cm cells:
    // a cell's centre is within 5 mm of the surface in it; unseen pixels
    // count as errors).
    let truth =
        sim::observation::render_heightmap(&world, &colliders, None, [0.5, 0.0], 128, 0.004);
    let (mapped, _) = map.heightmap([0.5, 0.0], 128, 0.004);
    let object_pixels: Vec<usize> = (0..128 * 128).filter(|i| truth[*i] > 0.01).collect();
    let errors: Vec<f32> = object_pixels
        .iter()
        .map(|i| (mapped[*i] - truth[*i]).abs())
        .collect();
    let mean = errors.iter().sum::<f32>() / errors.len() as f32;
    let within = errors.iter().filter(|e| **e <= 0.015).count() as f32 / errors.len() as f32;
    eprintln!(
        "{} objects mapped; heightmap over {} object pixels: mean error {:.4} m, {:.1} % within 1.5 cm",
        ids.len(),
        object_pixels.len(),
        mean,
        100.0 * within
    );
    assert!(mean < 0.01 && within > 0.85, "mean {mean}, within {within}");
}
