//! A replay table: episode-shaped storage, a selector, the rate limiter, and
//! blocking insert and sample with timeouts. Thread-safe (`&self` methods,
//! one mutex and a condition variable); insert and sample block the calling
//! thread, so async callers run them on a blocking pool.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::error::{ReplayError, Result, Side};
use crate::limiter::{RateLimiter, RateLimiterConfig, Waits};
use crate::packed::PackedObservation;
use crate::selectors::{Selector, SelectorConfig};

/// Table settings; the defaults are DESIGN.md's.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TableConfig {
    /// Capacity in transitions; the oldest are evicted first. It bounds the
    /// memory too, whatever the writers do: at most one stored observation
    /// per live transition plus one per episode holding live transitions
    /// (so at most `2 x capacity` observations of about 82 KB; heightmaps
    /// and object rows shared within an episode are stored once).
    pub capacity: usize,
    pub selector: SelectorConfig,
    pub limiter: RateLimiterConfig,
    /// Importance-weight exponent beta (0.5 = the reference agent's 1/sqrt(p)).
    pub beta: f64,
    /// Transitions per sample call (for the deadlock check).
    pub sample_batch: usize,
    /// Number of action indices, to reject out-of-range actions.
    pub num_actions: usize,
    /// Object classes C of the observations.
    pub num_classes: usize,
    /// Seed of the sampling random stream.
    pub seed: u64,
}

impl Default for TableConfig {
    fn default() -> Self {
        Self {
            capacity: 50_000,
            selector: SelectorConfig::default(),
            limiter: RateLimiterConfig::default(),
            beta: 0.5,
            sample_batch: 128,
            num_actions: 729,
            num_classes: 7,
            seed: 0,
        }
    }
}

impl TableConfig {
    /// Checks every field, including configurations that could deadlock.
    pub fn validate(&self) -> Result<()> {
        if self.capacity == 0 {
            return Err(ReplayError::Config("capacity must be at least 1".into()));
        }
        if self.sample_batch == 0 {
            return Err(ReplayError::Config(
                "sample_batch must be at least 1".into(),
            ));
        }
        if self.num_actions == 0 || self.num_actions > u32::MAX as usize {
            return Err(ReplayError::Config(format!(
                "num_actions {} must be at least 1 (729 for the paper's action set, 972 for the reference's)",
                self.num_actions
            )));
        }
        if !(1..=255).contains(&self.num_classes) {
            return Err(ReplayError::Config(format!(
                "num_classes {} must be in 1..=255 (7 for the SafePicking classes)",
                self.num_classes
            )));
        }
        if !(0.0..=1.0).contains(&self.beta) {
            return Err(ReplayError::Config(format!(
                "beta {} must be in [0, 1]",
                self.beta
            )));
        }
        if let SelectorConfig::Prioritized { alpha } = self.selector {
            if !(alpha >= 0.0 && alpha.is_finite()) {
                return Err(ReplayError::Config(format!("alpha {alpha} must be >= 0")));
            }
        }
        self.limiter.validate(self.sample_batch, self.capacity)
    }
}

pub use crate::step::InsertStep;

/// One sampled transition.
#[derive(Clone, Debug)]
pub struct Sampled {
    pub key: u64,
    pub probability: f64,
    /// Importance weight, normalised by the batch maximum.
    pub weight: f32,
    pub observation: Arc<PackedObservation>,
    pub action: u32,
    pub reward: f32,
    /// `None` when the transition is terminal.
    pub next_observation: Option<Arc<PackedObservation>>,
    pub policy_version: u64,
}

/// Sizes, counts, rates, waiting times and bytes.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct TableInfo {
    pub size: usize,
    pub capacity: usize,
    pub episodes: usize,
    pub inserts: u64,
    pub samples: u64,
    pub evictions: u64,
    pub ratio: f64,
    pub insert_wait_s: f64,
    pub sample_wait_s: f64,
    /// Bytes of stored observation data (heightmaps and object rows shared
    /// within an episode counted once).
    pub bytes: u64,
    pub rejected: u64,
    /// Priority updates skipped because the table never issued their key.
    pub unknown_keys: u64,
}

