//! A sum tree over a growable array of non-negative weights: O(log n) update
//! and O(log n) sampling proportional to weight.

/// Sum tree; leaves are slots `0..capacity`, grown by doubling.
#[derive(Clone, Debug, Default)]
pub struct SumTree {
    /// Binary heap layout: node i has children 2i+1, 2i+2; leaves at the end.
    nodes: Vec<f64>,
    leaves: usize,
}

impl SumTree {
    /// An empty tree.
    pub fn new() -> Self {
        Self::default()
    }

    /// Slots available without growing.
    pub fn capacity(&self) -> usize {
        self.leaves
    }

    fn grow(&mut self, min_leaves: usize) {
        let mut leaves = self.leaves.max(1);
        while leaves < min_leaves {
            leaves *= 2;
        }
        if leaves == self.leaves {
            return;
        }
        let old: Vec<f64> = (0..self.leaves).map(|i| self.get(i)).collect();
        self.leaves = leaves;
        self.nodes = vec![0.0; 2 * leaves - 1];
        for (i, w) in old.into_iter().enumerate() {
            self.set(i, w);
        }
    }

    /// Sets the weight of slot `i` (growing the tree if needed).
    /// Negative or non-finite weights are stored as 0.
    pub fn set(&mut self, i: usize, w: f64) {
        if i >= self.leaves {
            self.grow(i + 1);
        }
        let w = if w.is_finite() && w > 0.0 { w } else { 0.0 };
        let mut n = self.leaves - 1 + i;
        let delta = w - self.nodes[n];
        self.nodes[n] = w;
        while n > 0 {
            n = (n - 1) / 2;
            self.nodes[n] += delta;
        }
    }

    /// The weight of slot `i`.
    pub fn get(&self, i: usize) -> f64 {
        if i >= self.leaves {
            return 0.0;
        }
        self.nodes[self.leaves - 1 + i]
    }

    /// Sum of all weights.
    pub fn total(&self) -> f64 {
        self.nodes.first().copied().unwrap_or(0.0).max(0.0)
    }

    /// The slot where the prefix sum reaches `u` (0 <= u < total).
    pub fn find(&self, mut u: f64) -> Option<usize> {
        if self.leaves == 0 || self.total() <= 0.0 {
            return None;
        }
        let mut n = 0;
        while n < self.leaves - 1 {
            let l = 2 * n + 1;
            if u < self.nodes[l] || self.nodes[l + 1] <= 0.0 {
                n = l;
            } else {
                u -= self.nodes[l];
                n = l + 1;
            }
        }
        let i = n - (self.leaves - 1);
        // Floating-point drift can land on an empty leaf; step to a non-empty one.
        if self.get(i) > 0.0 {
            return Some(i);
        }
        (0..self.leaves).rev().find(|j| self.get(*j) > 0.0)
    }
}
