//! Selectors: which stored item a sample returns.
//!
//! * [`Uniform`]: every item equally likely.
//! * [`Prioritized`]: probability proportional to `priority^alpha` (a sum
//!   tree; new items get the current maximum priority).
//! * [`Fifo`]: the oldest item first (a queue; for tests and evaluation).
//!
//! Keys are the table's item keys. Selectors are not thread-safe on their
//! own; the table serialises access.

mod fifo;
mod prioritized;
mod sumtree;
mod uniform;

pub use fifo::Fifo;
pub use prioritized::Prioritized;
pub use sumtree::SumTree;
pub use uniform::Uniform;

use rand::RngCore;

/// One selection: the item and the probability it had of being chosen.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Selected {
    pub key: u64,
    pub probability: f64,
}

/// The role of a selector, as the table uses it.
pub trait Selector: Send {
    /// Adds an item with a priority (ignored by selectors without
    /// priorities); NaN asks for the selector's default for new items. A
    /// given priority is kept as it is, 0 included (a restored checkpoint
    /// must get back what it saved).
    fn insert(&mut self, key: u64, priority: f64);
    /// Removes an item; returns whether it was there.
    fn remove(&mut self, key: u64) -> bool;
    /// Changes an item's priority; returns whether the item exists.
    fn update(&mut self, key: u64, priority: f64) -> bool;
    /// Chooses one item, or `None` when empty.
    fn sample(&mut self, rng: &mut dyn RngCore) -> Option<Selected>;
    /// Number of items.
    fn len(&self) -> usize;
    /// Whether there are no items.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The stored priority of an item (as given, before any exponent).
    fn priority(&self, key: u64) -> Option<f64>;
}

/// Which selector a table uses (configuration).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase", tag = "kind")]
pub enum SelectorConfig {
    Uniform,
    /// Prioritized with exponent `alpha`.
    Prioritized {
        alpha: f64,
    },
    Fifo,
}

impl Default for SelectorConfig {
    /// Prioritized replay with alpha 0.6 (Schaul et al.).
    fn default() -> Self {
        SelectorConfig::Prioritized { alpha: 0.6 }
    }
}

impl SelectorConfig {
    /// A new, empty selector.
    pub fn build(&self) -> Box<dyn Selector> {
        match *self {
            SelectorConfig::Uniform => Box::new(Uniform::default()),
            SelectorConfig::Prioritized { alpha } => Box::new(Prioritized::new(alpha)),
            SelectorConfig::Fifo => Box::new(Fifo::default()),
        }
    }
}
