//! Integration tests of the pile environment (issue: sim).

use std::f32::consts::FRAC_PI_2;

use rapier3d::na::{Quaternion, UnitQuaternion, Vector3};
use sim::actions::ActionSetKind;
use sim::baselines::Baseline;
use sim::eval::evaluate;
use sim::objects::{ObjectSet, ObjectSetSpec};
use sim::pile::{
    generate_into, generate_pile, spawn_pile, Pile, PileCache, PileConfig, PileObject, Spawn,
};
use sim::{EnvConfig, Environment, PickingEnv, PileSource, SuctionStiffness};

fn ycb7() -> ObjectSet {
    ObjectSetSpec::Ycb7.load().unwrap()
}

fn env_in(dir: &std::path::Path, cfg: EnvConfig) -> PickingEnv {
    let cache = PileCache::new(dir, ycb7(), PileConfig::default()).unwrap();
    PickingEnv::new(PileSource::Cache(cache), cfg).unwrap()
}

#[test]
fn same_seed_same_pile_and_same_metrics_bit_for_bit() {
    let set = ycb7();
    let a = generate_pile(&set, 9001, &PileConfig::default()).unwrap();
    let b = generate_pile(&set, 9001, &PileConfig::default()).unwrap();
    assert_eq!(a.encode(), b.encode());
    assert_ne!(
        a.encode(),
        generate_pile(&set, 9002, &PileConfig::default())
            .unwrap()
            .encode()
    );

    let d1 = tempfile::tempdir().unwrap();
    let d2 = tempfile::tempdir().unwrap();
    let mut e1 = env_in(d1.path(), EnvConfig::default());
    let mut e2 = env_in(d2.path(), EnvConfig::default());
    // The first seed with a reachable grasp.
    let seed = (9000..9020)
        .find(|s| e1.reset(*s).is_ok())
        .expect("a reachable pile among the first 20");
    let o1 = e1.reset(seed).unwrap();
    let o2 = e2.reset(seed).unwrap();
    assert_eq!(o1, o2);
    let actions = [364, 365, 0, 728, 400];
    for a in actions {
        let s1 = e1.step(a).unwrap();
        let s2 = e2.step(a).unwrap();
        assert_eq!(s1.reward.to_bits(), s2.reward.to_bits());
        assert_eq!(s1.observation, s2.observation);
        assert_eq!((s1.valid, s1.done), (s2.valid, s2.done));
    }
    assert_eq!(e1.episode_info(), e2.episode_info());
}

#[test]
fn generated_piles_are_valid() {
    let set = ycb7();
    let cfg = PileConfig::default();
    for seed in [0, 1, 9500] {
        let pile = generate_pile(&set, seed, &cfg).unwrap();
        assert_eq!(pile.objects.len(), 8);
        let (mut world, handles) = spawn_pile(&set, &pile.objects, Spawn::Awake);
        let bodies: Vec<_> = handles.iter().map(|h| h.0).collect();
        for (o, b) in pile.objects.iter().zip(&bodies) {
            // Inside the bin's footprint (grown by the release margin).
            let p = o.position;
            let lim = 0.2 + cfg.release_margin;
            assert!(
                (p[0] - 0.5).abs() < lim && p[1].abs() < lim,
                "seed {seed}: {p:?} outside the bin"
            );
            assert!((0.0..=1.0).contains(&o.visibility));
            let _ = b;
        }
        world.step();
        let depth = world.max_penetration();
        assert!(depth < 0.002, "seed {seed}: penetration {depth} m");
        // At rest: half a second of simulation barely moves anything.
        let start: Vec<_> = bodies
            .iter()
            .map(|b| *world.bodies[*b].translation())
            .collect();
        for _ in 0..120 {
            world.step();
        }
        for (b, s) in bodies.iter().zip(&start) {
            let d = (world.bodies[*b].translation() - s).norm();
            assert!(d < 0.005, "seed {seed}: an object moved {d} m in 0.5 s");
        }
    }
}

