//! A property test of the replay table: random sequences of inserts (three
//! writers, episodes that end, are abandoned or outlive their items),
//! samples, priority updates (live, evicted, never-issued and invalid keys),
//! resets, checkpoints to disk and restores, and crashes (restoring an older
//! checkpoint after more work), checked after every operation against a
//! plain model of what the table must hold: the same live keys in the same
//! order, keys never reused, samples drawn only from live items with their
//! own data, the rate limiter's rule, and the counters.

use std::collections::{BTreeMap, BTreeSet};

use proptest::prelude::*;
use replay::limiter::RateLimiterConfig;
use replay::selectors::SelectorConfig;
use replay::table::{InsertStep, Table, TableConfig, KEY_INCARNATION_SHIFT};
use replay::{PackedObservation, ReplayError};

const WRITERS: usize = 3;
const CAPACITY: usize = 12;
const BATCH: usize = 4;

fn config() -> TableConfig {
    TableConfig {
        capacity: CAPACITY,
        selector: SelectorConfig::Prioritized { alpha: 0.6 },
        // A narrow band, so that both sides are held back in the sequences.
        limiter: RateLimiterConfig {
            samples_per_insert: 2.0,
            min_size_to_sample: 3,
            error_buffer: 6.0,
        },
        sample_batch: BATCH,
        seed: 3,
        ..TableConfig::default()
    }
}

/// An observation that carries `tag` in its first object row.
fn obs(tag: u32) -> PackedObservation {
    PackedObservation::pack(&testkit::observation(0.0, tag as f32))
}

fn tag_of(o: &PackedObservation) -> u32 {
    testkit::tag_of(&o.unpack()) as u32
}

/// The observation tag of step `t` of episode `e` (exact in f32).
fn tag(e: u64, t: u32) -> u32 {
    e as u32 * 100 + t
}

#[derive(Clone, Debug)]
enum Op {
    /// Writer `w` sends its next step (a new episode when it has none).
    Insert {
        w: usize,
        terminal: bool,
        action: u32,
    },
    /// Writer `w` forgets its episode (an actor restart).
    Abandon {
        w: usize,
    },
    Sample {
        n: usize,
    },
    /// Priority updates; each pick chooses a live, a gone or a never-issued
    /// key by its index, and `bad` adds an invalid priority.
    Update {
        picks: Vec<(u8, usize, u16)>,
        bad: bool,
    },
    Reset,
    /// Keep a snapshot (a checkpoint) to crash back to later.
    Checkpoint,
    /// Checkpoint to disk and restore the newest (a clean restart).
    Restart,
    /// Restore the kept snapshot: everything after it is lost.
    Crash,
}

fn op() -> impl Strategy<Value = Op> {
    prop_oneof![
        8 => (0..WRITERS, prop::bool::weighted(0.25), 0u32..729)
            .prop_map(|(w, terminal, action)| Op::Insert { w, terminal, action }),
        1 => (0..WRITERS).prop_map(|w| Op::Abandon { w }),
        4 => (0usize..=BATCH + 1).prop_map(|n| Op::Sample { n }),
        2 => (prop::collection::vec((0u8..3, 0usize..64, 0u16..1000), 0..6), prop::bool::weighted(0.1))
            .prop_map(|(picks, bad)| Op::Update { picks, bad }),
        1 => Just(Op::Reset),
        1 => Just(Op::Checkpoint),
        1 => Just(Op::Restart),
        1 => Just(Op::Crash),
    ]
}

#[derive(Clone, Debug, PartialEq)]
struct Item {
    episode: u64,
    step: u32,
    action: u32,
    terminal: bool,
}

/// What the table must hold.
#[derive(Clone, Debug, Default)]
struct Model {
    items: BTreeMap<u64, Item>,
    /// Priorities set by updates (new items get the selector's default).
    priorities: BTreeMap<u64, f64>,
    next_key: u64,
    inserts: u64,
    samples: u64,
    evictions: u64,
    rejected: u64,
    unknown_keys: u64,
}

impl Model {
    fn incarnation(&self) -> u64 {
        self.next_key >> KEY_INCARNATION_SHIFT
    }

    fn incarnation_base(&self) -> u64 {
        self.incarnation() << KEY_INCARNATION_SHIFT
    }

    /// The step the table expects next in episode `e`, if it takes one:
    /// the episode has a live item (its latest step's item is live, as items
    /// leave oldest first) that is not terminal.
    fn next_step(&self, e: u64) -> Option<u32> {
        let last = self.items.values().rev().find(|i| i.episode == e)?;
        (!last.terminal).then_some(last.step + 1)
    }

    fn episodes(&self) -> usize {
        self.items
            .values()
            .map(|i| i.episode)
            .collect::<BTreeSet<_>>()
            .len()
    }

    fn can_insert(&self) -> bool {
        let c = config().limiter;
        let centre = c.samples_per_insert * c.min_size_to_sample as f64;
        self.inserts < c.min_size_to_sample
            || (self.inserts + 1) as f64 * c.samples_per_insert - self.samples as f64
                <= centre + c.error_buffer
    }

