//! The DQN learner: online and target networks, Adam, one update per batch.

use qnet::{NetConfig, ObsBatch, QNet, Scoring};
use sim::Observation;
use tch::{Device, Kind, Tensor};

use crate::adam::{Adam, AdamConfig};
use crate::error::{LearnerError, Result};
use crate::loss::{priorities, td_targets, weighted_huber};

/// How the target network follows the online network.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase", tag = "mode")]
pub enum TargetUpdate {
    /// Polyak averaging after every update.
    Soft { tau: f64 },
    /// A full copy every `every` updates.
    Hard { every: u64 },
}

/// Arithmetic of the target network's max over all actions in a DQN update.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TargetPrecision {
    /// fp32, the same as the online network (the default).
    #[default]
    Fp32,
    /// The fused kernels with bf16 matrix products on AMX tiles
    /// ([`qnet::fused::Isa::AmxBf16`]): CPU only, on CPUs with AMX-BF16.
    Bf16,
}

/// How far the bf16 target max is from fp32 on one batch.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TargetAgreement {
    /// Share of next states whose greedy action (over every action) is the
    /// same in both: the bf16 option's action, from the fp32 rescoring of
    /// its best bf16 candidates ([`qnet::BF16_RESCORED`]).
    pub greedy: f64,
    /// The same for the bf16 Q-values alone, before the rescoring.
    pub scan_greedy: f64,
    /// Largest difference of the max over all actions.
    pub max_abs_error: f64,
    /// Share of next states whose best two fp32 Q-values are within
    /// [`TargetAgreement::NEAR_TIE`] of each other: there the greedy action
    /// is decided below bf16's precision.
    pub near_ties: f64,
}

impl TargetAgreement {
    /// The Q-value gap [`TargetAgreement::near_ties`] counts as a tie.
    pub const NEAR_TIE: f64 = 1e-3;
}

/// Learner hyper-parameters; the defaults are DESIGN.md's.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DqnConfig {
    pub gamma: f64,
    pub adam: AdamConfig,
    pub target: TargetUpdate,
    /// Motions scored per pass when the target network's max runs on
    /// libtorch's operators (a GPU, or `SAFEPICKING_SCORING=libtorch`; the
    /// CPU's fused kernels tile on their own). Small passes stay in cache:
    /// for `fusion` at batch 128 on 2 cores, 9 motions a pass took 1.1-1.3 s
    /// against 2.4 s for 81 and 4.1 s for all 729.
    pub max_chunk: usize,
}

impl Default for DqnConfig {
    fn default() -> Self {
        Self {
            gamma: 0.9,
            adam: AdamConfig::default(),
            target: TargetUpdate::Soft { tau: 0.005 },
            max_chunk: 9,
        }
    }
}

impl DqnConfig {
    /// Checks the values; the message names the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(LearnerError::Config(m));
        if !(0.0..=1.0).contains(&self.gamma) {
            return bad(format!("gamma {} must be in [0, 1]", self.gamma));
        }
        if !(self.adam.lr > 0.0 && self.adam.lr.is_finite()) {
            return bad(format!("learning rate {} must be positive", self.adam.lr));
        }
        match self.target {
            TargetUpdate::Soft { tau } if !(tau > 0.0 && tau <= 1.0) => {
                bad(format!("target tau {tau} must be in (0, 1]"))
            }
            TargetUpdate::Hard { every: 0 } => {
                bad("target hard-copy interval must be at least 1".into())
            }
            _ => Ok(()),
        }
    }
}

/// One transition as the learner sees it.
#[derive(Clone, Copy, Debug)]
pub struct TransitionRef<'a> {
    pub obs: &'a Observation,
    pub action: usize,
    pub reward: f32,
    /// `None` for a terminal transition (no bootstrap).
    pub next_obs: Option<&'a Observation>,
    /// Importance-sampling weight (1 for uniform replay).
    pub weight: f32,
}

/// A training batch on one device. Next observations are stored only for
/// the non-terminal rows (`nonterminal` lists them), since terminal
/// transitions need no target evaluation.
pub struct Batch {
    pub obs: ObsBatch,
    pub actions: Tensor,
    pub rewards: Tensor,
    pub terminal: Tensor,
    pub weights: Tensor,
    pub next_obs: Option<ObsBatch>,
    pub nonterminal: Tensor,
}

