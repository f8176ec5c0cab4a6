//! DQN updates, a bandit with known optimum, checkpoints and failure handling.

use learner::checkpoint;
use learner::dqn::{Batch, Dqn, DqnConfig, TargetUpdate, TransitionRef};
use learner::LearnerError;
use qnet::batch::synthetic_observation;
use qnet::{blob, ModelKind, NetConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim::actions::{ActionSet, ActionSetKind};
use sim::Observation;
use tch::Device;

fn frozen_target() -> DqnConfig {
    DqnConfig {
        target: TargetUpdate::Hard { every: u64::MAX },
        ..DqnConfig::default()
    }
}

/// `n` random transitions, every other one terminal.
fn transitions(
    rng: &mut ChaCha8Rng,
    n: usize,
    actions: usize,
) -> (Vec<Observation>, Vec<Observation>, Vec<(usize, f32)>) {
    let one = |rng: &mut ChaCha8Rng| {
        let k = rng.gen_range(2..=8);
        synthetic_observation(rng, k, 7)
    };
    let obs = (0..n).map(|_| one(rng)).collect();
    let next = (0..n).map(|_| one(rng)).collect();
    let ar = (0..n)
        .map(|_| (rng.gen_range(0..actions), rng.gen_range(-0.5f32..0.0)))
        .collect();
    (obs, next, ar)
}

fn batch<'a>(
    obs: &'a [Observation],
    next: &'a [Observation],
    ar: &[(usize, f32)],
    dqn: &Dqn,
) -> Batch {
    let ts: Vec<TransitionRef> = (0..obs.len())
        .map(|i| TransitionRef {
            obs: &obs[i],
            action: ar[i].0,
            reward: ar[i].1,
            next_obs: (i % 2 == 0).then_some(&next[i]),
            weight: 1.0,
        })
        .collect();
    Batch::new(&ts, 7, dqn.online.num_actions(), Device::Cpu).unwrap()
}

/// Seeds libtorch and returns the test's own random stream.
fn seeded(seed: u64) -> ChaCha8Rng {
    tch::manual_seed(seed as i64);
    ChaCha8Rng::seed_from_u64(seed)
}

/// A DQN on the CPU.
fn cpu_dqn(net: NetConfig, cfg: DqnConfig) -> Dqn {
    Dqn::new(net, cfg, Device::Cpu).unwrap()
}

#[test]
fn updates_lower_the_loss_on_a_fixed_batch() {
    for kind in [ModelKind::Pose, ModelKind::FusionLite] {
        let mut rng = seeded(3);
        let mut dqn = cpu_dqn(NetConfig::new(kind, ActionSetKind::Paper), frozen_target());
        let (obs, next, ar) = transitions(&mut rng, 16, 729);
        let b = batch(&obs, &next, &ar, &dqn);
        let before = dqn.loss(&b);
        let mut last = None;
        for _ in 0..25 {
            let s = dqn.update(&b).unwrap();
            assert_eq!(s.priorities.len(), 16);
            assert!(s.priorities.iter().all(|p| p.is_finite() && *p >= 0.0));
            last = Some(s);
        }
        assert_eq!(last.unwrap().iteration, 25);
        let after = dqn.loss(&b);
        assert!(after < 0.5 * before, "{kind}: loss {before} -> {after}");
    }
}