#[derive(Clone, Debug)]
struct Item {
    episode: u64,
    step: u32,
    action: u32,
    reward: f32,
    terminal: bool,
    policy_version: u64,
}

#[derive(Debug)]
struct Episode {
    /// Observation `first + i` of the episode at `i` (the last one is the
    /// latest next observation). Those before the oldest live item are
    /// dropped as its items are evicted, so a long or never-ending episode
    /// holds no more observations than it has live items, plus one.
    observations: VecDeque<Arc<PackedObservation>>,
    /// Step index of `observations[0]`.
    first: usize,
    live_items: usize,
    terminal: bool,
}

impl Episode {
    /// Observation `t` (must be stored).
    fn at(&self, t: usize) -> &Arc<PackedObservation> {
        &self.observations[t - self.first]
    }

    /// The step index the next stored observation will have.
    fn end(&self) -> usize {
        self.first + self.observations.len()
    }

    /// Drops the observations before step `t`; returns the bytes freed.
    fn drop_before(&mut self, t: usize) -> u64 {
        let mut freed = 0;
        while self.first < t && self.observations.len() > 1 {
            let gone = self.observations.pop_front().expect("non-empty");
            self.first += 1;
            let new_front = &self.observations[0];
            // The new front no longer shares with a predecessor: what it
            // shared is now counted as its own.
            let own_now = new_front.stored_bytes(None) - new_front.stored_bytes(Some(&gone));
            freed += gone.stored_bytes(None) - own_now;
        }
        freed
    }
}

pub(crate) struct State {
    pub(crate) cfg: TableConfig,
    episodes: HashMap<u64, Episode>,
    items: BTreeMap<u64, Item>,
    selector: Box<dyn Selector>,
    pub(crate) limiter: RateLimiter,
    rng: ChaCha8Rng,
    next_key: u64,
    evictions: u64,
    bytes: u64,
    rejected: u64,
    unknown_keys: u64,
    closed: bool,
}

/// The replay table.
pub struct Table {
    /// A copy of the configuration, for checks outside the lock.
    cfg: TableConfig,
    state: Mutex<State>,
    waits: Waits,
}

