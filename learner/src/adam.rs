//! Adam, written out so that its state can be checkpointed and restored bit
//! for bit (PyTorch's update rule, no weight decay, no amsgrad).

use tch::Tensor;

/// Adam hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    /// lr 1e-3 (DESIGN.md), PyTorch's betas and epsilon.
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Adam over a fixed, ordered list of parameters.
pub struct Adam {
    pub cfg: AdamConfig,
    /// Steps taken.
    pub step: u64,
    params: Vec<Tensor>,
    /// First and second moment estimates, one per parameter.
    pub m: Vec<Tensor>,
    pub v: Vec<Tensor>,
}

impl Adam {
    /// An optimizer for `params` (shallow clones of the variables).
    pub fn new(params: Vec<Tensor>, cfg: AdamConfig) -> Self {
        let m = params.iter().map(|p| p.zeros_like()).collect();
        let v = params.iter().map(|p| p.zeros_like()).collect();
        Self {
            cfg,
            step: 0,
            params,
            m,
            v,
        }
    }

    /// Clears the gradients.
    pub fn zero_grad(&mut self) {
        for p in &self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    /// One Adam step from the current gradients:
    /// `m = b1 m + (1 - b1) g`, `v = b2 v + (1 - b2) g^2`,
    /// `p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)`.
    pub fn step(&mut self) {
        self.step += 1;
        let c = self.cfg;
        let t = self.step as i32;
        let bc1 = 1.0 - c.beta1.powi(t);
        let bc2 = 1.0 - c.beta2.powi(t);
        tch::no_grad(|| {
            for ((p, m), v) in self.params.iter_mut().zip(&mut self.m).zip(&mut self.v) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                m.copy_(&(&*m * c.beta1 + &g * (1.0 - c.beta1)));
                v.copy_(&(&*v * c.beta2 + &g * &g * (1.0 - c.beta2)));
                let denom = v.sqrt() / bc2.sqrt() + c.eps;
                let upd = &*m / denom * (c.lr / bc1);
                p.copy_(&(&*p - upd));
            }
        });
    }
}
