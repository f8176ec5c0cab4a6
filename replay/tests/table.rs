//! Replay table behaviour: selectors, eviction, rate limiting, bad input.

use std::sync::Arc;
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use replay::limiter::RateLimiterConfig;
use replay::selectors::{Prioritized, Selector, SelectorConfig, Uniform};
use replay::table::{InsertStep, Table, TableConfig};
use replay::PackedObservation;
use replay::{ReplayError, Side};

/// An observation whose heightmap is `h` everywhere and whose first object row holds `tag`.
fn obs(h: f32, tag: f32) -> PackedObservation {
    PackedObservation::pack(&testkit::observation(h, tag))
}

/// Steps of one episode of `len` steps (the last terminal); object tag = step.
fn episode(id: u64, len: u32) -> Vec<InsertStep> {
    let mut steps = InsertStep::episode(id, len, 0.0, 7, |t| obs(0.1, t as f32));
    for s in &mut steps {
        s.reward = -(s.step as f32) / 10.0;
    }
    steps
}

/// A table of the default capacity whose limiter has `samples_per_insert`,
/// `min_size_to_sample` and `error_buffer`, sampling batches of `batch`.
fn limited(
    samples_per_insert: f64,
    min_size_to_sample: u64,
    error_buffer: f64,
    batch: usize,
) -> TableConfig {
    TableConfig {
        limiter: RateLimiterConfig {
            samples_per_insert,
            min_size_to_sample,
            error_buffer,
        },
        sample_batch: batch,
        ..TableConfig::default()
    }
}

/// Flips one bit of a checkpoint's table file.
fn flip_a_bit(checkpoint: &std::path::Path) {
    let path = checkpoint.join("table.bin");
    let mut bytes = std::fs::read(&path).unwrap();
    bytes[100] ^= 1;
    std::fs::write(path, bytes).unwrap();
}

fn no_limit(capacity: usize, selector: SelectorConfig) -> TableConfig {
    TableConfig {
        capacity,
        selector,
        limiter: RateLimiterConfig {
            samples_per_insert: 1.0,
            min_size_to_sample: 1,
            error_buffer: 1e12,
        },
        ..TableConfig::default()
    }
}

const T: Duration = Duration::from_secs(5);

