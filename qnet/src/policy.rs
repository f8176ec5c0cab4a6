//! Acting: the epsilon schedule and epsilon-greedy action choice.

use rand::seq::SliceRandom;
use rand::Rng;

/// Epsilon decays linearly from `start` to `end` over `steps` learner iterations.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpsilonSchedule {
    pub start: f64,
    pub end: f64,
    pub steps: u64,
}

impl Default for EpsilonSchedule {
    /// 1.0 to 0.01 over the first 5000 iterations (DESIGN.md).
    fn default() -> Self {
        Self {
            start: 1.0,
            end: 0.01,
            steps: 5000,
        }
    }
}

impl EpsilonSchedule {
    /// Epsilon at learner iteration `iteration`.
    pub fn at(&self, iteration: u64) -> f64 {
        if self.steps == 0 {
            return self.end;
        }
        let a = (iteration as f64 / self.steps as f64).clamp(0.0, 1.0);
        a * self.end + (1.0 - a) * self.start
    }
}

/// Indices of `q` from the highest value down (NaN last; ties by index).
pub fn greedy_order(q: &[f32]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..q.len()).collect();
    idx.sort_by(|a, b| {
        let (x, y) = (q[*a], q[*b]);
        match (x.is_nan(), y.is_nan()) {
            (true, true) => a.cmp(b),
            (true, false) => std::cmp::Ordering::Greater,
            (false, true) => std::cmp::Ordering::Less,
            _ => y.total_cmp(&x).then(a.cmp(b)),
        }
    });
    idx
}

/// How an action was chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Choice {
    /// The highest-valued feasible action.
    Greedy(usize),
    /// A random feasible action (exploration).
    Random(usize),
}

impl Choice {
    /// The action index.
    pub fn action(self) -> usize {
        match self {
            Choice::Greedy(a) | Choice::Random(a) => a,
        }
    }
}

/// Epsilon-greedy over `q`, as the reference agent: with probability
/// `epsilon` the first feasible action of a random permutation, otherwise the
/// first feasible action in descending Q order. `feasible` is asked in that
/// order (it is the environment's IK check); `Ok(None)` when no action is
/// feasible. Errors from `feasible` are passed through.
pub fn select_action<R: Rng, E>(
    q: &[f32],
    epsilon: f64,
    rng: &mut R,
    mut feasible: impl FnMut(usize) -> Result<bool, E>,
) -> Result<Option<Choice>, E> {
    if rng.gen::<f64>() < epsilon {
        let mut order: Vec<usize> = (0..q.len()).collect();
        order.shuffle(rng);
        for a in order {
            if feasible(a)? {
                return Ok(Some(Choice::Random(a)));
            }
        }
        return Ok(None);
    }
    for a in greedy_order(q) {
        if feasible(a)? {
            return Ok(Some(Choice::Greedy(a)));
        }
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn schedule() {
        let s = EpsilonSchedule::default();
        assert_eq!(s.at(0), 1.0);
        assert!((s.at(2500) - 0.505).abs() < 1e-12);
        assert_eq!(s.at(5000), 0.01);
        assert_eq!(s.at(100_000), 0.01);
    }

    #[test]
    fn greedy_skips_infeasible_in_q_order() {
        let q = [0.1, 0.9, f32::NAN, 0.5, 0.7];
        assert_eq!(greedy_order(&q), vec![1, 4, 3, 0, 2]);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut asked = vec![];
        let c = select_action::<_, ()>(&q, 0.0, &mut rng, |a| {
            asked.push(a);
            Ok(a == 3)
        })
        .unwrap();
        assert_eq!(c, Some(Choice::Greedy(3)));
        assert_eq!(asked, vec![1, 4, 3]);
        let none = select_action::<_, ()>(&q, 0.0, &mut rng, |_| Ok(false)).unwrap();
        assert_eq!(none, None);
        // Epsilon 1: random, but feasible.
        for _ in 0..20 {
            let c = select_action::<_, ()>(&q, 1.0, &mut rng, |a| Ok(a % 2 == 0))
                .unwrap()
                .unwrap();
            assert!(matches!(c, Choice::Random(a) if a % 2 == 0));
        }
    }
}