impl Table {
    /// An empty table; fails on a configuration that cannot work.
    pub fn new(cfg: TableConfig) -> Result<Self> {
        cfg.validate()?;
        Ok(Self {
            cfg,
            state: Mutex::new(State {
                selector: cfg.selector.build(),
                limiter: RateLimiter::new(cfg.limiter),
                rng: ChaCha8Rng::seed_from_u64(cfg.seed),
                cfg,
                episodes: HashMap::new(),
                items: BTreeMap::new(),
                next_key: 0,
                evictions: 0,
                bytes: 0,
                rejected: 0,
                unknown_keys: 0,
                closed: false,
            }),
            waits: Waits::default(),
        })
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock cannot leave the state half-updated
        // in a way that matters more than losing the table; keep serving.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Drops every item and episode and zeroes the counters (same
    /// configuration); waiters re-check the limiter. Later keys come from
    /// the next key incarnation.
    pub fn reset(&self) {
        self.reset_into(0);
    }

    /// [`Table::reset`] into key incarnation `incarnation` when that is past
    /// the next one (for a service that records its incarnations, see
    /// [`crate::checkpoint::reset`]).
    pub fn reset_into(&self, incarnation: u64) {
        let mut st = self.lock();
        let cfg = st.cfg;
        st.episodes.clear();
        st.items.clear();
        st.selector = cfg.selector.build();
        st.limiter = RateLimiter::new(cfg.limiter);
        st.rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        // Keys of the wiped items may still be in flight: never issue them again.
        st.next_key = next_incarnation(st.next_key).max(incarnation << KEY_INCARNATION_SHIFT);
        st.evictions = 0;
        st.bytes = 0;
        st.rejected = 0;
        drop(st);
        self.waits.notify();
    }

    /// Counts a request refused before it reached the table (for metrics).
    pub fn count_rejected(&self) {
        self.lock().rejected += 1;
    }

    /// Wakes every waiter and makes later calls fail with `Closed`.
    pub fn close(&self) {
        self.lock().closed = true;
        self.waits.notify();
    }

    /// Validates and stores one step, blocking while the rate limiter says
    /// the samplers are behind (up to `timeout`). Returns the new item's key.
    /// A rejected step changes nothing.
    pub fn insert(&self, s: InsertStep, timeout: Duration) -> Result<u64> {
        if let Err(e) = check_step_values(&s, &self.cfg) {
            self.count_rejected();
            return Err(e);
        }
        let mut st = self.lock();
        if let Err(e) = st.check(&s) {
            st.rejected += 1;
            return Err(e);
        }
        let (mut st, waited) = self.waits.await_allowed(
            st,
            timeout,
            |st| st.limiter.can_insert(1),
            |st, _| {
                if st.closed {
                    return Some(ReplayError::Closed);
                }
                // The episode may have been evicted while this step waited.
                let e = st.check(&s).err()?;
                st.rejected += 1;
                Some(e)
            },
            |st, waited| st.limiter.timed_out(Side::Insert, waited),
        );
        st.limiter.insert_wait += waited?;
        let key = st.store(s);
        drop(st);
        self.waits.notify();
        Ok(key)
    }

    /// Stores `s` if the rate limiter allows it now, without waiting;
    /// otherwise hands `s` back so that an async caller can do the waiting
    /// [`Table::insert`] on a blocking thread. Refusals are `Ok(Err(..))`.
    pub fn try_insert(&self, s: InsertStep) -> std::result::Result<Result<u64>, Box<InsertStep>> {
        if let Err(e) = check_step_values(&s, &self.cfg) {
            self.count_rejected();
            return Ok(Err(e));
        }
        let mut st = self.lock();
        if let Err(e) = st.check(&s) {
            st.rejected += 1;
            return Ok(Err(e));
        }
        if !st.limiter.can_insert(1) {
            return Err(Box::new(s));
        }
        let key = st.store(s);
        drop(st);
        self.waits.notify();
        Ok(Ok(key))
    }

    /// Samples `n` transitions if the rate limiter allows it now; `None`
    /// when [`Table::sample`] would have to wait.
    pub fn try_sample(&self, n: usize) -> Option<Result<Vec<Sampled>>> {
        if n == 0 {
            return Some(Err(ReplayError::invalid("sample request", "batch size 0")));
        }
        let mut st = self.lock();
        if st.closed {
            return Some(Err(ReplayError::Closed));
        }
        if !st.limiter.can_sample(n as u64) || st.items.is_empty() {
            return None;
        }
        let out = st.draw(n);
        drop(st);
        self.waits.notify();
        Some(Ok(out))
    }

    /// Samples `n` transitions, blocking until the rate limiter allows it (up
    /// to `timeout`). Importance weights use the table's beta, normalised by
    /// the batch maximum.
    pub fn sample(&self, n: usize, timeout: Duration) -> Result<Vec<Sampled>> {
        self.sample_unless(n, timeout, &AtomicBool::new(false))
    }

    /// [`Table::sample`] that gives up with [`ReplayError::Cancelled`] as
    /// soon as `cancelled` is set and the table woken ([`Table::wake`]),
    /// without drawing: for callers that can go away while they wait.
    pub fn sample_unless(
        &self,
        n: usize,
        timeout: Duration,
        cancelled: &AtomicBool,
    ) -> Result<Vec<Sampled>> {
        if n == 0 {
            return Err(ReplayError::invalid("sample request", "batch size 0"));
        }
        let st = self.lock();
        if st.closed {
            return Err(ReplayError::Closed);
        }
        if let Some(max) = st.limiter.max_sample_batch() {
            if n as u64 > max {
                return Err(ReplayError::invalid(
                    "sample request",
                    format!(
                        "a batch of {n} can never be drawn: the rate limiter keeps samples within \
                         2 x error_buffer = {max} of its target, so batches are at most {max}"
                    ),
                ));
            }
        }
        let (mut st, waited) = self.waits.await_allowed(
            st,
            timeout,
            |st| st.limiter.can_sample(n as u64) && !st.items.is_empty(),
            |st, waited| {
                if st.closed {
                    return Some(ReplayError::Closed);
                }
                if cancelled.load(Ordering::Acquire) {
                    st.limiter.sample_wait += waited;
                    return Some(ReplayError::Cancelled);
                }
                None
            },
            |st, waited| st.limiter.timed_out(Side::Sample, waited),
        );
        st.limiter.sample_wait += waited?;
        let out = st.draw(n);
        drop(st);
        self.waits.notify();
        Ok(out)
    }

    /// Wakes every waiting inserter and sampler so that they look at their
    /// cancellation flags again. Never blocks for long (takes the lock).
    pub fn wake(&self) {
        drop(self.lock());
        self.waits.notify();
    }

    /// Sets new priorities. Keys that were evicted are skipped and counted in
    /// the result; keys never issued and non-finite or negative priorities
    /// are an error and nothing is changed.
    pub fn update_priorities(&self, updates: &[(u64, f64)]) -> Result<UpdateOutcome> {
        let mut st = self.lock();
        for (k, p) in updates {
            if !(p.is_finite() && *p >= 0.0) {
                st.rejected += 1;
                return Err(ReplayError::invalid(
                    "priority update",
                    format!("key {k}: priority {p} must be finite and >= 0"),
                ));
            }
        }
        let mut out = UpdateOutcome::default();
        let issued = (st.next_key >> KEY_INCARNATION_SHIFT << KEY_INCARNATION_SHIFT)..st.next_key;
        for (k, p) in updates {
            if st.selector.update(*k, *p) {
                out.updated += 1;
            } else if issued.contains(k) {
                out.evicted += 1;
            } else {
                out.unknown += 1;
            }
        }
        st.unknown_keys += out.unknown as u64;
        Ok(out)
    }

    /// Current statistics.
    pub fn info(&self) -> TableInfo {
        let st = self.lock();
        TableInfo {
            size: st.items.len(),
            capacity: st.cfg.capacity,
            episodes: st.episodes.len(),
            inserts: st.limiter.inserts,
            samples: st.limiter.samples,
            evictions: st.evictions,
            ratio: st.limiter.ratio(),
            insert_wait_s: st.limiter.insert_wait.as_secs_f64(),
            sample_wait_s: st.limiter.sample_wait.as_secs_f64(),
            bytes: st.bytes,
            rejected: st.rejected,
            unknown_keys: st.unknown_keys,
        }
    }

    /// The key incarnation new keys come from (a key's bits above
    /// [`KEY_INCARNATION_SHIFT`]).
    pub fn incarnation(&self) -> u64 {
        self.lock().next_key >> KEY_INCARNATION_SHIFT
    }

    /// Moves the issuing of keys forward to the start of `incarnation`
    /// (nothing when the table is at or past it already).
    pub fn advance_to_incarnation(&self, incarnation: u64) {
        let mut st = self.lock();
        if incarnation > st.next_key >> KEY_INCARNATION_SHIFT {
            st.next_key = incarnation << KEY_INCARNATION_SHIFT;
        }
    }

    /// The priority of an item, if stored.
    pub fn priority(&self, key: u64) -> Option<f64> {
        self.lock().selector.priority(key)
    }

    /// Keys of the stored items, oldest first.
    pub fn keys(&self) -> Vec<u64> {
        self.lock().items.keys().copied().collect()
    }
}

/// Version 2: each episode records the step of its first stored observation.
const SNAPSHOT_MAGIC: [u8; 8] = *b"SPRPLY\x00\x02";
/// Version 1 (read for old checkpoints): every episode starts at step 0.
const SNAPSHOT_MAGIC_V1: [u8; 8] = *b"SPRPLY\x00\x01";

impl Table {
    /// Serialises the whole table (data, priorities, limiter counters, the
    /// sampling stream's position) consistently under the lock. The format
    /// is private to this crate's checkpoints; see [`crate::checkpoint`].
    pub fn snapshot(&self) -> Vec<u8> {
        let st = self.lock();
        let mut b = Vec::new();
        b.extend_from_slice(&SNAPSHOT_MAGIC);
        for v in [
            st.next_key,
            st.limiter.inserts,
            st.limiter.samples,
            st.evictions,
            st.rejected,
        ] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        for d in [st.limiter.insert_wait, st.limiter.sample_wait] {
            b.extend_from_slice(&d.as_secs_f64().to_le_bytes());
        }
        b.extend_from_slice(&st.rng.get_word_pos().to_le_bytes());
        let mut ids: Vec<&u64> = st.episodes.keys().collect();
        ids.sort();
        b.extend_from_slice(&(ids.len() as u32).to_le_bytes());
        for id in ids {
            let ep = &st.episodes[id];
            b.extend_from_slice(&id.to_le_bytes());
            b.push(u8::from(ep.terminal));
            b.extend_from_slice(&(ep.observations.len() as u32).to_le_bytes());
            b.extend_from_slice(&(ep.first as u32).to_le_bytes());
            let mut prev: Option<&PackedObservation> = None;
            for o in &ep.observations {
                crate::codec::encode_into(&mut b, o, prev);
                prev = Some(o);
            }
        }
        b.extend_from_slice(&(st.items.len() as u32).to_le_bytes());
        for (k, it) in &st.items {
            b.extend_from_slice(&k.to_le_bytes());
            b.extend_from_slice(&it.episode.to_le_bytes());
            b.extend_from_slice(&it.step.to_le_bytes());
            b.extend_from_slice(&it.action.to_le_bytes());
            b.extend_from_slice(&it.reward.to_le_bytes());
            b.push(u8::from(it.terminal));
            b.extend_from_slice(&it.policy_version.to_le_bytes());
            b.extend_from_slice(&st.selector.priority(*k).unwrap_or(f64::NAN).to_le_bytes());
        }
        let crc = crc32fast::hash(&b);
        b.extend_from_slice(&crc.to_le_bytes());
        b
    }