#[test]
fn prioritized_frequencies_follow_priorities() {
    for alpha in [1.0, 0.5] {
        let mut s = Prioritized::new(alpha);
        let prios = [1.0, 2.0, 3.0, 4.0, 0.0];
        for (k, p) in prios.iter().enumerate() {
            s.insert(k as u64 + 10, 1.0);
            s.update(k as u64 + 10, *p);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let n = 100_000;
        let mut count = [0usize; 5];
        for _ in 0..n {
            let sel = s.sample(&mut rng).unwrap();
            count[(sel.key - 10) as usize] += 1;
        }
        let w: Vec<f64> = prios
            .iter()
            .map(|p: &f64| if *p > 0.0 { p.powf(alpha) } else { 0.0 })
            .collect();
        let total: f64 = w.iter().sum();
        for k in 0..5 {
            let want = w[k] / total;
            let got = count[k] as f64 / n as f64;
            assert!(
                (got - want).abs() < 0.01,
                "alpha {alpha} key {k}: {got} vs {want}"
            );
        }
        // Removing an item removes its mass; new items get the max priority.
        s.remove(13);
        s.insert(99, f64::NAN);
        assert_eq!(s.priority(99), Some(4.0));
    }
    let mut u = Uniform::default();
    for k in 0..4 {
        u.insert(k, 1.0);
    }
    u.remove(1);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut count = [0usize; 4];
    for _ in 0..30_000 {
        count[u.sample(&mut rng).unwrap().key as usize] += 1;
    }
    assert_eq!(count[1], 0);
    for k in [0, 2, 3] {
        assert!((count[k] as f64 / 30_000.0 - 1.0 / 3.0).abs() < 0.015);
    }
}

#[test]
fn transitions_link_observations_and_weights_are_normalised() {
    let table = Table::new(no_limit(100, SelectorConfig::Prioritized { alpha: 0.6 })).unwrap();
    for s in episode(1, 4) {
        table.insert(s, T).unwrap();
    }
    table
        .update_priorities(&[(0, 0.1), (1, 1.0), (2, 2.0), (3, 5.0)])
        .unwrap();
    let batch = table.sample(64, T).unwrap();
    for s in &batch {
        let t = s.key as usize;
        assert_eq!(s.action as usize, t);
        assert_eq!(s.observation.objects[8], t as f32);
        match &s.next_observation {
            Some(n) => assert_eq!(n.objects[8], (t + 1) as f32),
            None => assert_eq!(t, 3, "only the last step is terminal"),
        }
        assert!(s.weight > 0.0 && s.weight <= 1.0);
        assert_eq!(s.policy_version, 7);
    }
    assert!(batch.iter().any(|s| (s.weight - 1.0).abs() < 1e-6));
    // One heightmap per episode: four transitions, five observations, one map.
    let info = table.info();
    assert!(
        info.bytes < 128 * 128 * 5 + 5 * 1024,
        "{} bytes",
        info.bytes
    );
}

#[test]
fn eviction_is_oldest_first_and_frees_whole_episodes() {
    let table = Table::new(no_limit(5, SelectorConfig::Uniform)).unwrap();
    for e in 0..4 {
        for s in episode(e, 2) {
            table.insert(s, T).unwrap();
        }
    }
    assert_eq!(table.keys(), vec![3, 4, 5, 6, 7]);
    let info = table.info();
    assert_eq!((info.size, info.evictions, info.episodes), (5, 3, 3));
    // Priorities for evicted keys and for never-issued keys are skipped
    // (and counted); the rest of the batch is applied.
    let out = table
        .update_priorities(&[(0, 1.0), (4, 2.0), (8, 1.0)])
        .unwrap();
    assert_eq!((out.updated, out.evicted, out.unknown), (1, 1, 1));
    assert_eq!(table.priority(4), Some(2.0));
    assert_eq!(table.info().unknown_keys, 1);
    // A bad priority still refuses the whole batch.
    let e = table
        .update_priorities(&[(5, 1.0), (6, f64::NAN)])
        .unwrap_err()
        .to_string();
    testkit::assert_contains(&e, &["finite"]);
    // Continuing an evicted episode is refused with advice.
    let mut late = episode(0, 3).remove(2);
    late.step = 2;
    let e = table.insert(late, T).unwrap_err().to_string();
    testkit::assert_contains(&e, &["unknown", "new episode"]);
}

#[test]
fn malformed_steps_are_refused_and_counted() {
    let table = Table::new(TableConfig::default()).unwrap();
    let mut s = episode(1, 3);
    let mut nan = s[0].clone();
    nan.reward = f32::NAN;
    assert!(matches!(
        table.insert(nan, T),
        Err(ReplayError::Invalid { .. })
    ));
    let mut shape = s[0].clone();
    shape.next_observation.as_mut().unwrap().ee_history.pop();
    let e = table.insert(shape, T).unwrap_err().to_string();
    testkit::assert_contains(&e, &["ee_history"]);
    let mut act = s[0].clone();
    act.action = 729;
    assert!(table
        .insert(act, T)
        .unwrap_err()
        .to_string()
        .contains("action 729"));
    table.insert(s.remove(0), T).unwrap();
    let skip = s.remove(1);
    let e = table.insert(skip, T).unwrap_err().to_string();
    testkit::assert_contains(&e, &["out of order"]);
    let e = table
        .update_priorities(&[(0, f64::NAN)])
        .unwrap_err()
        .to_string();
    testkit::assert_contains(&e, &["finite"]);
    assert_eq!(table.info().rejected, 5);
    assert_eq!(table.info().size, 1);
}

#[test]
fn the_limiter_times_out_cleanly_on_both_sides() {
    let cfg = limited(2.0, 4, 6.0, 8);
    let table = Table::new(cfg).unwrap();
    let t0 = Instant::now();
    match table.sample(8, Duration::from_millis(100)) {
        Err(ReplayError::Timeout {
            side: Side::Sample,
            reason,
            ..
        }) => assert!(reason.contains("not enough data"), "{reason}"),
        other => panic!("{other:?}"),
    }
    assert!(t0.elapsed() >= Duration::from_millis(100));
    // Inserts run ahead by at most error_buffer / spi = 3 items past the minimum.
    let mut n = 0;
    let err = loop {
        let steps = episode(n, 1);
        match table.insert(steps.into_iter().next().unwrap(), Duration::from_millis(50)) {
            Ok(_) => n += 1,
            Err(e) => break e,
        }
    };
    assert!(
        matches!(
            err,
            ReplayError::Timeout {
                side: Side::Insert,
                ..
            }
        ),
        "{err}"
    );
    assert_eq!(n, 7);
    assert!(table.info().insert_wait_s >= 0.05);
    // Closing wakes and refuses.
    table.close();
    assert!(matches!(table.sample(8, T), Err(ReplayError::Closed)));
}

#[test]
fn the_ratio_holds_under_concurrent_writers_and_a_sampler() {
    let spi = 4.0;
    let cfg = TableConfig {
        capacity: 10_000,
        ..limited(spi, 20, 40.0, 16)
    };
    let table = Arc::new(Table::new(cfg).unwrap());
    let writers: Vec<_> = (0..2u64)
        .map(|w| {
            let table = table.clone();
            std::thread::spawn(move || {
                for e in 0..40 {
                    for s in episode(w * 1000 + e, 5) {
                        table.insert(s, Duration::from_secs(10)).unwrap();
                    }
                }
            })
        })
        .collect();
    let sampler = {
        let table = table.clone();
        std::thread::spawn(move || {
            let mut worst: f64 = 0.0;
            loop {
                match table.sample(16, Duration::from_millis(300)) {
                    Ok(b) => assert_eq!(b.len(), 16),
                    Err(ReplayError::Timeout {
                        side: Side::Sample, ..
                    }) => return worst,
                    Err(e) => panic!("{e}"),
                }
                let i = table.info();
                if i.inserts >= 20 {
                    let diff = i.inserts as f64 * spi - i.samples as f64;
                    worst = worst.max((diff - spi * 20.0).abs());
                }
            }
        })
    };
    for w in writers {
        w.join().unwrap();
    }
    let worst = sampler.join().unwrap();
    let info = table.info();
    assert_eq!(info.inserts, 400);
    // Within the band (plus at most one batch in flight between checks).
    assert!(worst <= 40.0 + 16.0, "deviation {worst}");
    assert!((info.ratio - spi).abs() < 0.5, "ratio {}", info.ratio);
}

#[test]
fn checkpoints_round_trip_and_partial_ones_are_ignored() {
    use replay::checkpoint;
    let dir = tempfile::tempdir().unwrap();
    let cfg = limited(2.0, 3, 100.0, 8);
    let table = Table::new(cfg).unwrap();
    for e in 0..3 {
        for s in episode(e, 3) {
            table.insert(s, T).unwrap();
        }
    }
    let first = table.sample(8, T).unwrap();
    table
        .update_priorities(
            &first
                .iter()
                .map(|s| (s.key, 0.25 + s.key as f64))
                .collect::<Vec<_>>(),
        )
        .unwrap();
    let good = checkpoint::save(&table, dir.path(), 3).unwrap();
    let back = checkpoint::load(&good, cfg).unwrap();
    let (a, b) = (table.info(), back.info());
    assert_eq!(
        (a.size, a.inserts, a.samples, a.episodes, a.bytes),
        (b.size, b.inserts, b.samples, b.episodes, b.bytes)
    );
    for k in table.keys() {
        assert_eq!(table.priority(k), back.priority(k));
    }
    // The same next batch from both (data, priorities and the random stream restored).
    let x = table.sample(8, T).unwrap();
    let y = back.sample(8, T).unwrap();
    assert_eq!(
        x.iter().map(|s| s.key).collect::<Vec<_>>(),
        y.iter().map(|s| s.key).collect::<Vec<_>>()
    );
    for (s, t) in x.iter().zip(&y) {
        assert_eq!(*s.observation, *t.observation);
        assert_eq!(s.next_observation.as_deref(), t.next_observation.as_deref());
        assert_eq!(s.weight, t.weight);
    }
    // A newer but partial checkpoint (no DONE) is ignored.
    let partial = dir.path().join("ckpt-000000000099");
    std::fs::create_dir(&partial).unwrap();
    std::fs::write(partial.join("table.bin"), b"half").unwrap();
    let (p, restored) = checkpoint::restore_latest(dir.path(), cfg)
        .unwrap()
        .unwrap();
    assert_eq!(p, good);
    assert_eq!(restored.info().inserts, 9);
    // A newer checkpoint after a reset is numbered higher (not by inserts),
    // so it is neither pruned nor shadowed by the older data.
    table.reset();
    table.insert(episode(7, 1).remove(0), T).unwrap();
    let after_reset = checkpoint::save(&table, dir.path(), 3).unwrap();
    assert!(after_reset > good, "{after_reset:?} after {good:?}");
    let (p, restored) = checkpoint::restore_latest(dir.path(), cfg)
        .unwrap()
        .unwrap();
    assert_eq!((p, restored.info().size), (after_reset.clone(), 1));
    // Corruption is an error naming the checkpoint ...
    flip_a_bit(&after_reset);
    let e = checkpoint::load(&after_reset, cfg)
        .err()
        .unwrap()
        .to_string();
    testkit::assert_contains(&e, &["ckpt-", "checksum"]);
    // ... and a restore falls back to the newest one that loads.
    let (p, restored) = checkpoint::restore_latest(dir.path(), cfg)
        .unwrap()
        .unwrap();
    assert_eq!((p, restored.info().inserts), (good.clone(), 9));
    // When none loads, the newest one's error, not an empty table.
    flip_a_bit(&good);
    let e = checkpoint::restore_latest(dir.path(), cfg)
        .err()
        .unwrap()
        .to_string();
    let name = after_reset.file_name().unwrap().to_string_lossy();
    testkit::assert_contains(&e, &[&name]);
}

/// An open-loop observation: the heightmap and object rows of the episode,
/// the tool history of step `t`.
fn open_loop(t: u32) -> PackedObservation {
    let mut o = obs(0.1, 0.5);
    o.ee_history = vec![0.01 * t as f32; 35];
    o
}

#[test]
fn the_constant_part_of_an_episode_is_stored_once() {
    let cfg = no_limit(100, SelectorConfig::Uniform);
    let table = Table::new(cfg).unwrap();
    let steps = |id: u64| InsertStep::episode(id, 5, -0.1, 1, open_loop);
    for s in steps(0) {
        table.insert(s, T).unwrap();
    }
    let one = open_loop(0);
    let per_step = (4 * (35 + 2) + 1) as u64;
    let constant = one.stored_bytes(None) - per_step;
    // Five observations: the heightmap and rows once, the history five times.
    assert_eq!(table.info().bytes, constant + 5 * per_step);
    let batch = table.sample(16, T).unwrap();
    let first = &batch[0].observation;
    for s in &batch {
        assert!(s.observation.shares_rows(first) && s.observation.shares_heightmap(first));
        assert_eq!(*s.observation.objects, *one.objects);
        if let Some(n) = &s.next_observation {
            assert!(n.shares_rows(first));
        }
    }
    // The checkpoint writes it once and the restored table shares it again.
    let snap = table.snapshot();
    assert!(snap.len() < one.stored_bytes(None) as usize + 5 * 200 + 200);
    let back = Table::from_snapshot(cfg, &snap).unwrap();
    assert_eq!(back.info().bytes, table.info().bytes);
    let b = back.sample(16, T).unwrap();
    assert!(b
        .iter()
        .all(|s| s.observation.shares_rows(&b[0].observation)));
    // Rows that differ (closed-loop data) are kept apart.
    for s in episode(1, 3) {
        table.insert(s, T).unwrap();
    }
    let before = table.info().bytes;
    assert!(before > constant + 5 * per_step + 2 * (4 * 120 + 8));
}

/// After a crash, the service restarts from a checkpoint older than the keys
/// the learner holds: those keys must not name new items, and updating them
/// must neither fail the batch nor touch another transition.
#[test]
fn keys_are_never_reused_after_a_restore_or_a_reset() {
    let cfg = no_limit(100, SelectorConfig::Prioritized { alpha: 0.6 });
    let table = Table::new(cfg).unwrap();
    for s in episode(0, 3) {
        table.insert(s, T).unwrap();
    }
    let snap = table.snapshot();
    // Issued after the checkpoint, then the process dies.
    let mut lost = Vec::new();
    for s in episode(1, 3) {
        lost.push(table.insert(s, T).unwrap());
    }
    let back = Table::from_snapshot(cfg, &snap).unwrap();
    let mut fresh = Vec::new();
    for s in episode(2, 3) {
        fresh.push(back.insert(s, T).unwrap());
    }
    assert!(
        fresh.iter().all(|k| !lost.contains(k)),
        "{fresh:?} reuses {lost:?}"
    );
    // The learner's in-flight updates for the lost keys are skipped.
    let before: Vec<_> = fresh.iter().map(|k| back.priority(*k)).collect();
    let out = back
        .update_priorities(&lost.iter().map(|k| (*k, 9.0)).collect::<Vec<_>>())
        .unwrap();
    assert_eq!((out.updated, out.unknown), (0, 3));
    assert_eq!(
        fresh.iter().map(|k| back.priority(*k)).collect::<Vec<_>>(),
        before
    );
    // A restore of a restore moves on again, and so does a reset.
    let again = Table::from_snapshot(cfg, &back.snapshot()).unwrap();
    let k = again.insert(episode(3, 1).remove(0), T).unwrap();
    assert!(!fresh.contains(&k) && !lost.contains(&k));
    again.reset();
    let r = again.insert(episode(4, 1).remove(0), T).unwrap();
    assert!(r > k);
    assert_eq!(again.update_priorities(&[(k, 1.0)]).unwrap().unknown, 1);
}

/// A writer that never ends its episode cannot grow the table past its
/// capacity: the observations of evicted steps are freed as they go.
#[test]
fn memory_is_bounded_by_capacity_for_an_episode_that_never_ends() {
    let cfg = no_limit(20, SelectorConfig::Uniform);
    let table = Table::new(cfg).unwrap();
    // Every observation with its own heightmap: the worst case for memory.
    let o = |t: u32| obs(0.1 + 0.001 * t as f32, t as f32);
    let per_obs = o(0).stored_bytes(None);
    for t in 0..600u32 {
        table
            .insert(
                InsertStep {
                    episode: 9,
                    step: t,
                    observation: (t == 0).then(|| o(0)),
                    action: 0,
                    reward: 0.0,
                    terminal: false,
                    next_observation: Some(o(t + 1)),
                    policy_version: 0,
                },
                T,
            )
            .unwrap();
        let info = table.info();
        assert!(info.size <= 20);
        assert!(
            info.bytes <= 21 * per_obs,
            "step {t}: {} bytes held for {} items",
            info.bytes,
            info.size
        );
    }
    assert_eq!(table.info().bytes, 21 * per_obs);
    // The transitions still link the right observations ...
    let check = |t: &Table| {
        for s in t.sample(40, T).unwrap() {
            let n = s.next_observation.as_ref().unwrap();
            assert_eq!(n.objects[8], s.observation.objects[8] + 1.0);
            assert!(s.observation.objects[8] >= 580.0);
        }
    };
    check(&table);
    // ... through a checkpoint too, with the same accounting.
    let back = Table::from_snapshot(cfg, &table.snapshot()).unwrap();
    assert_eq!(back.info().bytes, table.info().bytes);
    check(&back);
    // The episode goes on after the restore.
    back.insert(
        InsertStep {
            episode: 9,
            step: 600,
            observation: None,
            action: 0,
            reward: 0.0,
            terminal: true,
            next_observation: None,
            policy_version: 0,
        },
        T,
    )
    .unwrap();
    assert_eq!(back.info().size, 20);
}

#[test]
fn a_corrupt_or_exhausted_incarnation_record_is_a_clear_error() {
    use replay::checkpoint;
    let cfg = no_limit(10, SelectorConfig::Uniform);
    let dir = tempfile::tempdir().unwrap();
    let (_, t) = checkpoint::open(dir.path(), cfg).unwrap();
    assert_eq!(t.incarnation(), 0);
    // Each open takes the next incarnation.
    let (_, t) = checkpoint::open(dir.path(), cfg).unwrap();
    assert_eq!(t.incarnation(), 1);
    let file = dir.path().join(checkpoint::INCARNATION_FILE);
    std::fs::write(&file, "twelve\n").unwrap();
    let e = checkpoint::open(dir.path(), cfg).err().unwrap().to_string();
    testkit::assert_contains(&e, &["not a key incarnation"]);
    std::fs::write(&file, format!("{}\n", checkpoint::MAX_INCARNATION)).unwrap();
    let e = checkpoint::open(dir.path(), cfg).err().unwrap().to_string();
    testkit::assert_contains(&e, &["keys would repeat"]);
}
