//! The fused CPU kernels give the libtorch path's Q-values (to 1e-5) for
//! every network kind and action set, object count and mask pattern,
//! instruction set and thread count.

use qnet::batch::synthetic_observation;
use qnet::fused::Isa;
use qnet::{ModelKind, NetConfig, ObsBatch, QNet, Scoring};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim::actions::ActionSetKind;
use sim::observation::MAX_OBJECTS;
use sim::Observation;
use tch::{Device, Tensor};

/// Observations with 1..=8 objects; every third has its rows scattered
/// over the 8 slots (absent rows between present ones).
fn observations(seed: u64, n: usize) -> Vec<Observation> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|i| {
            let k = 1 + i % MAX_OBJECTS;
            let mut o = synthetic_observation(&mut rng, k, 7);
            if i % 3 == 2 {
                let row = o.objects.len() / MAX_OBJECTS;
                for _ in 0..6 {
                    let (a, b) = (rng.gen_range(0..MAX_OBJECTS), rng.gen_range(0..MAX_OBJECTS));
                    o.object_mask.swap(a, b);
                    for c in 0..row {
                        o.objects.swap(a * row + c, b * row + c);
                    }
                }
            }
            o
        })
        .collect()
}

fn batch(obs: &[Observation]) -> ObsBatch {
    let refs: Vec<&Observation> = obs.iter().collect();
    ObsBatch::from_observations(&refs, 7, Device::Cpu).unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

fn isas() -> Vec<Isa> {
    let mut v = vec![Isa::Portable];
    if Isa::detect() == Isa::Avx2Fma {
        v.push(Isa::Avx2Fma);
    } else {
        eprintln!("this CPU has no AVX2/FMA: only the portable kernels are checked");
    }
    v
}

#[test]
fn fused_scoring_is_the_default_on_the_cpu() {
    let net = QNet::new(
        NetConfig::new(ModelKind::Fusion, ActionSetKind::Paper),
        Device::Cpu,
    );
    assert_eq!(net.scoring(), Scoring::Fused(Isa::detect()));
}

#[test]
fn fused_kernels_match_libtorch_for_every_network_and_action_set() {
    let obs = observations(1, 12);
    let b = batch(&obs);
    for (i, kind) in ModelKind::ALL.into_iter().enumerate() {
        for set in [ActionSetKind::Paper, ActionSetKind::Reference] {
            tch::manual_seed(10 + i as i64);
            let mut net = QNet::new(NetConfig::new(kind, set), Device::Cpu);
            net.set_scoring(Scoring::Libtorch);
            let want = net.q_values(&b);
            let want_max = net.q_max(&b, 9);
            assert_eq!(want.size(), [12, net.num_actions() as i64]);
            for isa in isas() {
                for threads in [1, 2] {
                    tch::set_num_threads(threads);
                    net.set_scoring(Scoring::Fused(isa));
                    let got = net.q_values(&b);
                    let d = max_abs_diff(&got, &want);
                    assert!(d <= 1e-5, "{kind} {set} {isa:?} {threads} threads: {d}");
                    let dm = max_abs_diff(&net.q_max(&b, 9), &want_max);
                    assert!(dm <= 1e-5, "{kind} {set} {isa:?} max: {dm}");
                    // The per-observation path agrees too.
                    let one = net.q_values_one(&obs[4]).unwrap();
                    let w = Vec::<f32>::try_from(&want.get(4)).unwrap();
                    let d1 = one
                        .iter()
                        .zip(&w)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0.0f32, f32::max);
                    assert!(d1 <= 1e-5, "{kind} {set} {isa:?} one: {d1}");
                }
            }
        }
    }
}

#[test]
fn fused_kernels_match_libtorch_with_large_weights() {
    // Weights scaled up so activations, attention logits and layer-norm
    // inputs are far from the initialisation's small range.
    let obs = observations(2, 8);
    let b = batch(&obs);
    for kind in [ModelKind::Fusion, ModelKind::Pose] {
        tch::manual_seed(4);
        let mut net = QNet::new(NetConfig::new(kind, ActionSetKind::Reference), Device::Cpu);
        tch::no_grad(|| {
            for (_, mut t) in net.named_parameters() {
                let scaled = &t * 3.0;
                t.copy_(&scaled);
            }
        });
        net.set_scoring(Scoring::Libtorch);
        let want = net.q_values(&b);
        let scale = want.abs().max().double_value(&[]).max(1.0);
        for isa in isas() {
            net.set_scoring(Scoring::Fused(isa));
            let d = max_abs_diff(&net.q_values(&b), &want);
            assert!(d <= 1e-5 * scale, "{kind} {isa:?}: {d} (Q up to {scale})");
        }
    }
}