    /// Rebuilds a table from [`Table::snapshot`] bytes with configuration
    /// `cfg` (a smaller capacity evicts the oldest items). The limiter
    /// counters continue where they were, so a restored service resumes
    /// without a catch-up burst.
    pub fn from_snapshot(cfg: TableConfig, bytes: &[u8]) -> Result<Self> {
        use crate::codec::{decode, Reader};
        let bad = |m: String| ReplayError::invalid("snapshot", m);
        if bytes.len() < 12 || (bytes[..8] != SNAPSHOT_MAGIC && bytes[..8] != SNAPSHOT_MAGIC_V1) {
            return Err(bad("not a replay snapshot (bad magic or version)".into()));
        }
        let v1 = bytes[..8] == SNAPSHOT_MAGIC_V1;
        let (body, crc) = bytes.split_at(bytes.len() - 4);
        if crc32fast::hash(body) != u32::from_le_bytes(crc.try_into().expect("4")) {
            return Err(bad("checksum mismatch (corrupt or truncated)".into()));
        }
        let table = Table::new(cfg)?;
        {
            let mut st = table.lock();
            let mut r = Reader::new(&body[8..]);
            st.next_key = r.u64()?;
            st.limiter.inserts = r.u64()?;
            st.limiter.samples = r.u64()?;
            st.evictions = r.u64()?;
            st.rejected = r.u64()?;
            st.limiter.insert_wait = Duration::from_secs_f64(r.f64()?.max(0.0));
            st.limiter.sample_wait = Duration::from_secs_f64(r.f64()?.max(0.0));
            let word = u128::from_le_bytes(r.take(16)?.try_into().expect("16"));
            st.rng.set_word_pos(word);
            let n_ep = r.u32()?;
            for _ in 0..n_ep {
                let id = r.u64()?;
                let terminal = r.u8()? == 1;
                let n_obs = r.u32()?;
                let first = if v1 { 0 } else { r.u32()? as usize };
                let mut observations: VecDeque<Arc<PackedObservation>> =
                    VecDeque::with_capacity(n_obs as usize);
                let mut bytes_ep = 0;
                for _ in 0..n_obs {
                    let prev = observations.back().map(|a| a.as_ref());
                    let o = decode(&mut r, prev)?;
                    bytes_ep += o.stored_bytes(prev);
                    observations.push_back(Arc::new(o));
                }
                st.bytes += bytes_ep;
                st.episodes.insert(
                    id,
                    Episode {
                        observations,
                        first,
                        live_items: 0,
                        terminal,
                    },
                );
            }
            let n_items = r.u32()?;
            for _ in 0..n_items {
                let key = r.u64()?;
                let item = Item {
                    episode: r.u64()?,
                    step: r.u32()?,
                    action: r.u32()?,
                    reward: r.f32()?,
                    terminal: r.u8()? == 1,
                    policy_version: r.u64()?,
                };
                let priority = r.f64()?;
                let next_key = st.next_key;
                let ep = st
                    .episodes
                    .get_mut(&item.episode)
                    .ok_or_else(|| bad(format!("item {key} refers to a missing episode")))?;
                let next_needed = item.step as usize + usize::from(!item.terminal);
                if (item.step as usize) < ep.first || next_needed >= ep.end() || key >= next_key {
                    return Err(bad(format!("item {key} is inconsistent with its episode")));
                }
                ep.live_items += 1;
                st.selector.insert(key, priority);
                st.items.insert(key, item);
            }
            if r.pos != r.bytes.len() {
                return Err(bad("trailing bytes".into()));
            }
            // The process that wrote this checkpoint may have issued keys
            // after it: this incarnation issues none of them.
            st.next_key = next_incarnation(st.next_key);
            st.episodes.retain(|_, e| e.live_items > 0);
            while st.items.len() > st.cfg.capacity {
                st.evict_oldest();
            }
        }
        Ok(table)
    }
}

/// What [`Table::update_priorities`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct UpdateOutcome {
    pub updated: usize,
    /// Keys whose items were evicted since they were sampled.
    pub evicted: usize,
    /// Keys this table never issued (issued before a restore or a reset, or
    /// never): skipped and counted ([`TableInfo::unknown_keys`]).
    pub unknown: usize,
}