impl Batch {
    /// Stacks transitions; checks action indices against `num_actions`.
    pub fn new(
        ts: &[TransitionRef],
        num_classes: usize,
        num_actions: usize,
        device: Device,
    ) -> Result<Self> {
        if ts.is_empty() {
            return Err(LearnerError::Config("empty batch".into()));
        }
        if let Some((i, t)) = ts.iter().enumerate().find(|(_, t)| t.action >= num_actions) {
            return Err(LearnerError::Config(format!(
                "transition {i}: action {} out of range (the network has {num_actions})",
                t.action
            )));
        }
        let obs: Vec<&Observation> = ts.iter().map(|t| t.obs).collect();
        let next: Vec<&Observation> = ts.iter().filter_map(|t| t.next_obs).collect();
        let nonterminal: Vec<i64> = ts
            .iter()
            .enumerate()
            .filter(|(_, t)| t.next_obs.is_some())
            .map(|(i, _)| i as i64)
            .collect();
        let f = |v: Vec<f32>| Tensor::from_slice(&v).to_device(device);
        Ok(Self {
            obs: ObsBatch::from_observations(&obs, num_classes, device)?,
            actions: Tensor::from_slice(&ts.iter().map(|t| t.action as i64).collect::<Vec<_>>())
                .to_device(device),
            rewards: f(ts.iter().map(|t| t.reward).collect()),
            terminal: Tensor::from_slice(
                &ts.iter().map(|t| t.next_obs.is_none()).collect::<Vec<_>>(),
            )
            .to_device(device),
            weights: f(ts.iter().map(|t| t.weight).collect()),
            next_obs: if next.is_empty() {
                None
            } else {
                Some(ObsBatch::from_observations(&next, num_classes, device)?)
            },
            nonterminal: Tensor::from_slice(&nonterminal).to_device(device),
        })
    }

    /// Number of transitions.
    pub fn len(&self) -> i64 {
        self.obs.len()
    }

    /// Whether the batch is empty (never, when built by [`Batch::new`]).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// What one update did.
#[derive(Clone, Debug)]
pub struct UpdateStats {
    /// Iteration number after the update.
    pub iteration: u64,
    pub loss: f64,
    /// New priorities, one per transition (batch order).
    pub priorities: Vec<f32>,
    /// Mean predicted Q of the taken actions.
    pub q_mean: f64,
}

/// Online network, target network, optimizer and iteration counter.
pub struct Dqn {
    pub online: QNet,
    pub target: QNet,
    pub adam: Adam,
    pub cfg: DqnConfig,
    pub iteration: u64,
}

impl Dqn {
    /// A new learner; the target starts as a copy of the online network.
    /// Call `tch::manual_seed` first for a reproducible initialisation.
    pub fn new(net: NetConfig, cfg: DqnConfig, device: Device) -> Result<Self> {
        cfg.validate()?;
        let online = QNet::new(net, device);
        let mut target = QNet::new(net, device);
        target.copy_from(&online)?;
        let params = online
            .named_parameters()
            .into_iter()
            .map(|(_, t)| t)
            .collect();
        Ok(Self {
            adam: Adam::new(params, cfg.adam),
            online,
            target,
            cfg,
            iteration: 0,
        })
    }

    /// Sets the arithmetic of the target network's max. `Bf16` is a
    /// [`LearnerError::Config`] off the CPU or on a CPU without AMX-BF16
    /// (or where the kernel refuses the tile state).
    pub fn set_target_precision(&mut self, p: TargetPrecision) -> Result<()> {
        let scoring = match p {
            TargetPrecision::Fp32 => self.online.scoring(),
            TargetPrecision::Bf16 => {
                let isa =
                    qnet::fused::Isa::amx_bf16().filter(|_| self.target.device() == Device::Cpu);
                let Some(isa) = isa else {
                    return Err(LearnerError::Config(
                        "learner.target_precision = \"bf16\" needs the CPU (device = \"cpu\") \
                         and a CPU with AMX-BF16 granted by the kernel; use \"fp32\""
                            .into(),
                    ));
                };
                Scoring::Fused(isa)
            }
        };
        self.target.set_scoring(scoring);
        Ok(())
    }

