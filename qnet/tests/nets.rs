//! Network shapes, parameter counts, masking, action scoring and blobs.

use std::sync::Arc;

use qnet::{blob, ModelKind, NetConfig, ObsBatch, QNet};
use sim::actions::ActionSetKind;
use sim::Observation;
use tch::{Device, Kind, Tensor};

/// A synthetic observation with `n` objects (deterministic from `seed`).
fn obs(seed: u64, n: usize) -> Observation {
    let mut x = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut next = move || {
        x = x
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((x >> 33) as f32 / (1u64 << 31) as f32) - 0.5
    };
    let heightmap: Vec<f32> = (0..2 * 128 * 128)
        .map(|i| {
            if i < 128 * 128 {
                0.1 + 0.1 * next()
            } else {
                f32::from(next() > 0.3)
            }
        })
        .collect();
    let mut objects = vec![0.0f32; 8 * 15];
    let mut mask = vec![false; 8];
    for k in 0..n {
        let r = &mut objects[k * 15..(k + 1) * 15];
        r[0] = f32::from(k == 0);
        r[1 + (k % 7)] = 1.0;
        for v in &mut r[8..15] {
            *v = next();
        }
        mask[k] = true;
    }
    Observation {
        heightmap: Arc::from(heightmap),
        objects,
        object_mask: mask,
        ee_history: (0..35).map(|_| next()).collect(),
        num_classes: 7,
        grasp_xy: [0.5, 0.0],
    }
}

fn batch(net: &QNet, obs: &[Observation]) -> ObsBatch {
    let refs: Vec<&Observation> = obs.iter().collect();
    ObsBatch::from_observations(&refs, 7, net.device()).unwrap()
}

#[test]
fn fusion_has_the_reference_parameter_count() {
    let net = QNet::new(
        NetConfig::new(ModelKind::Fusion, ActionSetKind::Reference),
        Device::Cpu,
    );
    assert_eq!(net.num_parameters(), 70_686);
    let paper = QNet::new(
        NetConfig::new(ModelKind::Fusion, ActionSetKind::Paper),
        Device::Cpu,
    );
    assert_eq!(paper.num_parameters(), 70_686 - 33);
    // Pose-only is the reference PoseNet: fusion minus the image branch and mixing layer.
    let pose = QNet::new(
        NetConfig::new(ModelKind::Pose, ActionSetKind::Reference),
        Device::Cpu,
    );
    assert_eq!(pose.num_parameters(), 70_686 - 30_460 - 2_080 - 2_080);
}

#[test]
fn shapes_for_every_variant_and_action_set() {
    tch::manual_seed(0);
    let data: Vec<Observation> = (0..3).map(|s| obs(s, 3 + s as usize)).collect();
    for kind in ModelKind::ALL {
        for set in [ActionSetKind::Paper, ActionSetKind::Reference] {
            let net = QNet::new(NetConfig::new(kind, set), Device::Cpu);
            let b = batch(&net, &data);
            let n = if set == ActionSetKind::Paper {
                729
            } else {
                972
            };
            let q = net.q_values(&b);
            assert_eq!(q.size(), [3, n], "{kind} {set}");
            assert_eq!(net.num_actions(), n as usize);
            // The taken-action path and the max agree with the full table.
            let actions = Tensor::from_slice(&[0i64, (n - 1), 365]);
            let taken = net.q_taken(&b, &actions, false);
            let want = q.gather(1, &actions.unsqueeze(1), false).squeeze_dim(1);
            assert!(
                taken.allclose(&want, 1e-5, 1e-6, false),
                "{kind} {set}: taken"
            );
            let (max, _) = q.max_dim(1, false);
            for chunk in [1, 7, 1000] {
                assert!(
                    net.q_max(&b, chunk).allclose(&max, 1e-5, 1e-6, false),
                    "{kind} {set}: max"
                );
            }
            assert_eq!(net.q_values_one(&data[0]).unwrap().len(), n as usize);
        }
    }
}

#[test]
fn a_masked_row_changes_nothing() {
    tch::manual_seed(1);
    for kind in ModelKind::ALL {
        let net = QNet::new(NetConfig::new(kind, ActionSetKind::Paper), Device::Cpu);
        let a = obs(7, 3);
        let mut b = a.clone();
        // Garbage in a row that the mask says is absent.
        for v in &mut b.objects[5 * 15..6 * 15] {
            *v = 3.0;
        }
        let qa = net.q_values(&batch(&net, &[a]));
        let qb = net.q_values(&batch(&net, &[b]));
        assert!(qa.allclose(&qb, 1e-6, 1e-6, false), "{kind}");
    }
}

#[test]
fn bad_observations_are_refused_with_the_field() {
    let net = QNet::new(
        NetConfig::new(ModelKind::Pose, ActionSetKind::Paper),
        Device::Cpu,
    );
    let mut o = obs(1, 2);
    o.ee_history.pop();
    let e = ObsBatch::from_observations(&[&o], 7, Device::Cpu)
        .unwrap_err()
        .to_string();
    testkit::assert_contains(&e, &["ee_history", "34"]);
    let mut o = obs(1, 2);
    o.objects[9] = f32::NAN;
    let e = net.q_values_one(&o).unwrap_err().to_string();
    testkit::assert_contains(&e, &["objects[9]", "finite"]);
}

#[test]
fn blobs_round_trip_and_refuse_other_networks() {
    tch::manual_seed(2);
    let cfg = NetConfig::new(ModelKind::FusionLite, ActionSetKind::Paper);
    let a = QNet::new(cfg, Device::Cpu);
    let mut b = QNet::new(cfg, Device::Cpu);
    let o = [obs(3, 4)];
    assert!(!a
        .q_values(&batch(&a, &o))
        .allclose(&b.q_values(&batch(&b, &o)), 1e-6, 1e-6, false));
    let bytes = blob::encode(&a, 17);
    let info = blob::info(&bytes).unwrap();
    assert_eq!(
        (info.version, info.model.as_str(), info.parameters as i64),
        (17, "fusion-lite", a.num_parameters())
    );
    assert_eq!(blob::load_into(&mut b, &bytes).unwrap(), 17);
    assert_eq!(
        a.q_values(&batch(&a, &o)).to_kind(Kind::Float),
        b.q_values(&batch(&b, &o)).to_kind(Kind::Float)
    );
    // Another model, another action set, corruption: refused with the reason.
    let mut pose = QNet::new(
        NetConfig::new(ModelKind::Pose, ActionSetKind::Paper),
        Device::Cpu,
    );
    let e = blob::load_into(&mut pose, &bytes).unwrap_err().to_string();
    testkit::assert_contains(&e, &["fusion-lite", "pose"]);
    let mut other = QNet::new(
        NetConfig::new(ModelKind::FusionLite, ActionSetKind::Reference),
        Device::Cpu,
    );
    let e = blob::load_into(&mut other, &bytes).unwrap_err().to_string();
    testkit::assert_contains(&e, &["action set"]);
    let mut bad = bytes.clone();
    bad[100] ^= 0xff;
    assert!(blob::load_into(&mut b, &bad)
        .unwrap_err()
        .to_string()
        .contains("checksum"));
    assert!(blob::load_into(&mut b, &bytes[..10])
        .unwrap_err()
        .to_string()
        .contains("truncated"));
}