/// Item keys carry the table's incarnation above this bit: a restore from a
/// checkpoint or a reset starts the next incarnation, so a key is never
/// issued twice for different items (2^40 inserts per incarnation).
pub const KEY_INCARNATION_SHIFT: u32 = 40;

/// The first key of the incarnation after the one `next_key` belongs to.
fn next_incarnation(next_key: u64) -> u64 {
    ((next_key >> KEY_INCARNATION_SHIFT) + 1) << KEY_INCARNATION_SHIFT
}

/// Checks a step on its own: finite reward, action in range, the
/// observations it must carry, and their shapes and values.
pub fn check_step_values(s: &InsertStep, cfg: &TableConfig) -> Result<()> {
    let bad = |m: String| Err(ReplayError::invalid("step", m));
    if !s.reward.is_finite() {
        return bad(format!(
            "episode {} step {}: reward {} is not finite",
            s.episode, s.step, s.reward
        ));
    }
    if s.action as usize >= cfg.num_actions {
        return bad(format!(
            "action {} out of range 0..{}",
            s.action, cfg.num_actions
        ));
    }
    match (s.terminal, &s.next_observation) {
        (false, None) => return bad("a non-terminal step needs its next observation".into()),
        (true, Some(_)) => return bad("a terminal step has no next observation".into()),
        _ => {}
    }
    match (s.step, &s.observation) {
        (0, None) => return bad("step 0 needs the first observation".into()),
        (1.., Some(_)) => return bad("only step 0 carries the first observation".into()),
        _ => {}
    }
    if let Some(o) = &s.observation {
        o.check(cfg.num_classes, "observation")?;
    }
    if let Some(o) = &s.next_observation {
        o.check(cfg.num_classes, "next_observation")?;
    }
    Ok(())
}