#[test]
fn a_contextual_bandit_learns_its_optimal_actions() {
    // Two contexts that differ only in the target's x; the reward is highest
    // for a 5 cm move along +x or -x respectively (and no rotation).
    let mut rng = seeded(5);
    let base = synthetic_observation(&mut rng, 4, 7);
    let ctx: Vec<Observation> = [0.15f32, -0.15]
        .iter()
        .map(|x| {
            let mut o = base.clone();
            o.objects[8] = *x;
            o
        })
        .collect();
    let set = ActionSet::new(ActionSetKind::Paper);
    let reward = |c: usize, a: usize| {
        let s = set.decode(a).unwrap().steps.map(f32::from);
        let d = if c == 0 { 1.0 } else { -1.0 };
        -((s[0] - d).powi(2)
            + s[1].powi(2)
            + s[2].powi(2)
            + 0.5 * (s[3].powi(2) + s[4].powi(2) + s[5].powi(2)))
            / 4.0
    };
    let mut net = NetConfig::new(ModelKind::Pose, ActionSetKind::Paper);
    net.dropout = 0.0;
    let mut cfg = DqnConfig::default();
    cfg.adam.lr = 3e-3;
    let mut dqn = cpu_dqn(net, cfg);
    for _ in 0..400 {
        let picks: Vec<(usize, usize)> = (0..64)
            .map(|_| (rng.gen_range(0..2), rng.gen_range(0..729)))
            .collect();
        let ts: Vec<TransitionRef> = picks
            .iter()
            .map(|(c, a)| TransitionRef {
                obs: &ctx[*c],
                action: *a,
                reward: reward(*c, *a),
                next_obs: None,
                weight: 1.0,
            })
            .collect();
        dqn.update(&Batch::new(&ts, 7, 729, Device::Cpu).unwrap())
            .unwrap();
    }
    for (c, d) in [(0usize, 1i8), (1, -1)] {
        let q = dqn.online.q_values_one(&ctx[c]).unwrap();
        let best = qnet::policy::greedy_order(&q)[0];
        let want = set.index_of([d, 0, 0, 0, 0, 0], false).unwrap();
        assert_eq!(
            set.decode(best).unwrap().steps,
            set.decode(want).unwrap().steps,
            "context {c}: Q* {} vs Q(best) {}",
            q[want],
            q[best]
        );
    }
}

