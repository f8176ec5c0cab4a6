use std::collections::HashMap;

use rand::{Rng, RngCore};

use super::{Selected, Selector};

/// Uniform selection in O(1): keys in a vector, positions in a map.
#[derive(Default)]
pub struct Uniform {
    keys: Vec<u64>,
    pos: HashMap<u64, usize>,
    prio: HashMap<u64, f64>,
}

impl Selector for Uniform {
    fn insert(&mut self, key: u64, priority: f64) {
        if self.pos.contains_key(&key) {
            self.prio.insert(key, priority);
            return;
        }
        self.pos.insert(key, self.keys.len());
        self.keys.push(key);
        self.prio.insert(key, priority);
    }

    fn remove(&mut self, key: u64) -> bool {
        let Some(i) = self.pos.remove(&key) else {
            return false;
        };
        self.keys.swap_remove(i);
        if i < self.keys.len() {
            self.pos.insert(self.keys[i], i);
        }
        self.prio.remove(&key);
        true
    }

    fn update(&mut self, key: u64, priority: f64) -> bool {
        match self.prio.get_mut(&key) {
            Some(p) => {
                *p = priority;
                true
            }
            None => false,
        }
    }

    fn sample(&mut self, mut rng: &mut dyn RngCore) -> Option<Selected> {
        if self.keys.is_empty() {
            return None;
        }
        let i = (&mut rng).gen_range(0..self.keys.len());
        Some(Selected {
            key: self.keys[i],
            probability: 1.0 / self.keys.len() as f64,
        })
    }

    fn len(&self) -> usize {
        self.keys.len()
    }

    fn priority(&self, key: u64) -> Option<f64> {
        self.prio.get(&key).copied()
    }
}
