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

/// The exact instruction sets this CPU has (the portable kernels always).
fn isas() -> Vec<Isa> {
    let v: Vec<Isa> = [Isa::Portable, Isa::Avx2Fma, Isa::Avx512]
        .into_iter()
        .filter(|i| i.supported())
        .collect();
    if v.len() < 3 {
        eprintln!("this CPU lacks AVX2/FMA or AVX-512: checking only {v:?}");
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

#[test]
fn the_bf16_option_is_never_chosen_unless_asked() {
    assert!(Isa::detect().exact(), "{:?}", Isa::detect());
    assert!(!Isa::AmxBf16.exact());
    for kind in ModelKind::ALL {
        let net = QNet::new(NetConfig::new(kind, ActionSetKind::Paper), Device::Cpu);
        assert!(matches!(net.scoring(), Scoring::Fused(i) if i.exact()));
    }
}

/// The bf16 option against the libtorch path on random networks: the
/// error of every Q-value, relative to the largest, stays within what was
/// measured (with margin), and the greedy action is the same wherever the
/// best two Q-values differ by more than that error.
#[test]
fn the_bf16_option_stays_within_its_measured_error() {
    let Some(bf16) = Isa::amx_bf16() else {
        eprintln!("skipped: this CPU has no AMX-BF16 (or the kernel refused the tile state)");
        return;
    };
    let obs = observations(3, 16);
    let b = batch(&obs);
    for (i, kind) in ModelKind::ALL.into_iter().enumerate() {
        for set in [ActionSetKind::Paper, ActionSetKind::Reference] {
            tch::manual_seed(20 + i as i64);
            let mut net = QNet::new(NetConfig::new(kind, set), Device::Cpu);
            net.set_scoring(Scoring::Libtorch);
            let want = net.q_values(&b);
            let want_max = net.q_max(&b, 9);
            let scale = want.abs().max().double_value(&[]).max(1e-3);
            net.set_scoring(Scoring::Fused(bf16));
            let got = net.q_values(&b);
            let rel = max_abs_diff(&got, &want) / scale;
            let rel_max = max_abs_diff(&net.q_max(&b, 9), &want_max) / scale;
            eprintln!("{kind} {set}: bf16 error {rel:.2e} of the largest Q, max {rel_max:.2e}");
            assert!(rel <= BF16_REL_ERROR, "{kind} {set}: {rel:.2e}");
            assert!(rel_max <= BF16_REL_ERROR, "{kind} {set} max: {rel_max:.2e}");
            let (top, _) = want.topk(2, 1, true, true);
            let gap = (top.select(1, 0) - top.select(1, 1)).ge(2.0 * BF16_REL_ERROR * scale);
            let same = got.argmax(1, false).eq_tensor(&want.argmax(1, false));
            let bad = gap.logical_and(&same.logical_not()).sum(tch::Kind::Int64);
            assert_eq!(
                bad.int64_value(&[]),
                0,
                "{kind} {set}: greedy action differs"
            );
        }
    }
}

/// `q_best` is the max and first argmax of `q_values` on every path.
#[test]
fn the_best_action_is_the_max_and_first_argmax_of_the_q_values() {
    // The libtorch path is compared bit for bit with itself over different
    // batch shapes, which libtorch's intra-op threads may split differently
    // (one ulp apart seen with two threads): one thread, as `make test` sets.
    tch::set_num_threads(1);
    let obs = observations(5, 10);
    let b = batch(&obs);
    for kind in ModelKind::ALL {
        tch::manual_seed(30);
        let mut net = QNet::new(NetConfig::new(kind, ActionSetKind::Reference), Device::Cpu);
        let mut scorings = vec![Scoring::Libtorch];
        scorings.extend(isas().into_iter().map(Scoring::Fused));
        for scoring in scorings {
            net.set_scoring(scoring);
            let q = net.q_values(&b);
            let (v, i) = net.q_best(&b);
            assert_eq!(
                max_abs_diff(&v, &q.amax([1], false)),
                0.0,
                "{kind} {scoring:?}"
            );
            assert_eq!(
                Vec::<i64>::try_from(&i).unwrap(),
                Vec::<i64>::try_from(&q.argmax(1, false)).unwrap(),
                "{kind} {scoring:?}"
            );
            assert_eq!(
                max_abs_diff(&net.q_max(&b, 9), &v),
                0.0,
                "{kind} {scoring:?}"
            );
        }
    }
}

/// The bf16 option's max rescores its best bf16 candidates in fp32: the
/// value is exactly the fp32 Q-value of the action it names, never above
/// the fp32 max, and that action is the fp32 greedy one wherever the fp32
/// argmax is among the candidates (here: every state).
#[test]
fn the_bf16_max_is_an_fp32_q_value_of_its_best_candidates() {
    let Some(bf16) = Isa::amx_bf16() else {
        eprintln!("skipped: this CPU has no AMX-BF16 (or the kernel refused the tile state)");
        return;
    };
    let obs = observations(6, 24);
    let b = batch(&obs);
    for (i, kind) in ModelKind::ALL.into_iter().enumerate() {
        for set in [ActionSetKind::Paper, ActionSetKind::Reference] {
            tch::manual_seed(40 + i as i64);
            let mut net = QNet::new(NetConfig::new(kind, set), Device::Cpu);
            let q = net.q_values(&b);
            net.set_scoring(Scoring::Fused(bf16));
            let (v, a) = net.q_best(&b);
            assert_eq!(max_abs_diff(&net.q_max(&b, 9), &v), 0.0, "{kind} {set}");
            let at = q.gather(1, &a.unsqueeze(1), false).squeeze_dim(1);
            assert_eq!(
                max_abs_diff(&at, &v),
                0.0,
                "{kind} {set}: not an fp32 value"
            );
            let below = (q.amax([1], false) - &v).min().double_value(&[]);
            assert!(below >= 0.0, "{kind} {set}: above the fp32 max");
            let same = a.eq_tensor(&q.argmax(1, false)).to_kind(tch::Kind::Float);
            let share = same.mean(tch::Kind::Float).double_value(&[]);
            assert_eq!(share, 1.0, "{kind} {set}: greedy agreement {share}");
        }
    }
}

/// The bound of the bf16 option's error relative to the largest |Q|
/// (see `the_bf16_option_stays_within_its_measured_error`).
const BF16_REL_ERROR: f64 = 2e-2;

#[test]
fn the_fused_encoder_matches_libtorch() {
    if !Isa::Avx512.supported() {
        eprintln!("this CPU lacks AVX-512: the fused encoder is not used, nothing to check");
        return;
    }
    tch::manual_seed(3);
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let enc = qnet::layers::ConvEncoder::new(&(vs.root() / "conv"), 2);
    // Heights and a mask channel as the observations carry them, and
    // larger values (weights are small, so the deep layers see small inputs).
    let x = Tensor::rand([5, 2, 128, 128], (tch::Kind::Float, Device::Cpu)) * 0.4;
    for (name, x) in [("heights", x.shallow_clone()), ("scaled", &x * 25.0)] {
        let want = tch::no_grad(|| enc.forward(&x));
        let scale = want.abs().max().double_value(&[]).max(1e-6);
        assert!(
            scale > 1e-4,
            "{name}: the encoder's output is not trivially zero"
        );
        for threads in [1, 2] {
            let got = tch::no_grad(|| enc.forward_eval(&x, threads));
            assert_eq!(got.size(), want.size());
            let d = max_abs_diff(&got, &want);
            assert!(
                d <= 1e-5 * scale.max(1.0),
                "{name}, {threads} threads: {d} (|out| <= {scale})"
            );
        }
        // A strided (non-contiguous) input is copied, not misread.
        let xt = x.transpose(2, 3).contiguous().transpose(2, 3);
        let got = tch::no_grad(|| enc.forward_eval(&xt, 2));
        assert!(
            max_abs_diff(&got, &want) <= 1e-5 * scale.max(1.0),
            "{name}: strided input"
        );
    }
}
