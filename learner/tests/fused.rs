//! The fused CPU kernels on trained networks and real observations: the
//! shipped policies score simulator observations (and the DQN targets of
//! transitions between them) as the libtorch path does, to 1e-5.

use std::path::Path;

use learner::checkpoint;
use learner::dqn::{Batch, TransitionRef};
use qnet::fused::Isa;
use qnet::{ObsBatch, Scoring};
use sim::{Environment, Observation};
use tch::Device;

/// Observations along short episodes of the first evaluation piles
/// (fixed actions, with pose noise so that some rows are missed).
fn real_observations() -> Vec<Observation> {
    observations_of_piles(9000..9010, 12)
}

/// Up to `most` observations along short episodes of `piles`.
fn observations_of_piles(piles: std::ops::Range<u64>, most: usize) -> Vec<Observation> {
    let set = sim::objects::ObjectSetSpec::Ycb7.load().unwrap();
    let cfg = sim::EnvConfig {
        noise: Some(sim::observation::NoiseConfig::EVALUATION),
        ..sim::EnvConfig::default()
    };
    let mut env = sim::PickingEnv::new(
        sim::PileSource::Generate(set, sim::pile::PileConfig::default()),
        cfg,
    )
    .unwrap();
    let mut out = Vec::new();
    for seed in piles {
        let Ok(o) = env.reset(seed) else { continue };
        out.push(o);
        for a in [364usize, 40, 700, 13] {
            match env.step(a) {
                Ok(s) => {
                    out.push(s.observation);
                    if s.done {
                        break;
                    }
                }
                Err(_) => break,
            }
        }
        if out.len() >= most {
            break;
        }
    }
    assert!(out.len() >= 6, "too few observations: {}", out.len());
    out
}

#[test]
fn shipped_policies_score_real_observations_as_libtorch_does() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../policies");
    let obs = real_observations();
    let refs: Vec<&Observation> = obs.iter().collect();
    let isas: Vec<Isa> = [Isa::Portable, Isa::Avx2Fma, Isa::Avx512]
        .into_iter()
        .filter(|i| i.supported())
        .collect();
    for name in ["fusion", "pose", "conv", "fusion-lite"] {
        let dir = checkpoint::latest(&root.join(name)).unwrap().unwrap();
        let mut dqn = checkpoint::load(&dir, Device::Cpu).unwrap();
        let b = ObsBatch::from_observations(&refs, 7, Device::Cpu).unwrap();
        // Transitions between consecutive observations, for the targets.
        let ts: Vec<TransitionRef> = (0..obs.len() - 1)
            .map(|i| TransitionRef {
                obs: &obs[i],
                action: i,
                reward: -0.1,
                next_obs: Some(&obs[i + 1]),
                weight: 1.0,
            })
            .collect();
        let batch = Batch::new(&ts, 7, dqn.online.num_actions(), Device::Cpu).unwrap();
        dqn.online.set_scoring(Scoring::Libtorch);
        dqn.target.set_scoring(Scoring::Libtorch);
        let want = dqn.online.q_values(&b);
        let want_y = dqn.targets(&batch);
        for isa in &isas {
            dqn.online.set_scoring(Scoring::Fused(*isa));
            dqn.target.set_scoring(Scoring::Fused(*isa));
            let d = (dqn.online.q_values(&b) - &want)
                .abs()
                .max()
                .double_value(&[]);
            assert!(d <= 1e-5, "{name} {isa:?}: Q differs by {d}");
            let dy = (dqn.targets(&batch) - &want_y)
                .abs()
                .max()
                .double_value(&[]);
            assert!(dy <= 1e-5, "{name} {isa:?}: TD targets differ by {dy}");
            // The greedy action is the same wherever the best two differ by
            // more than the tolerance.
            let got = dqn.online.q_values(&b);
            let (top, _) = want.topk(2, 1, true, true);
            let gap = (top.select(1, 0) - top.select(1, 1)).ge(1e-4);
            let same = got.argmax(1, false).eq_tensor(&want.argmax(1, false));
            let bad = gap.logical_and(&same.logical_not()).sum(tch::Kind::Int64);
            assert_eq!(
                bad.int64_value(&[]),
                0,
                "{name} {isa:?}: greedy action differs"
            );
        }
    }
}

/// The bf16 option on the shipped policies and real observations: the TD
/// targets' error stays within the bound measured for it (with margin),
/// and the greedy action (from the fp32 rescoring of the best bf16
/// candidates) agrees with fp32 on at least 99 % of the states, the bf16
/// scan's own on at least 95 % (the training run's agreement on real
/// replay batches is in BENCHMARKS.md, "bf16 target max").
#[test]
fn the_bf16_target_max_agrees_with_fp32_on_real_observations() {
    let Some(bf16) = Isa::amx_bf16() else {
        eprintln!("skipped: this CPU has no AMX-BF16 (or the kernel refused the tile state)");
        return;
    };
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../policies");
    let obs = observations_of_piles(9000..9040, 120);
    let refs: Vec<&Observation> = obs.iter().collect();
    for name in ["fusion", "pose", "conv", "fusion-lite"] {
        let dir = checkpoint::latest(&root.join(name)).unwrap().unwrap();
        let mut dqn = checkpoint::load(&dir, Device::Cpu).unwrap();
        let ts: Vec<TransitionRef> = (0..obs.len() - 1)
            .map(|i| TransitionRef {
                obs: &obs[i],
                action: i % dqn.online.num_actions(),
                reward: -0.1,
                next_obs: Some(&obs[i + 1]),
                weight: 1.0,
            })
            .collect();
        let batch = Batch::new(&ts, 7, dqn.online.num_actions(), Device::Cpu).unwrap();
        let want_y = dqn.targets(&batch);
        dqn.target.set_scoring(Scoring::Fused(bf16));
        let dy = (dqn.targets(&batch) - &want_y)
            .abs()
            .max()
            .double_value(&[]);
        let a = dqn.target_agreement(&batch).expect("bf16 is on");
        let b = ObsBatch::from_observations(&refs, 7, Device::Cpu).unwrap();
        let scale = dqn.online.q_values(&b).abs().max().double_value(&[]);
        eprintln!(
            "{name}: {} states, greedy agreement {:.3} (bf16 scan alone {:.3}), max error {:.2e} (TD targets {dy:.2e}, |Q| up to {scale:.3}), near ties {:.3}",
            obs.len() - 1,
            a.greedy,
            a.scan_greedy,
            a.max_abs_error,
            a.near_ties
        );
        assert!(
            dy <= 1e-2 * scale.max(1e-3),
            "{name}: TD targets differ by {dy}"
        );
        assert!(a.greedy >= 0.99, "{name}: greedy agreement {}", a.greedy);
        assert!(
            a.scan_greedy >= 0.95,
            "{name}: scan agreement {}",
            a.scan_greedy
        );
    }
}