/// A hand-made pile: a sugar box lying flat (target, visibility set to 0.5)
/// and a wood block lying beside it in +y with a 1 cm gap.
fn push_scene(dir: &std::path::Path) -> (PickingEnv, u64) {
    let set = ycb7();
    let cache = PileCache::new(dir, set.clone(), PileConfig::default()).unwrap();
    let flat = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), FRAC_PI_2);
    let q = |u: UnitQuaternion<f32>| {
        let q: &Quaternion<f32> = u.quaternion();
        [q.i, q.j, q.k, q.w]
    };
    let pile = Pile {
        seed: 42,
        object_set: sim::pile::pile_fingerprint(&set, &PileConfig::default()),
        physics_steps: 0,
        objects: vec![
            PileObject {
                class: 1, // sugar box, 38 mm thin side now vertical
                position: [0.5, 0.0, 0.019],
                rotation: q(flat),
                visibility: 0.5,
            },
            PileObject {
                class: 6, // wood block, 85 x 85 cross-section
                position: [0.5, 0.0445 + 0.0425 + 0.01, 0.0425],
                rotation: q(flat),
                visibility: 1.0,
            },
        ],
    };
    cache.store(&pile).unwrap();
    (
        PickingEnv::new(PileSource::Cache(cache), EnvConfig::default()).unwrap(),
        42,
    )
}

#[test]
fn reward_is_minus_the_path_length_of_a_pushed_object() {
    let dir = tempfile::tempdir().unwrap();
    let (mut env, seed) = push_scene(dir.path());
    let obs = env.reset(seed).unwrap();
    assert_eq!(obs.object_mask.iter().filter(|m| **m).count(), 2);
    let (before, target) = env.object_poses().unwrap();
    assert_eq!(target, 0);
    let push = env
        .action_set()
        .index_of([0, 1, 0, 0, 0, 0], false)
        .unwrap();
    let out = env.step(push).unwrap();
    assert!(out.valid && !out.done);
    let (after, _) = env.object_poses().unwrap();
    let moved = (after[1].translation.vector - before[1].translation.vector).norm();
    // The target moves 5 cm in +y; the block, 1 cm away, is pushed about 4 cm.
    assert!(moved > 0.02 && moved < 0.05, "block moved {moved} m");
    // Reward = -path length >= -(straight displacement) ... and a straight push
    // has a path barely longer than its displacement.
    assert!(
        out.reward <= -moved + 1e-4,
        "reward {} vs displacement {moved}",
        out.reward
    );
    assert!(
        out.reward >= -(1.1 * moved + 0.002),
        "reward {} vs displacement {moved}",
        out.reward
    );
    let info = env.episode_info().unwrap();
    assert!((info.translation + out.reward).abs() < 1e-6);
}

#[test]
fn infeasible_actions_are_reported_and_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (mut env, seed) = push_scene(dir.path());
    env.reset(seed).unwrap();
    // The grasp is on a 38 mm high box: 5 cm down puts the tool under the ground.
    let down = env
        .action_set()
        .index_of([0, 0, -1, 0, 0, 0], false)
        .unwrap();
    assert!(!env.action_valid(down).unwrap());
    let q = env.joints().unwrap();
    let out = env.step(down).unwrap();
    assert!(!out.valid && out.reward == 0.0 && !out.done);
    assert_eq!(env.joints().unwrap(), q);
    assert_eq!(env.episode_info().unwrap().invalid_actions, 1);
    assert!(env.step(env.num_actions()).is_err());
}

#[test]
fn observation_layout() {
    let dir = tempfile::tempdir().unwrap();
    let (mut env, seed) = push_scene(dir.path());
    let obs = env.reset(seed).unwrap();
    assert_eq!(obs.heightmap.len(), 2 * 128 * 128);
    assert_eq!(obs.objects.len(), 8 * 15);
    assert_eq!(obs.object_mask.len(), 8);
    assert_eq!(obs.ee_history.len(), 35);
    // The grasp point is the centre of the heightmap: the target is there.
    let centre = 64 * 128 + 64;
    assert_eq!(obs.heightmap[128 * 128 + centre], 1.0);
    assert!(
        (obs.heightmap[centre] - 0.038).abs() < 0.002,
        "{}",
        obs.heightmap[centre]
    );
    // Row 0 is the target: flag 1, class 1 (sugar box), xy relative to the grasp.
    assert_eq!(obs.objects[0], 1.0);
    assert_eq!(obs.objects[1 + 1], 1.0);
    assert!(obs.objects[8].abs() < 0.05 && obs.objects[9].abs() < 0.05);
    // Rows beyond the two objects are zero and masked.
    assert!(obs.objects[30..].iter().all(|v| *v == 0.0));
    // History: four zero rows, then the tool at the grasp (z = box top).
    assert!(obs.ee_history[..28].iter().all(|v| *v == 0.0));
    assert!(
        (obs.ee_history[30] - 0.038).abs() < 0.003,
        "{:?}",
        &obs.ee_history[28..]
    );
}