    fn can_sample(&self, n: usize) -> bool {
        let c = config().limiter;
        let centre = c.samples_per_insert * c.min_size_to_sample as f64;
        self.inserts >= c.min_size_to_sample
            && self.inserts as f64 * c.samples_per_insert - (self.samples + n as u64) as f64
                >= centre - c.error_buffer
            && !self.items.is_empty()
    }

    fn store(&mut self, item: Item) -> u64 {
        let key = self.next_key;
        self.next_key += 1;
        self.items.insert(key, item);
        self.inserts += 1;
        while self.items.len() > CAPACITY {
            let (k, _) = self.items.pop_first().expect("non-empty");
            self.priorities.remove(&k);
            self.evictions += 1;
        }
        key
    }
}

/// One writer's open episode: (id, next step).
type Writer = Option<(u64, u32)>;

struct Run {
    table: Table,
    model: Model,
    writers: [Writer; WRITERS],
    next_episode: u64,
    /// Every key the table ever returned, in any incarnation.
    issued: BTreeSet<u64>,
    kept: Option<(Vec<u8>, Model)>,
    /// The checkpoint directory (with its incarnation record).
    dir: tempfile::TempDir,
    /// The last incarnation recorded there.
    recorded: u64,
}

impl Run {
    fn new() -> Self {
        let dir = tempfile::tempdir().unwrap();
        let (restored, table) = replay::checkpoint::open(dir.path(), config()).unwrap();
        assert!(restored.is_none());
        Self {
            table,
            model: Model::default(),
            writers: [None; WRITERS],
            next_episode: 1,
            issued: BTreeSet::new(),
            kept: None,
            dir,
            recorded: 0,
        }
    }

    fn apply(&mut self, op: &Op) -> Result<(), TestCaseError> {
        match op {
            Op::Insert {
                w,
                terminal,
                action,
            } => self.insert(*w, *terminal, *action)?,
            Op::Abandon { w } => self.writers[*w] = None,
            Op::Sample { n } => self.sample(*n)?,
            Op::Update { picks, bad } => self.update(picks, *bad)?,
            Op::Reset => {
                replay::checkpoint::reset(self.dir.path(), &self.table).unwrap();
                let unknown = self.model.unknown_keys;
                let next = self.model.next_key;
                self.model = Model {
                    next_key: next,
                    unknown_keys: unknown,
                    ..Model::default()
                };
                self.claim(self.model.incarnation() + 1);
            }
            Op::Checkpoint => self.kept = Some((self.table.snapshot(), self.model.clone())),
            Op::Restart => {
                replay::checkpoint::save(&self.table, self.dir.path(), 2).unwrap();
                let (restored, t) = replay::checkpoint::open(self.dir.path(), config()).unwrap();
                prop_assert!(restored.is_some());
                self.table = t;
                self.restored(self.model.incarnation() + 1);
            }
            Op::Crash => {
                if let Some((bytes, model)) = self.kept.clone() {
                    // A new process restores the kept checkpoint: what came
                    // after it is gone, except in the hands of writers and
                    // learners, and in the incarnation record.
                    self.table = Table::from_snapshot(config(), &bytes).unwrap();
                    replay::checkpoint::claim_incarnation(self.dir.path(), &self.table).unwrap();
                    self.model = model;
                    self.restored(self.model.incarnation() + 1);
                }
            }
        }
        self.check()
    }

    /// After a restore into (at least) `incarnation`: the unknown-key count
    /// (not kept in checkpoints) starts again.
    fn restored(&mut self, incarnation: u64) {
        self.claim(incarnation);
        self.model.unknown_keys = 0;
    }

    /// The model's side of [`replay::checkpoint::claim_incarnation`]: the
    /// incarnation after the recorded one, at least `at_least`.
    fn claim(&mut self, at_least: u64) {
        let n = (self.recorded + 1).max(at_least);
        self.recorded = n;
        self.model.next_key = n << KEY_INCARNATION_SHIFT;
    }

    fn insert(&mut self, w: usize, terminal: bool, action: u32) -> Result<(), TestCaseError> {
        let (episode, step) = match self.writers[w] {
            Some(open) => open,
            None => {
                self.next_episode += 1;
                (self.next_episode, 0)
            }
        };
        let s = InsertStep {
            episode,
            step,
            observation: (step == 0).then(|| obs(tag(episode, 0))),
            action,
            reward: -(action as f32),
            terminal,
            next_observation: (!terminal).then(|| obs(tag(episode, step + 1))),
            policy_version: episode,
        };
        let known = step == 0 || self.model.next_step(episode) == Some(step);
        let got = self.table.try_insert(s);
        match got {
            Err(_) => {
                prop_assert!(
                    known,
                    "a step the table cannot take must be refused, not held"
                );
                prop_assert!(
                    !self.model.can_insert(),
                    "insert held back although allowed"
                );
                // The writer tries the same step again later.
                self.writers[w] = Some((episode, step));
            }
            Ok(Err(e)) => {
                prop_assert!(!known, "step {step} of episode {episode} refused: {e}");
                prop_assert!(matches!(&e, ReplayError::Invalid { .. }), "{e}");
                self.model.rejected += 1;
                self.writers[w] = None;
            }
            Ok(Ok(key)) => {
                prop_assert!(known, "a step of a gone episode was stored");
                prop_assert!(self.model.can_insert(), "insert allowed past the limiter");
                prop_assert!(self.issued.insert(key), "key {key} issued twice");
                let want = self.model.store(Item {
                    episode,
                    step,
                    action,
                    terminal,
                });
                prop_assert_eq!(key, want);
                self.writers[w] = (!terminal).then_some((episode, step + 1));
            }
        }
        Ok(())
    }

