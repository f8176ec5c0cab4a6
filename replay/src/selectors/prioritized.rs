use std::collections::HashMap;

use rand::{Rng, RngCore};

use super::{Selected, Selector, SumTree};

/// Proportional prioritized selection: `P(i) = p_i^alpha / sum_j p_j^alpha`.
/// New items get the largest priority seen so far (1 at first). Free slots
/// of removed items are reused, so the tree stays as large as the table.
pub struct Prioritized {
    alpha: f64,
    tree: SumTree,
    slot_of: HashMap<u64, usize>,
    key_of: Vec<Option<u64>>,
    prio: Vec<f64>,
    free: Vec<usize>,
    max_priority: f64,
}

impl Prioritized {
    /// A selector with exponent `alpha` (0 gives uniform).
    pub fn new(alpha: f64) -> Self {
        Self {
            alpha,
            tree: SumTree::new(),
            slot_of: HashMap::new(),
            key_of: Vec::new(),
            prio: Vec::new(),
            free: Vec::new(),
            max_priority: 1.0,
        }
    }

    /// The priority given to new items.
    pub fn max_priority(&self) -> f64 {
        self.max_priority
    }

    fn weight(&self, p: f64) -> f64 {
        if p > 0.0 && p.is_finite() {
            p.powf(self.alpha)
        } else {
            0.0
        }
    }
}

impl Selector for Prioritized {
    fn insert(&mut self, key: u64, priority: f64) {
        let p = if priority.is_nan() {
            self.max_priority
        } else {
            priority.max(0.0)
        };
        if self.slot_of.contains_key(&key) {
            self.update(key, p);
            return;
        }
        let slot = self.free.pop().unwrap_or_else(|| {
            self.key_of.push(None);
            self.prio.push(0.0);
            self.key_of.len() - 1
        });
        self.slot_of.insert(key, slot);
        self.key_of[slot] = Some(key);
        self.prio[slot] = p;
        if p.is_finite() {
            self.max_priority = self.max_priority.max(p);
        }
        self.tree.set(slot, self.weight(p));
    }

    fn remove(&mut self, key: u64) -> bool {
        let Some(slot) = self.slot_of.remove(&key) else {
            return false;
        };
        self.key_of[slot] = None;
        self.prio[slot] = 0.0;
        self.tree.set(slot, 0.0);
        self.free.push(slot);
        true
    }

    fn update(&mut self, key: u64, priority: f64) -> bool {
        let Some(&slot) = self.slot_of.get(&key) else {
            return false;
        };
        let p = priority.max(0.0);
        self.prio[slot] = p;
        if p.is_finite() {
            self.max_priority = self.max_priority.max(p);
        }
        self.tree.set(slot, self.weight(p));
        true
    }

    fn sample(&mut self, mut rng: &mut dyn RngCore) -> Option<Selected> {
        let total = self.tree.total();
        if self.slot_of.is_empty() {
            return None;
        }
        if total <= 0.0 {
            // Every priority is zero: fall back to uniform over the items.
            let keys: Vec<u64> = self.key_of.iter().flatten().copied().collect();
            let k = keys[(&mut rng).gen_range(0..keys.len())];
            return Some(Selected {
                key: k,
                probability: 1.0 / keys.len() as f64,
            });
        }
        let u = (&mut rng).gen::<f64>() * total;
        let slot = self.tree.find(u)?;
        let key = self.key_of[slot]?;
        Some(Selected {
            key,
            probability: self.tree.get(slot) / total,
        })
    }

    fn len(&self) -> usize {
        self.slot_of.len()
    }

    fn priority(&self, key: u64) -> Option<f64> {
        self.slot_of.get(&key).map(|s| self.prio[*s])
    }
}