#[test]
fn reference_action_set_terminates_with_a_bonus() {
    let dir = tempfile::tempdir().unwrap();
    let cache = PileCache::new(dir.path(), ycb7(), PileConfig::default()).unwrap();
    let mut env = PickingEnv::new(
        PileSource::Cache(cache),
        EnvConfig {
            action_set: ActionSetKind::Reference,
            ..EnvConfig::default()
        },
    )
    .unwrap();
    assert_eq!(env.num_actions(), 972);
    let seed = (9000..9020).find(|s| env.reset(*s).is_ok()).unwrap();
    env.reset(seed).unwrap();
    let up_stop = env.action_set().index_of([0, 0, 1, 0, 0, 0], true).unwrap();
    let out = env.step(up_stop).unwrap();
    assert!(out.done);
    let info = env.episode_info().unwrap();
    assert_eq!(info.steps, 1);
    if info.target_out {
        assert!((out.reward - (1.0 - info.translation)).abs() < 1e-5);
    }
    assert!(
        env.step(up_stop).is_err(),
        "stepping a finished episode is an error"
    );
}

#[test]
fn heuristic_disturbs_less_than_naive_on_50_evaluation_piles() {
    let dir = tempfile::tempdir().unwrap();
    let cache = PileCache::new(dir.path(), ycb7(), PileConfig::default()).unwrap();
    let seeds: Vec<u64> = (9000..9050).collect();
    generate_into(&cache, &seeds, &|| {}).unwrap();
    let source = PileSource::Cache(cache);
    let cfg = EnvConfig::default();
    let naive = run_baseline(Baseline::Naive, &source, &cfg, &seeds);
    let heur = run_baseline(Baseline::Heuristic, &source, &cfg, &seeds);
    assert!(
        naive.episodes >= 35,
        "only {} of 50 piles gave an episode",
        naive.episodes
    );
    assert_eq!(naive.episodes, heur.episodes);
    eprintln!(
        "naive {} / {}, heuristic {} / {}",
        naive.translation, naive.velocity, heur.translation, heur.velocity
    );
    assert!(heur.translation.mean < naive.translation.mean);
}

#[test]
fn shared_ycb_mesh_set_piles() {
    let Some(dir) = sim::objects::shared_ycb_dir() else {
        eprintln!("SKIPPED: ../shared/ycb not found; mesh pile not tested");
        return;
    };
    let set = ObjectSetSpec::parse(dir.to_str().unwrap())
        .unwrap()
        .load()
        .unwrap();
    assert_eq!(set.len(), 7);
    let pile = generate_pile(&set, 3, &PileConfig::default()).unwrap();
    assert_eq!(pile.objects.len(), 8);
    // Every centre within the procedure's limit (the footprint grown by
    // release_margin: a box that leaned on a wall may slide out as the bin is
    // lowered, as in the reference), and most inside the bin's footprint.
    let cfg = PileConfig::default();
    let within = |o: &&sim::pile::PileObject, r: f32| {
        (o.position[0] - 0.5).abs() < r && o.position[1].abs() < r
    };
    let limit = cfg.bin_size / 2.0 + cfg.release_margin;
    assert!(pile.objects.iter().all(|o| within(&o, limit)));
    let inside = pile
        .objects
        .iter()
        .filter(|o| within(o, cfg.bin_size / 2.0))
        .count();
    assert!(inside >= 6, "{inside} of 8 inside the footprint");
    // A choice of classes by name.
    let spec = format!("{}:YcbCrackerBox,YcbChipsCan", dir.display());
    let two = ObjectSetSpec::parse(&spec).unwrap().load().unwrap();
    assert_eq!(
        two.classes()
            .iter()
            .map(|c| c.name.as_str())
            .collect::<Vec<_>>(),
        ["YcbCrackerBox", "YcbChipsCan"]
    );
    let e = ObjectSetSpec::parse(&format!("{}:NoSuchThing", dir.display()))
        .unwrap()
        .load()
        .unwrap_err();
    assert!(e.to_string().contains("NoSuchThing"), "{e}");
}