    fn sample(&mut self, n: usize) -> Result<(), TestCaseError> {
        let got = self.table.try_sample(n);
        if n == 0 {
            prop_assert!(
                matches!(got, Some(Err(ReplayError::Invalid { .. }))),
                "a batch of 0 must be refused"
            );
            return Ok(());
        }
        let Some(got) = got else {
            prop_assert!(
                !self.model.can_sample(n),
                "sample held back although allowed"
            );
            return Ok(());
        };
        prop_assert!(self.model.can_sample(n), "sample allowed past the limiter");
        let batch = got.unwrap();
        prop_assert_eq!(batch.len(), n);
        for s in &batch {
            let item = self.model.items.get(&s.key);
            prop_assert!(item.is_some(), "sampled key {} is not live", s.key);
            let item = item.unwrap();
            prop_assert_eq!(s.action, item.action);
            prop_assert_eq!(s.reward, -(item.action as f32));
            prop_assert_eq!(s.policy_version, item.episode);
            prop_assert_eq!(tag_of(&s.observation), tag(item.episode, item.step));
            match (&s.next_observation, item.terminal) {
                (None, true) => {}
                (Some(o), false) => {
                    prop_assert_eq!(tag_of(o), tag(item.episode, item.step + 1))
                }
                _ => prop_assert!(false, "next observation vs terminal of {}", s.key),
            }
            prop_assert!(s.probability > 0.0 && s.probability <= 1.0);
            prop_assert!(s.weight > 0.0 && s.weight <= 1.0);
        }
        self.model.samples += n as u64;
        Ok(())
    }

    fn update(&mut self, picks: &[(u8, usize, u16)], bad: bool) -> Result<(), TestCaseError> {
        let live: Vec<u64> = self.model.items.keys().copied().collect();
        let gone: Vec<u64> = self
            .issued
            .iter()
            .copied()
            .filter(|k| !self.model.items.contains_key(k))
            .collect();
        let mut updates = Vec::new();
        for &(kind, i, p) in picks {
            let key = match kind {
                0 if !live.is_empty() => live[i % live.len()],
                1 if !gone.is_empty() => gone[i % gone.len()],
                // Never issued: past the counter, or in an incarnation's gap.
                _ => self.model.next_key + i as u64,
            };
            updates.push((key, p as f64 / 100.0));
        }
        if bad {
            updates.push((live.first().copied().unwrap_or(0), -1.0));
        }
        let got = self.table.update_priorities(&updates);
        if bad {
            prop_assert!(
                matches!(got, Err(ReplayError::Invalid { .. })),
                "a negative priority must be refused"
            );
            self.model.rejected += 1;
            return Ok(());
        }
        let got = got.unwrap();
        let base = self.model.incarnation_base();
        let (mut updated, mut evicted, mut unknown) = (0, 0, 0);
        for (k, p) in &updates {
            if self.model.items.contains_key(k) {
                updated += 1;
                self.model.priorities.insert(*k, *p);
            } else if (base..self.model.next_key).contains(k) {
                evicted += 1;
            } else {
                unknown += 1;
            }
        }
        prop_assert_eq!(
            (got.updated, got.evicted, got.unknown),
            (updated, evicted, unknown)
        );
        self.model.unknown_keys += unknown as u64;
        Ok(())
    }

    fn check(&self) -> Result<(), TestCaseError> {
        let m = &self.model;
        let keys: Vec<u64> = m.items.keys().copied().collect();
        prop_assert_eq!(self.table.keys(), keys);
        for (k, p) in &m.priorities {
            prop_assert_eq!(self.table.priority(*k), Some(*p), "priority of {}", k);
        }
        let i = self.table.info();
        prop_assert!(i.size <= CAPACITY);
        prop_assert_eq!(i.size, m.items.len());
        prop_assert_eq!(i.episodes, m.episodes());
        prop_assert_eq!(
            (
                i.inserts,
                i.samples,
                i.evictions,
                i.rejected,
                i.unknown_keys
            ),
            (
                m.inserts,
                m.samples,
                m.evictions,
                m.rejected,
                m.unknown_keys
            )
        );
        prop_assert_eq!(i.bytes == 0, m.items.is_empty());
        Ok(())
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 300,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn the_table_holds_what_its_model_holds(ops in prop::collection::vec(op(), 1..150)) {
        let mut run = Run::new();
        for op in &ops {
            run.apply(op)?;
        }
    }
}
