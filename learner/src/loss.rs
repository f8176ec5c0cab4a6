//! The DQN loss and targets as plain functions over tensors.

use tch::{Kind, Reduction, Tensor};

/// One-step TD targets `r + gamma * (1 - terminal) * max_a' Q_target(s', a')`.
/// `next_max` must hold the target network's max for non-terminal rows; its
/// values on terminal rows are ignored. All tensors are `B`.
pub fn td_targets(rewards: &Tensor, terminal: &Tensor, next_max: &Tensor, gamma: f64) -> Tensor {
    let cont = terminal.logical_not().to_kind(Kind::Float);
    rewards + next_max.nan_to_num(0.0, 0.0, 0.0) * cont * gamma
}

/// Importance-weighted Huber loss (delta 1, PyTorch's `smooth_l1_loss`):
/// returns the scalar loss `mean(w * huber(q - target))` and the per-sample
/// Huber values (for priorities).
pub fn weighted_huber(q: &Tensor, target: &Tensor, weights: &Tensor) -> (Tensor, Tensor) {
    let per = q.smooth_l1_loss(target, Reduction::None, 1.0);
    let loss = (&per * weights).mean(Kind::Float);
    (loss, per)
}

/// New priorities `sqrt(per-sample loss + 1e-12)` (the reference agent).
pub fn priorities(per_sample: &Tensor) -> Tensor {
    (per_sample.detach() + 1e-12).sqrt()
}

/// Importance weights from sampling probabilities with exponent `beta`,
/// normalised by their maximum: `w_i = (1 / (N p_i))^beta / max_j w_j`
/// (the constant N cancels in the normalisation).
pub fn importance_weights(probabilities: &Tensor, beta: f64) -> Tensor {
    let w = (probabilities + 1e-10).pow_tensor_scalar(-beta);
    let max = w.max();
    w / max
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: &[f32]) -> Tensor {
        Tensor::from_slice(v)
    }

    #[test]
    fn targets_use_the_next_max_only_when_not_terminal() {
        let r = t(&[1.0, -0.5, 0.0]);
        let term = Tensor::from_slice(&[false, true, false]);
        let next = t(&[2.0, f32::NAN, -1.0]);
        let y = td_targets(&r, &term, &next, 0.9);
        let y: Vec<f32> = Vec::try_from(&y).unwrap();
        assert_eq!(y, vec![1.0 + 0.9 * 2.0, -0.5, -0.9]);
    }

    #[test]
    fn huber_weights_and_priorities() {
        let q = t(&[0.0, 0.0, 0.0]);
        let y = t(&[0.5, 3.0, -2.0]);
        let w = t(&[1.0, 0.5, 0.0]);
        let (loss, per) = weighted_huber(&q, &y, &w);
        let per: Vec<f32> = Vec::try_from(&per).unwrap();
        assert_eq!(per, vec![0.125, 2.5, 1.5]);
        assert!((loss.double_value(&[]) - (0.125 + 1.25) / 3.0).abs() < 1e-6);
        let p: Vec<f32> = Vec::try_from(&priorities(&t(&per))).unwrap();
        assert!((p[1] - 2.5f32.sqrt()).abs() < 1e-6);
        // beta = 0.5 is the reference's 1 / sqrt(p), normalised.
        let iw: Vec<f32> = Vec::try_from(&importance_weights(&t(&[0.25, 0.01]), 0.5)).unwrap();
        assert!(
            (iw[1] - 1.0).abs() < 1e-5 && (iw[0] - 0.2).abs() < 1e-4,
            "{iw:?}"
        );
    }
}