#[test]
fn checkpoints_round_trip_bit_for_bit_and_continue_identically() {
    let mut rng = seeded(7);
    let net = NetConfig::new(ModelKind::Pose, ActionSetKind::Reference);
    let mut dqn = cpu_dqn(net, DqnConfig::default());
    let dir = tempfile::tempdir().unwrap();
    let (obs, next, ar) = transitions(&mut rng, 8, 972);
    let b = batch(&obs, &next, &ar, &dqn);
    for _ in 0..3 {
        dqn.update(&b).unwrap();
    }
    let path = checkpoint::save(dir.path(), &dqn, 2).unwrap();
    assert!(path.ends_with("ckpt-0000000003"));
    let mut back = checkpoint::load(&path, Device::Cpu).unwrap();
    assert_eq!(back.iteration, 3);
    assert_eq!(back.adam.step, 3);
    assert_eq!(blob::encode(&back.online, 0), blob::encode(&dqn.online, 0));
    assert_eq!(blob::encode(&back.target, 0), blob::encode(&dqn.target, 0));
    for (a, b) in dqn
        .adam
        .m
        .iter()
        .chain(&dqn.adam.v)
        .zip(back.adam.m.iter().chain(&back.adam.v))
    {
        assert!(a.equal(b));
    }
    // The same next update (same dropout draws) from both.
    tch::manual_seed(11);
    let l1 = dqn.update(&b).unwrap().loss;
    tch::manual_seed(11);
    let l2 = back.update(&b).unwrap().loss;
    assert_eq!(l1.to_bits(), l2.to_bits());
    assert_eq!(blob::encode(&back.online, 0), blob::encode(&dqn.online, 0));

    // Keep-N pruning, and incomplete checkpoints are never picked.
    for _ in 0..2 {
        dqn.update(&b).unwrap();
        checkpoint::save(dir.path(), &dqn, 2).unwrap();
    }
    let its: Vec<u64> = checkpoint::list(dir.path())
        .unwrap()
        .iter()
        .map(|(i, _)| *i)
        .collect();
    assert_eq!(its, vec![5, 6]);
    std::fs::create_dir(dir.path().join("ckpt-0000000099")).unwrap();
    assert!(checkpoint::latest(dir.path())
        .unwrap()
        .unwrap()
        .ends_with("ckpt-0000000006"));
    let e = checkpoint::load(&dir.path().join("ckpt-0000000099"), Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    testkit::assert_contains(&e, &["DONE"]);
}

#[test]
fn a_nan_loss_stops_with_a_clear_error_and_keeps_the_last_good_checkpoint() {
    let mut rng = seeded(9);
    let dir = tempfile::tempdir().unwrap();
    let mut dqn = cpu_dqn(
        NetConfig::new(ModelKind::Pose, ActionSetKind::Paper),
        DqnConfig::default(),
    );
    let (obs, next, mut ar) = transitions(&mut rng, 8, 729);
    dqn.update(&batch(&obs, &next, &ar, &dqn)).unwrap();
    let good = checkpoint::save(dir.path(), &dqn, 3).unwrap();
    let before = blob::encode(&dqn.online, 0);
    ar[3].1 = f32::NAN;
    let err = dqn.update(&batch(&obs, &next, &ar, &dqn)).unwrap_err();
    assert!(
        matches!(err, LearnerError::NonFiniteLoss { iteration: 1, .. }),
        "{err}"
    );
    assert!(err.to_string().contains("non-finite loss"), "{err}");
    assert_eq!(
        blob::encode(&dqn.online, 0),
        before,
        "a refused update changes nothing"
    );
    assert_eq!(dqn.iteration, 1);
    assert_eq!(checkpoint::latest(dir.path()).unwrap().unwrap(), good);
    assert_eq!(checkpoint::load(&good, Device::Cpu).unwrap().iteration, 1);
}

#[test]
fn hard_target_copies_every_k_updates() {
    let mut rng = seeded(13);
    let cfg = DqnConfig {
        target: TargetUpdate::Hard { every: 3 },
        ..DqnConfig::default()
    };
    let mut dqn = cpu_dqn(NetConfig::new(ModelKind::Conv, ActionSetKind::Paper), cfg);
    let (obs, next, ar) = transitions(&mut rng, 8, 729);
    let b = batch(&obs, &next, &ar, &dqn);
    for i in 1..=3 {
        dqn.update(&b).unwrap();
        let same = blob::encode(&dqn.online, 0) == blob::encode(&dqn.target, 0);
        assert_eq!(same, i == 3, "after update {i}");
    }
    // Bad inputs are refused with the reason.
    let t = [TransitionRef {
        obs: &obs[0],
        action: 729,
        reward: 0.0,
        next_obs: None,
        weight: 1.0,
    }];
    let e = Batch::new(&t, 7, 729, Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    testkit::assert_contains(&e, &["action 729"]);
    let bad = DqnConfig {
        gamma: 1.5,
        ..DqnConfig::default()
    };
    assert!(Dqn::new(
        NetConfig::new(ModelKind::Conv, ActionSetKind::Paper),
        bad,
        Device::Cpu
    )
    .is_err());
}

/// `learner.seed` fixes a fresh run's initial network; another seed gives
/// another one.
#[test]
fn the_learner_seed_fixes_the_initial_network() {
    let params = |seed| {
        let cfg = learner::worker::LearnerConfig {
            model: ModelKind::FusionLite,
            seed,
            ..Default::default()
        };
        let d = learner::worker::fresh(&cfg, Device::Cpu).unwrap();
        d.online
            .named_parameters()
            .into_iter()
            .map(|(n, t)| (n, Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()))
            .collect::<Vec<_>>()
    };
    assert_eq!(params(7), params(7));
    assert_ne!(params(7), params(8));
}

/// The target max is fp32 unless asked; asking for bf16 works only where
/// the CPU has AMX-BF16 (and is refused, naming the field, elsewhere); with
/// it the agreement with fp32 is measured, and fp32 comes back on request.
#[test]
fn the_target_precision_is_fp32_unless_bf16_is_asked_and_possible() {
    use learner::dqn::TargetPrecision;
    let mut rng = seeded(5);
    let net = NetConfig::new(ModelKind::Fusion, ActionSetKind::Paper);
    let mut dqn = cpu_dqn(net, DqnConfig::default());
    assert_eq!(dqn.target_precision(), TargetPrecision::Fp32);
    let (obs, next, ar) = transitions(&mut rng, 8, dqn.online.num_actions());
    let b = batch(&obs, &next, &ar, &dqn);
    assert!(
        dqn.target_agreement(&b).is_none(),
        "nothing to compare in fp32"
    );
    let fp32 = dqn.targets(&b);
    match dqn.set_target_precision(TargetPrecision::Bf16) {
        Ok(()) => {
            assert!(qnet::fused::Isa::amx_bf16().is_some());
            assert_eq!(dqn.target_precision(), TargetPrecision::Bf16);
            let a = dqn.target_agreement(&b).expect("bf16 is on");
            assert!(
                (0.0..=1.0).contains(&a.greedy) && a.max_abs_error < 0.05,
                "{a:?}"
            );
            // The targets come from the fp32 rescoring of the best bf16
            // candidates; the Q-values of the scan itself are bf16's.
            let d = (dqn.targets(&b) - &fp32).abs().max().double_value(&[]);
            assert!(d < 0.05, "bf16 targets differ by {d}");
            let next = b.next_obs.as_ref().unwrap();
            let scan = dqn.target.q_values(next);
            let exact = dqn.online.q_values(next);
            let ds = (scan - exact).abs().max().double_value(&[]);
            assert!(ds > 0.0 && ds < 0.05, "bf16 Q-values differ by {ds}");
            // The agreement check leaves bf16 on.
            assert_eq!(dqn.target_precision(), TargetPrecision::Bf16);
            dqn.set_target_precision(TargetPrecision::Fp32).unwrap();
            let d = (dqn.targets(&b) - &fp32).abs().max().double_value(&[]);
            assert_eq!(d, 0.0, "fp32 again");
        }
        Err(e) => {
            assert!(qnet::fused::Isa::amx_bf16().is_none());
            assert!(e.to_string().contains("target_precision"), "{e}");
            assert_eq!(dqn.target_precision(), TargetPrecision::Fp32);
        }
    }
    // The config refuses unknown names.
    let cfg = |v: &str| {
        serde_json::from_str::<learner::worker::LearnerConfig>(&format!(
            "{{\"target_precision\": \"{v}\"}}"
        ))
    };
    assert_eq!(cfg("bf16").unwrap().target_precision, TargetPrecision::Bf16);
    assert!(cfg("fp16").is_err());
}

#[test]
fn a_run_starts_from_another_runs_checkpoint_only_where_that_is_meant() {
    let mut rng = seeded(13);
    let net = NetConfig::new(ModelKind::Pose, ActionSetKind::Paper);
    let mut dqn = cpu_dqn(net, DqnConfig::default());
    let (obs, next, ar) = transitions(&mut rng, 8, 729);
    for _ in 0..2 {
        dqn.update(&batch(&obs, &next, &ar, &dqn)).unwrap();
    }
    let shipped = tempfile::tempdir().unwrap();
    let from = checkpoint::save(shipped.path(), &dqn, 1).unwrap();

    // Into an empty run: the same networks, optimizer state and iteration.
    let run = tempfile::tempdir().unwrap();
    let dir = run.path().join("checkpoints");
    assert_eq!(checkpoint::start_from(&dir, &from, net, 10, 3).unwrap(), 2);
    // A directory of checkpoints stands for its newest.
    let other = run.path().join("other");
    assert_eq!(
        checkpoint::start_from(&other, shipped.path(), net, 10, 3).unwrap(),
        2
    );
    let back = checkpoint::load(&checkpoint::latest(&dir).unwrap().unwrap(), Device::Cpu).unwrap();
    assert_eq!((back.iteration, back.adam.step), (2, 2));
    assert_eq!(blob::encode(&back.online, 0), blob::encode(&dqn.online, 0));
    assert_eq!(blob::encode(&back.target, 0), blob::encode(&dqn.target, 0));

    // Refused: a run that has checkpoints of its own, another network,
    // nothing left to train, an incomplete checkpoint; none writes anything.
    let e = checkpoint::start_from(&dir, &from, net, 10, 3).unwrap_err();
    testkit::assert_contains(&e.to_string(), &["already holds checkpoint", "resumes"]);
    let fresh = run.path().join("fresh");
    let fusion = NetConfig::new(ModelKind::Fusion, ActionSetKind::Paper);
    let e = checkpoint::start_from(&fresh, &from, fusion, 10, 3).unwrap_err();
    testkit::assert_contains(&e.to_string(), &["another network"]);
    let e = checkpoint::start_from(&fresh, &from, net, 2, 3).unwrap_err();
    testkit::assert_contains(&e.to_string(), &["iteration 2", "nothing to train"]);
    std::fs::remove_file(from.join("DONE")).unwrap();
    let e = checkpoint::start_from(&fresh, &from, net, 10, 3).unwrap_err();
    testkit::assert_contains(&e.to_string(), &["DONE"]);
    assert!(checkpoint::list(&fresh).unwrap().is_empty());
}
