use std::collections::BTreeMap;

use rand::RngCore;

use super::{Selected, Selector};

/// Oldest (smallest key) first; sampling does not remove.
#[derive(Default)]
pub struct Fifo {
    order: BTreeMap<u64, f64>,
}

impl Selector for Fifo {
    fn insert(&mut self, key: u64, priority: f64) {
        self.order.insert(key, priority);
    }

    fn remove(&mut self, key: u64) -> bool {
        self.order.remove(&key).is_some()
    }

    fn update(&mut self, key: u64, priority: f64) -> bool {
        match self.order.get_mut(&key) {
            Some(p) => {
                *p = priority;
                true
            }
            None => false,
        }
    }

    fn sample(&mut self, _rng: &mut dyn RngCore) -> Option<Selected> {
        self.order.keys().next().map(|k| Selected {
            key: *k,
            probability: 1.0,
        })
    }

    fn len(&self) -> usize {
        self.order.len()
    }

    fn priority(&self, key: u64) -> Option<f64> {
        self.order.get(&key).copied()
    }
}