#[test]
fn a_scene_given_by_poses_starts_like_its_pile_seed() {
    let set = ycb7();
    let source = PileSource::Generate(set.clone(), sim::pile::PileConfig::default());
    let mut env = PickingEnv::new(source, EnvConfig::default()).unwrap();
    // The first evaluation pile with a reachable grasp.
    let (seed, by_seed) = (9000..9020)
        .find_map(|s| env.reset(s).ok().map(|o| (s, o)))
        .unwrap();
    let pile = sim::pile::generate_pile(&set, seed, &sim::pile::PileConfig::default()).unwrap();
    let target = env.episode_info().unwrap().target;
    let tool = env.tool_pose().unwrap();
    // The same objects and target, no grasp point: the same first observation.
    let by_scene = env.reset_scene(&pile.objects, target, None).unwrap();
    assert_eq!(by_scene, by_seed);
    // A grasp point near where the seed's grasp was gives the same start.
    let g = [
        tool.translation.x as f32,
        tool.translation.y as f32,
        tool.translation.z as f32,
    ];
    let near = env.reset_scene(&pile.objects, target, Some(g)).unwrap();
    assert_eq!(near.grasp_xy, by_seed.grasp_xy);
    // A target that is not one of the objects is refused.
    assert!(env
        .reset_scene(&pile.objects, pile.objects.len(), None)
        .is_err());
}

/// The first of `seeds` whose Naive motion breaks a suction limited to
/// 300 N (the earlier default), with that episode's metrics.
fn naive_breaks_suction(dir: &std::path::Path, seeds: std::ops::Range<u64>) -> Option<u64> {
    let breaking = EnvConfig {
        suction_max_force: Some(300.0),
        ..EnvConfig::default()
    };
    let mut env = env_in(dir, breaking);
    seeds.into_iter().find(|s| {
        Baseline::Naive
            .run(&mut env, *s)
            .is_ok_and(|i| i.suction_lost)
    })
}

#[test]
fn the_grasp_holds_by_default_where_a_breaking_suction_drops_the_target() {
    let dir = tempfile::tempdir().unwrap();
    let seed = naive_breaks_suction(dir.path(), 9000..9060)
        .expect("a pile among 60 where Naive breaks a 300 N suction");
    let mut env = env_in(dir.path(), EnvConfig::default());
    let info = Baseline::Naive.run(&mut env, seed).unwrap();
    assert!(!info.suction_lost, "{info:?}");
    // Held at home, high above the bin (whatever came along with it).
    let (poses, target) = env.object_poses().unwrap();
    let z = poses[target].translation.z;
    assert!(
        z > 0.45,
        "the target is at z = {z:.3} m, not in the tool: {info:?}"
    );
}

#[test]
fn with_a_breaking_suction_a_drop_ends_the_episode_with_the_penalty() {
    let dir = tempfile::tempdir().unwrap();
    // Weaker than the target's weight: it drops in the first step.
    let weak = EnvConfig {
        suction_max_force: Some(0.5),
        ..EnvConfig::default()
    };
    let mut env = env_in(dir.path(), weak.clone());
    let seed = (9000..9020).find(|s| env.reset(*s).is_ok()).unwrap();
    env.reset(seed).unwrap();
    let up = env
        .action_set()
        .index_of([0, 0, 1, 0, 0, 0], false)
        .unwrap();
    let out = env.step(up).unwrap();
    assert!(out.valid && out.done, "a drop ends the episode");
    let info = env.episode_info().unwrap();
    assert!(info.suction_lost && !info.target_out, "{info:?}");
    assert_eq!(info.steps, 1);
    assert!(
        (out.reward - (-info.translation - weak.drop_penalty)).abs() < 1e-5,
        "reward {} = -translation {} - penalty",
        out.reward,
        info.translation
    );
    assert!((info.episode_return - out.reward).abs() < 1e-6);
    assert!(env.step(up).is_err(), "the episode is over");
    // The evaluation counts it as a failed extraction.
    let s = run_baseline(
        Baseline::Heuristic,
        &PileSource::Cache(PileCache::new(dir.path(), ycb7(), PileConfig::default()).unwrap()),
        &weak,
        &[seed],
    );
    assert_eq!((s.target_out_rate, s.suction_lost_rate), (0.0, 1.0));
}