impl State {
    /// Order checks against the stored episodes (values were checked by
    /// [`check_step_values`] before the lock was taken).
    fn check(&self, s: &InsertStep) -> Result<()> {
        if self.closed {
            return Err(ReplayError::Closed);
        }
        let bad = |m: String| Err(ReplayError::invalid("step", m));
        match (s.step, self.episodes.get(&s.episode)) {
            (0, Some(_)) => bad(format!("episode {} already exists", s.episode)),
            (0, None) => Ok(()),
            (_, None) => bad(format!(
                "episode {} is unknown (evicted, or the table restarted): start a new episode",
                s.episode
            )),
            (k, Some(ep)) => {
                if ep.terminal {
                    return bad(format!("episode {} already ended", s.episode));
                }
                let want = ep.end() as u32 - 1;
                if k != want {
                    return bad(format!(
                        "episode {}: step {k} out of order, expected {want}",
                        s.episode
                    ));
                }
                Ok(())
            }
        }
    }

    fn store(&mut self, s: InsertStep) -> u64 {
        let ep = self.episodes.entry(s.episode).or_insert_with(|| Episode {
            observations: VecDeque::new(),
            first: 0,
            live_items: 0,
            terminal: false,
        });
        let mut added = 0u64;
        if let Some(o) = s.observation {
            added += o.stored_bytes(None);
            ep.observations.push_back(Arc::new(o));
        }
        if let Some(mut o) = s.next_observation {
            // The heightmap and the object rows are estimated once per
            // episode: identical ones are stored once.
            let prev = ep.observations.back().expect("step 0 stored first");
            o.share_with(prev);
            added += o.stored_bytes(Some(prev));
            ep.observations.push_back(Arc::new(o));
        }
        ep.live_items += 1;
        ep.terminal |= s.terminal;
        self.bytes += added;
        let key = self.next_key;
        self.next_key += 1;
        self.items.insert(
            key,
            Item {
                episode: s.episode,
                step: s.step,
                action: s.action,
                reward: s.reward,
                terminal: s.terminal,
                policy_version: s.policy_version,
            },
        );
        self.selector.insert(key, f64::NAN);
        self.limiter.inserts += 1;
        while self.items.len() > self.cfg.capacity {
            self.evict_oldest();
        }
        key
    }