    /// The arithmetic of the target network's max.
    pub fn target_precision(&self) -> TargetPrecision {
        match self.target.scoring() {
            Scoring::Fused(isa) if !isa.exact() => TargetPrecision::Bf16,
            _ => TargetPrecision::Fp32,
        }
    }

    /// With a bf16 target max: how it agrees with fp32 (the online
    /// network's scoring) on the next states of `batch`; `None` in fp32 or
    /// when every transition is terminal. Costs three passes over every
    /// action of those states (the bf16 max, the bf16 Q-values alone, and
    /// fp32); leaves bf16 on.
    pub fn target_agreement(&mut self, batch: &Batch) -> Option<TargetAgreement> {
        let next = batch.next_obs.as_ref()?;
        if self.target_precision() == TargetPrecision::Fp32 {
            return None;
        }
        let low = self.target.scoring();
        let (max_low, arg_low) = self.target.q_best(next);
        let scan = self.target.q_values(next).argmax(1, false);
        self.target.set_scoring(self.online.scoring());
        let q = self.target.q_values(next);
        self.target.set_scoring(low);
        let share = |t: Tensor| t.to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
        let arg = q.argmax(1, false);
        let same = arg_low.eq_tensor(&arg);
        let err = (max_low - q.amax([1], false)).abs().max();
        let near_ties = if q.size()[1] < 2 {
            0.0
        } else {
            let (top, _) = q.topk(2, 1, true, true);
            share((top.select(1, 0) - top.select(1, 1)).lt(TargetAgreement::NEAR_TIE))
        };
        Some(TargetAgreement {
            greedy: share(same),
            scan_greedy: share(scan.eq_tensor(&arg)),
            max_abs_error: err.double_value(&[]),
            near_ties,
        })
    }

    /// The TD targets of a batch (target network, no gradients).
    pub fn targets(&self, batch: &Batch) -> Tensor {
        tch::no_grad(|| {
            let b = batch.len();
            let mut next_max = Tensor::zeros([b], (Kind::Float, batch.rewards.device()));
            if let Some(next) = &batch.next_obs {
                let m = self.target.q_max(next, self.cfg.max_chunk);
                next_max = next_max.index_copy(0, &batch.nonterminal, &m);
            }
            td_targets(&batch.rewards, &batch.terminal, &next_max, self.cfg.gamma)
        })
    }

    /// The loss of a batch without updating (evaluation mode, no dropout).
    pub fn loss(&self, batch: &Batch) -> f64 {
        tch::no_grad(|| {
            let y = self.targets(batch);
            let q = self.online.q_taken(&batch.obs, &batch.actions, false);
            weighted_huber(&q, &y, &batch.weights).0.double_value(&[])
        })
    }

    /// One DQN update: TD targets from the target network, importance-weighted
    /// Huber loss on the online network's Q of the taken actions, one Adam
    /// step, then the target update. A non-finite loss is an error and
    /// nothing is changed.
    pub fn update(&mut self, batch: &Batch) -> Result<UpdateStats> {
        let y = self.targets(batch);
        let q = self.online.q_taken(&batch.obs, &batch.actions, true);
        let (loss, per) = weighted_huber(&q, &y, &batch.weights);
        let value = loss.double_value(&[]);
        if !value.is_finite() {
            return Err(LearnerError::NonFiniteLoss {
                iteration: self.iteration,
                loss: value,
            });
        }
        self.adam.zero_grad();
        loss.backward();
        self.adam.step();
        self.iteration += 1;
        if !self.online.all_finite() {
            return Err(LearnerError::NonFiniteParameters {
                iteration: self.iteration,
            });
        }
        match self.cfg.target {
            TargetUpdate::Soft { tau } => self.target.soft_update_from(&self.online, tau),
            TargetUpdate::Hard { every } => {
                if self.iteration.is_multiple_of(every) {
                    self.target.copy_from(&self.online)?;
                }
            }
        }
        let pr = priorities(&per).to_device(Device::Cpu);
        Ok(UpdateStats {
            iteration: self.iteration,
            loss: value,
            priorities: Vec::<f32>::try_from(&pr)?,
            q_mean: q.detach().mean(Kind::Float).double_value(&[]),
        })
    }
}