/// Evaluates `baseline` on `seeds`.
fn run_baseline(
    baseline: Baseline,
    source: &PileSource,
    cfg: &EnvConfig,
    seeds: &[u64],
) -> sim::eval::EvalSummary {
    evaluate(
        &baseline.to_string(),
        source,
        cfg,
        seeds,
        |e, s| baseline.run(e, s),
        &|| {},
    )
    .unwrap()
}

/// The default environment with pose noise of a fixed `scale` and miss
/// threshold `miss` (each range a single value).
fn with_noise(scale: f32, miss: f32) -> EnvConfig {
    EnvConfig {
        noise: Some(sim::observation::NoiseConfig {
            scale: [scale, scale],
            miss_threshold: [miss, miss],
        }),
        ..EnvConfig::default()
    }
}

#[test]
fn pose_rows_are_estimated_once_per_episode() {
    let dir = tempfile::tempdir().unwrap();
    let noisy = with_noise(1.0, 0.0);
    let mut exact = env_in(dir.path(), EnvConfig::default());
    let mut env = env_in(dir.path(), noisy);
    let seed = (9000..9020).find(|s| env.reset(*s).is_ok()).unwrap();
    let first = env.reset(seed).unwrap();
    let truth = exact.reset(seed).unwrap();
    assert_eq!(first.object_mask, truth.object_mask);
    assert_ne!(first.objects, truth.objects, "noise was drawn");
    // Noise changes the pose rows only: the same grasp, heightmap and tool.
    assert_eq!(
        (&first.heightmap, &first.ee_history, first.grasp_xy),
        (&truth.heightmap, &truth.ee_history, truth.grasp_xy)
    );
    let push = env
        .action_set()
        .index_of([1, 0, 0, 0, 0, 0], false)
        .unwrap();
    let up = env
        .action_set()
        .index_of([0, 0, 1, 0, 0, 0], false)
        .unwrap();
    let mut histories = vec![first.ee_history.clone()];
    for a in [push, up, up, up, up] {
        if !env.action_valid(a).unwrap() {
            continue;
        }
        let out = env.step(a).unwrap();
        let e = exact.step(a).unwrap();
        // Open loop: the same rows at every step, with and without noise,
        // though the objects have moved.
        assert_eq!(out.observation.objects, first.objects);
        assert_eq!(out.observation.object_mask, first.object_mask);
        assert_eq!(e.observation.objects, truth.objects);
        assert_eq!(out.observation.heightmap, first.heightmap);
        histories.push(out.observation.ee_history.clone());
        if out.done {
            break;
        }
    }
    // Only the tool history changes.
    assert!(histories.windows(2).all(|w| w[0] != w[1]));
    // The same seed draws the same noise again.
    assert_eq!(env.reset(seed).unwrap(), first);
}

#[test]
fn the_target_row_can_be_missed_under_noise() {
    let dir = tempfile::tempdir().unwrap();
    // Every object is below a miss threshold of 1: no row at all.
    let blind = with_noise(0.0, 1.0);
    let (mut env, seed) = push_scene(dir.path());
    let obs = env.reset(seed).unwrap();
    assert!(obs.object_mask[0] && obs.objects[0] == 1.0);
    let mut env = PickingEnv::new(
        PileSource::Cache(PileCache::new(dir.path(), ycb7(), PileConfig::default()).unwrap()),
        blind,
    )
    .unwrap();
    let obs = env.reset(seed).unwrap();
    // The target (visibility 0.5) is missed too; the wood block (1.0) is not.
    assert_eq!(obs.object_mask.iter().filter(|m| **m).count(), 1);
    assert!(obs.objects.iter().step_by(15).all(|flag| *flag == 0.0));
}