    fn evict_oldest(&mut self) {
        let Some((&key, _)) = self.items.iter().next() else {
            return;
        };
        let item = self.items.remove(&key).expect("present");
        self.selector.remove(key);
        self.evictions += 1;
        if let Some(ep) = self.episodes.get_mut(&item.episode) {
            ep.live_items -= 1;
            if ep.live_items == 0 {
                let mut freed = 0;
                let mut prev: Option<&PackedObservation> = None;
                for o in &ep.observations {
                    freed += o.stored_bytes(prev);
                    prev = Some(o);
                }
                self.bytes = self.bytes.saturating_sub(freed);
                self.episodes.remove(&item.episode);
            } else {
                // Items leave oldest first, so no live item of this episode
                // needs an observation before the next step's.
                let freed = ep.drop_before(item.step as usize + 1);
                self.bytes = self.bytes.saturating_sub(freed);
            }
        }
    }

    fn draw(&mut self, n: usize) -> Vec<Sampled> {
        let size = self.items.len() as f64;
        let beta = self.cfg.beta;
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            let sel = self.selector.sample(&mut self.rng).expect("non-empty");
            let item = &self.items[&sel.key];
            let ep = &self.episodes[&item.episode];
            let t = item.step as usize;
            out.push(Sampled {
                key: sel.key,
                probability: sel.probability,
                weight: (size * sel.probability).powf(-beta) as f32,
                observation: ep.at(t).clone(),
                action: item.action,
                reward: item.reward,
                next_observation: (!item.terminal).then(|| ep.at(t + 1).clone()),
                policy_version: item.policy_version,
            });
        }
        let max = out.iter().map(|s| s.weight).fold(0.0f32, f32::max);
        if max > 0.0 && max.is_finite() {
            for s in &mut out {
                s.weight /= max;
            }
        }
        self.limiter.samples += n as u64;
        out
    }
}