#[test]
fn heuristic_is_five_raises_then_home_and_extracts() {
    let dir = tempfile::tempdir().unwrap();
    let mut env = env_in(dir.path(), EnvConfig::default());
    let seed = (9000..9020).find(|s| env.reset(*s).is_ok()).unwrap();
    let info = Baseline::Heuristic.run(&mut env, seed).unwrap();
    assert!(
        info.done && info.target_out && !info.suction_lost,
        "{info:?}"
    );
    assert_eq!(info.steps, 0, "no policy steps: the end motion only");
    assert!((info.episode_return + info.translation).abs() < 1e-5);
}

/// Distance (m) from the tool tip to the held target's centre, in the
/// episode in progress or just finished.
fn target_offset(env: &PickingEnv) -> f64 {
    let (poses, t) = env.object_poses().expect("an episode");
    let tool = env.tool_pose().expect("an episode");
    (poses[t].translation.vector.cast::<f64>() - tool.translation.vector).norm()
}

/// The held target stays with the tool through slow motions: on pile 9006
/// Heuristic's raises were slow enough for rapier to put the target to sleep
/// (2 s below 0.4 m/s; the joint to the kinematic arm does not wake it), and
/// it stayed behind in mid-air: its centre 0.545 m from the tool tip at the
/// end, against 0.040 m at the grasp (measured with the fix taken out).
#[test]
fn the_held_target_stays_with_the_tool_through_slow_motions() {
    let dir = tempfile::tempdir().unwrap();
    let mut env = env_in(dir.path(), EnvConfig::default());
    env.reset(9006).unwrap();
    let at_grasp = target_offset(&env);
    let info = Baseline::Heuristic.run(&mut env, 9006).unwrap();
    let at_end = target_offset(&env);
    assert!(
        (at_end - at_grasp).abs() < 0.01,
        "target {at_grasp:.3} m from the tool at the grasp, {at_end:.3} m at the end: {info:?}"
    );
    assert!(info.target_out, "{info:?}");
}

/// The reference's suction softness still holds the target with the tool,
/// and carries along what rests on it. On pile 9005 an object lies on the
/// target: with the rigid suction it tips off during Heuristic's swing
/// home (the rigid joint fights the contacts and the target jitters
/// against the tool), with the contact-soft one it stays on the target and
/// comes out with it, so the target does not count as extracted
/// (EVALUATION.md, "The suction's stiffness and the objects it carries").
#[test]
fn a_contact_soft_suction_holds_the_target_and_carries_what_rests_on_it() {
    let dir = tempfile::tempdir().unwrap();
    let run = |stiffness: SuctionStiffness| {
        let mut env = env_in(
            dir.path(),
            EnvConfig {
                suction_stiffness: stiffness,
                ..EnvConfig::default()
            },
        );
        env.reset(9005).unwrap();
        let at_grasp = target_offset(&env);
        let info = Baseline::Heuristic.run(&mut env, 9005).unwrap();
        let held = (target_offset(&env) - at_grasp).abs();
        let (poses, t) = env.object_poses().unwrap();
        let highest_other = poses
            .iter()
            .enumerate()
            .filter(|(i, _)| *i != t)
            .map(|(_, p)| p.translation.z)
            .fold(f32::MIN, f32::max);
        (info, held, highest_other)
    };
    let (rigid, rigid_held, rigid_high) = run(SuctionStiffness::Rigid);
    let (soft, soft_held, soft_high) = run(SuctionStiffness::Contact);
    assert!(
        rigid_held < 0.01 && soft_held < 0.01,
        "{rigid_held} {soft_held}"
    );
    assert!(!rigid.suction_lost && !soft.suction_lost);
    assert!(
        rigid.target_out && rigid_high < 0.3,
        "{rigid:?} {rigid_high}"
    );
    assert!(!soft.target_out && soft_high > 0.5, "{soft:?} {soft_high}");
}
