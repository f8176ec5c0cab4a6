//! SafePicking Q-networks in tch (libtorch), shared by the learner, the
//! actors and the policy server.
//!
//! * [`QNet`]: one of four variants ([`ModelKind`]) scoring every action of a
//!   batch of observations in one batched pass; Q-values are laid out as the
//!   environment's action indices (`sim::actions`).
//! * [`ObsBatch`]: observations stacked into tensors.
//! * [`policy`]: the epsilon schedule and epsilon-greedy choice that skips
//!   actions the environment reports infeasible.
//! * [`blob`]: versioned, self-describing parameter blobs that actors load.
//! * [`device`]: GPU when present, CPU otherwise, from the same binary.
//! * [`fused`]: the CPU kernels that score every motion in evaluation mode
//!   (action choice, the target network's max); [`Scoring`] picks them or
//!   the libtorch path.
//!
//! Thread safety: a `QNet` is `Send` but not `Sync` (libtorch modules are
//! not); give each thread its own copy, loaded from a blob.

pub mod batch;
pub mod blob;
pub mod device;
pub mod error;
pub mod fused;
pub mod layers;
pub mod nets;
pub mod policy;

pub use batch::ObsBatch;
pub use error::{QnetError, Result};

use sim::actions::{ActionSet, ActionSetKind};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use nets::{Actions, ConvEval, ConvOnly, Encoded, Fusion, FusionLite, PoseOnly};

/// The network variants (DESIGN.md section 2, "Network").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelKind {
    /// Pose+Raw: heightmap and object poses fused per object token (reference architecture).
    Fusion,
    /// Pose+Raw with the observation encoded once and a small per-action head.
    FusionLite,
    /// Raw-only: heightmap features, history and action through an MLP.
    Conv,
    /// Pose-only: the object transformer without the image branch.
    Pose,
}

impl ModelKind {
    /// All variants.
    pub const ALL: [ModelKind; 4] = [
        ModelKind::Fusion,
        ModelKind::FusionLite,
        ModelKind::Conv,
        ModelKind::Pose,
    ];

    /// The name used in configuration and blobs.
    pub fn name(self) -> &'static str {
        match self {
            ModelKind::Fusion => "fusion",
            ModelKind::FusionLite => "fusion-lite",
            ModelKind::Conv => "conv",
            ModelKind::Pose => "pose",
        }
    }
}

impl std::fmt::Display for ModelKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for ModelKind {
    type Err = QnetError;
    fn from_str(s: &str) -> Result<Self> {
        ModelKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                QnetError::Config(format!(
                    "unknown model {s:?}: expected fusion, fusion-lite, conv or pose"
                ))
            })
    }
}

/// What a network is: variant, action set, number of object classes, dropout.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NetConfig {
    pub kind: ModelKind,
    pub action_set: ActionSetKind,
    /// Object classes C (one-hot width); 7 for the SafePicking set.
    pub num_classes: usize,
    /// Dropout of the transformer layers while training (PyTorch's default 0.1).
    pub dropout: f64,
}

impl NetConfig {
    /// A config with 7 classes and dropout 0.1.
    pub fn new(kind: ModelKind, action_set: ActionSetKind) -> Self {
        Self {
            kind,
            action_set,
            num_classes: 7,
            dropout: 0.1,
        }
    }

    /// Outputs per motion: 1 (`paper`) or 2, continue/terminate (`reference`).
    pub fn head(&self) -> i64 {
        match self.action_set {
            ActionSetKind::Paper => 1,
            ActionSetKind::Reference => 2,
        }
    }
}

/// How [`QNet::q_values`] and [`QNet::q_max`] score every motion. Training
/// passes (`q_taken`) always run in libtorch.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scoring {
    /// Batched libtorch operators (any device).
    Libtorch,
    /// The fused CPU kernels ([`fused`]) with the given instruction set, on
    /// `tch::get_num_threads()` threads. Only used on the CPU.
    Fused(fused::Isa),
}

impl Scoring {
    /// The environment variable that overrides [`Scoring::default_for`] in
    /// every process: `libtorch`, `fused` (the fastest exact kernels the
    /// CPU has), `avx2` (the AVX2/FMA kernels even where AVX-512 is there)
    /// or `portable` (the fused kernels without intrinsics). The bf16
    /// option is not among them: it is the learner's `target_precision`.
    pub const ENV: &'static str = "SAFEPICKING_SCORING";

    /// The override in `SAFEPICKING_SCORING`, if set; an unknown value, or
    /// `avx2` on a CPU without AVX2/FMA, is a [`QnetError::Config`].
    pub fn from_env() -> Result<Option<Scoring>> {
        match std::env::var(Self::ENV).ok().as_deref() {
            None | Some("") => Ok(None),
            Some("fused") => Ok(Some(Scoring::Fused(fused::Isa::detect()))),
            Some("avx2") if fused::Isa::Avx2Fma.supported() => {
                Ok(Some(Scoring::Fused(fused::Isa::Avx2Fma)))
            }
            Some("avx2") => Err(QnetError::Config(format!(
                "{}=avx2: this CPU lacks AVX2/FMA",
                Self::ENV
            ))),
            Some("portable") => Ok(Some(Scoring::Fused(fused::Isa::Portable))),
            Some("libtorch") => Ok(Some(Scoring::Libtorch)),
            Some(other) => Err(QnetError::Config(format!(
                "{}={other:?}: expected libtorch, fused, avx2 or portable",
                Self::ENV
            ))),
        }
    }

    /// The default for a device: fused kernels on the CPU (the fastest
    /// instruction set the CPU has), libtorch on a GPU, unless
    /// `SAFEPICKING_SCORING` says otherwise (an unknown value there is
    /// ignored with a warning on stderr; binaries check it at start with
    /// [`Scoring::from_env`]).
    pub fn default_for(device: Device) -> Scoring {
        let chosen = Self::from_env().unwrap_or_else(|e| {
            eprintln!("warning: {e}; using the default");
            None
        });
        match (device, chosen) {
            (Device::Cpu, Some(s)) => s,
            (Device::Cpu, None) => Scoring::Fused(fused::Isa::detect()),
            _ => Scoring::Libtorch,
        }
    }
}

/// Motions per observation that the bf16 option's max ([`QNet::q_max`],
/// [`QNet::q_best`]) rescores in fp32: those with the highest bf16
/// Q-values. One vector of the feature-major kernels (16 motions), about
/// 2 % of the fp32 work for 729 motions; the fp32 argmax was among them on
/// every measured state (BENCHMARKS.md, "bf16 rescoring, query blocks,
/// direct encoder").
pub const BF16_RESCORED: usize = 16;

/// What [`QNet::fused_scores`] returns.
#[derive(Clone, Copy)]
enum Want {
    All,
    Best,
}

enum Scored {
    /// `B x M x H`.
    All(Tensor),
    /// Per observation: the best Q-value and its action index.
    Best(Vec<(f32, i64)>),
}

/// The max and first argmax of each `row`-long row of `q`.
fn best_of(q: &[f32], row: usize) -> Vec<(f32, i64)> {
    q.chunks(row)
        .map(|r| {
            let mut best = (f32::NEG_INFINITY, 0i64);
            for (i, &v) in r.iter().enumerate() {
                if v > best.0 {
                    best = (v, i as i64);
                }
            }
            best
        })
        .collect()
}

/// The `k` motions of each observation with the highest Q-value (the best
/// head of `q`, `b x m x h`), in ascending motion order: `b x k`.
fn top_motions(q: &[f32], b: usize, m: usize, h: usize, k: usize) -> Vec<usize> {
    let mut out = Vec::with_capacity(b * k);
    let mut score = vec![0.0f32; m];
    let mut idx: Vec<usize> = Vec::with_capacity(m);
    for bi in 0..b {
        for (mi, s) in score.iter_mut().enumerate() {
            let r = &q[(bi * m + mi) * h..(bi * m + mi + 1) * h];
            *s = r.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        }
        idx.clear();
        idx.extend(0..m);
        if k < m {
            idx.select_nth_unstable_by(k - 1, |&a, &c| score[c].total_cmp(&score[a]));
        }
        let top = &mut idx[..k];
        top.sort_unstable();
        out.extend_from_slice(top);
    }
    out
}

enum Net {
    Fusion(Fusion),
    FusionLite(FusionLite),
    Conv(ConvOnly),
    Pose(PoseOnly),
}

/// A Q-network with its parameters on one device.
pub struct QNet {
    vs: VarStore,
    net: Net,
    cfg: NetConfig,
    /// `M x 6` motion features of the action set, on the device.
    motions: Tensor,
    num_q: usize,
    scoring: Scoring,
}

impl std::fmt::Debug for QNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("QNet")
            .field("cfg", &self.cfg)
            .field("device", &self.vs.device())
            .finish()
    }
}

impl QNet {
    /// A freshly initialised network (libtorch's global RNG: call
    /// `tch::manual_seed` first for a reproducible initialisation).
    pub fn new(cfg: NetConfig, device: Device) -> Self {
        let vs = VarStore::new(device);
        let p = vs.root();
        let c = cfg.num_classes as i64;
        let h = cfg.head();
        let net = match cfg.kind {
            ModelKind::Fusion => Net::Fusion(Fusion::new(&p, c, h, cfg.dropout)),
            ModelKind::FusionLite => Net::FusionLite(FusionLite::new(&p, c, h, cfg.dropout)),
            ModelKind::Conv => Net::Conv(ConvOnly::new(&p, h)),
            ModelKind::Pose => Net::Pose(PoseOnly::new(&p, c, h, cfg.dropout)),
        };
        let set = ActionSet::new(cfg.action_set);
        let m = set.num_motions() as i64;
        let motions = Tensor::from_slice(&set.motion_features())
            .view([m, 6])
            .to_device(device);
        Self {
            vs,
            net,
            cfg,
            motions,
            num_q: set.len(),
            scoring: Scoring::default_for(device),
        }
    }

    /// How every motion is scored ([`Scoring::default_for`] the device
    /// unless set).
    pub fn scoring(&self) -> Scoring {
        self.scoring
    }

    /// Chooses how every motion is scored; the fused kernels are ignored
    /// off the CPU. Panics if `Fused(isa)` is asked of a CPU without the
    /// instructions of `isa` ([`fused::Isa::supported`]).
    pub fn set_scoring(&mut self, scoring: Scoring) {
        if let Scoring::Fused(isa) = scoring {
            assert!(isa.supported(), "this CPU lacks {isa:?}");
        }
        self.scoring = scoring;
    }

    /// The action-dependent layers of `fusion` / `pose` for the fused
    /// kernels (a copy of the current parameters); `None` for the others.
    pub fn fused_token_net(&self) -> Option<fused::TokenNet> {
        match &self.net {
            Net::Fusion(n) => Some(n.fused()),
            Net::Pose(n) => Some(n.fused()),
            _ => None,
        }
    }

    /// Every motion scored by the fused kernels, or `None` where they do
    /// not apply (libtorch scoring or a GPU): `B x M x H` for [`Want::All`],
    /// each observation's best Q-value and action index for [`Want::Best`].
    /// With the bf16 option, `Best` rescores the [`BF16_RESCORED`] motions
    /// with the highest bf16 Q-values in fp32 and takes the best of those.
    fn fused_scores(&self, obs: &ObsBatch, enc: &Encoded, want: Want) -> Option<Scored> {
        let Scoring::Fused(isa) = self.scoring else {
            return None;
        };
        if self.device() != Device::Cpu {
            return None;
        }
        let threads = tch::get_num_threads().max(1) as usize;
        let b = obs.len() as usize;
        let motions = &self.motions;
        let m = motions.size()[0] as usize;
        // Every Q-value in `isa`, and `k` chosen motions per observation
        // in fp32 (the exact kernels of the same CPU).
        let exact = fused::Isa::detect();
        type Chosen<'a> = Box<dyn Fn(&[usize], usize) -> Vec<f32> + 'a>;
        // Host copies of the inputs, borrowed by `chosen`.
        let (pre, mix, act, mask);
        let flat_pre;
        let (all, chosen, h): (Vec<f32>, Chosen, usize);
        match (&self.net, enc) {
            (
                Net::Fusion(_) | Net::Pose(_),
                Encoded::Tokens {
                    pre: p,
                    mix: mx,
                    mask: mk,
                },
            ) => {
                let (tn, a) = match &self.net {
                    Net::Fusion(n) => (n.fused(), n.action_part(motions)),
                    Net::Pose(n) => (n.fused(), n.action_part(motions)),
                    _ => unreachable!(),
                };
                pre = layers::host(p);
                mix = mx.as_ref().map(layers::host);
                act = layers::host(&a);
                let mask_t = mk.to_device(Device::Cpu).contiguous().view([-1]);
                mask = Vec::<bool>::try_from(&mask_t).expect("a bool mask");
                let x = fused::TokenInputs {
                    b,
                    pre: &pre,
                    mix: mix.as_deref(),
                    mask: &mask,
                    act: &act,
                    m,
                };
                all = tn.score(&x, fused::Reduce::All, isa, threads);
                h = tn.heads();
                chosen = Box::new(move |c, k| tn.score_chosen(&x, c, k, exact, threads));
            }
            (Net::Conv(_) | Net::FusionLite(_), Encoded::Flat(p)) => {
                let mlp = match &self.net {
                    Net::Conv(n) => n.mlp(),
                    Net::FusionLite(n) => n.mlp(),
                    _ => unreachable!(),
                };
                let (fnet, a) = (mlp.fused(), mlp.action_part(motions));
                flat_pre = layers::host(p);
                act = layers::host(&a);
                let x = fused::FlatInputs {
                    b,
                    pre: &flat_pre,
                    act: &act,
                    m,
                };
                all = fnet.score(&x, fused::Reduce::All, isa, threads);
                h = fnet.heads();
                chosen = Box::new(move |c, k| fnet.score_chosen(&x, c, k, exact, threads));
            }
            _ => unreachable!("each network encodes its own kind"),
        }
        Some(match want {
            Want::All => Scored::All(Tensor::from_slice(&all).view([b as i64, m as i64, h as i64])),
            Want::Best if isa.exact() => Scored::Best(best_of(&all, m * h)),
            Want::Best => {
                let k = BF16_RESCORED.min(m);
                let cand = top_motions(&all, b, m, h, k);
                let q = chosen(&cand, k);
                let best = best_of(&q, k * h).into_iter().enumerate();
                Scored::Best(
                    best.map(|(bi, (v, j))| {
                        let j = j as usize;
                        (v, (cand[bi * k + j / h] * h + j % h) as i64)
                    })
                    .collect(),
                )
            }
        })
    }

    /// The configuration.
    pub fn config(&self) -> &NetConfig {
        &self.cfg
    }

    /// The device.
    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// The parameters.
    pub fn var_store(&self) -> &VarStore {
        &self.vs
    }

    /// Number of Q-values (action indices).
    pub fn num_actions(&self) -> usize {
        self.num_q
    }

    /// Number of scalar parameters.
    pub fn num_parameters(&self) -> i64 {
        self.vs
            .trainable_variables()
            .iter()
            .map(|t| t.numel() as i64)
            .sum()
    }

    fn encode(&self, obs: &ObsBatch, train: bool, conv: ConvEval) -> Encoded {
        match &self.net {
            Net::Fusion(n) => n.encode(obs, conv),
            Net::FusionLite(n) => n.encode(obs, train, conv),
            Net::Conv(n) => n.encode(obs, conv),
            Net::Pose(n) => n.encode(obs),
        }
    }

    /// The heightmap encoder for evaluation without gradients: fused where
    /// every motion is scored by the AVX-512 (or bf16) kernels on the CPU.
    fn conv_eval(&self) -> ConvEval {
        match self.scoring {
            Scoring::Fused(fused::Isa::Avx512 | fused::Isa::AmxBf16)
                if self.device() == Device::Cpu =>
            {
                ConvEval::Fused(tch::get_num_threads().max(1) as usize)
            }
            _ => ConvEval::Libtorch,
        }
    }

    fn score(&self, enc: &Encoded, actions: Actions, train: bool) -> Tensor {
        match &self.net {
            Net::Fusion(n) => n.score(enc, actions, train),
            Net::FusionLite(n) => n.mlp().score(enc, actions),
            Net::Conv(n) => n.mlp().score(enc, actions),
            Net::Pose(n) => n.score(enc, actions, train),
        }
    }

    /// Q-values of every action, `B x num_actions`, in evaluation mode
    /// without gradients.
    pub fn q_values(&self, obs: &ObsBatch) -> Tensor {
        tch::no_grad(|| {
            let enc = self.encode(obs, false, self.conv_eval());
            match self.fused_scores(obs, &enc, Want::All) {
                Some(Scored::All(q)) => q,
                _ => self.score(&enc, Actions::All(&self.motions), false),
            }
            .reshape([obs.len(), self.num_q as i64])
        })
    }

    /// Q-values of one observation, as a vector indexed by action.
    pub fn q_values_one(&self, obs: &sim::Observation) -> Result<Vec<f32>> {
        let b = ObsBatch::from_observations(&[obs], self.cfg.num_classes, self.device())?;
        let q = self.q_values(&b).to_device(Device::Cpu).view([-1]);
        Ok(Vec::<f32>::try_from(&q)?)
    }

    /// Q-values of the taken `actions` (int64, `B`), `B`; with `train`, with
    /// dropout and gradients (the online network in a DQN update).
    pub fn q_taken(&self, obs: &ObsBatch, actions: &Tensor, train: bool) -> Tensor {
        let h = self.cfg.head();
        let motion = actions.divide_scalar_mode(h, "floor");
        let head = actions.remainder(h);
        let enc = self.encode(obs, train, ConvEval::Libtorch);
        let a = self.motions.index_select(0, &motion);
        let q = self
            .score(&enc, Actions::Paired(&a), train)
            .view([obs.len(), h]);
        q.gather(1, &head.unsqueeze(1), false).squeeze_dim(1)
    }

    /// Each observation's largest Q-value and its action index (`B` each,
    /// float and int64), in evaluation mode without gradients. With the
    /// bf16 option both come from the fp32 rescoring of the best bf16
    /// candidates ([`BF16_RESCORED`]); otherwise they are the max and the
    /// first argmax of [`QNet::q_values`].
    pub fn q_best(&self, obs: &ObsBatch) -> (Tensor, Tensor) {
        tch::no_grad(|| {
            let enc = self.encode(obs, false, self.conv_eval());
            if let Some(Scored::Best(best)) = self.fused_scores(obs, &enc, Want::Best) {
                let (v, i): (Vec<f32>, Vec<i64>) = best.into_iter().unzip();
                return (Tensor::from_slice(&v), Tensor::from_slice(&i));
            }
            // Not fused: the libtorch path.
            let q = self
                .score(&enc, Actions::All(&self.motions), false)
                .reshape([obs.len(), self.num_q as i64]);
            (q.amax([1], false), q.argmax(1, false))
        })
    }

    /// The largest Q-value over all actions of each observation, `B`, in
    /// evaluation mode without gradients (with the bf16 option, as
    /// [`QNet::q_best`]); the libtorch path scores `chunk` motions at a
    /// time to bound memory (the result does not depend on `chunk`; the
    /// fused kernels tile on their own).
    pub fn q_max(&self, obs: &ObsBatch, chunk: usize) -> Tensor {
        tch::no_grad(|| {
            let enc = self.encode(obs, false, self.conv_eval());
            if let Some(Scored::Best(best)) = self.fused_scores(obs, &enc, Want::Best) {
                let v: Vec<f32> = best.into_iter().map(|(v, _)| v).collect();
                return Tensor::from_slice(&v);
            }
            let m = self.motions.size()[0];
            let chunk = (chunk.max(1) as i64).min(m);
            let mut best: Option<Tensor> = None;
            let mut start = 0;
            while start < m {
                let len = chunk.min(m - start);
                let q = self.score(
                    &enc,
                    Actions::All(&self.motions.narrow(0, start, len)),
                    false,
                );
                let q = q.reshape([obs.len(), -1]).amax([1], false);
                best = Some(match best {
                    Some(b) => b.maximum(&q),
                    None => q,
                });
                start += len;
            }
            best.expect("at least one motion")
        })
    }

    /// Copies every parameter from `other` (same configuration).
    pub fn copy_from(&mut self, other: &QNet) -> Result<()> {
        self.vs.copy(&other.vs)?;
        Ok(())
    }

    /// Polyak averaging: `self = tau * other + (1 - tau) * self`.
    pub fn soft_update_from(&mut self, other: &QNet, tau: f64) {
        let src = other.vs.variables();
        tch::no_grad(|| {
            for (name, mut dst) in self.vs.variables() {
                if let Some(s) = src.get(&name) {
                    let v = s * tau + &dst * (1.0 - tau);
                    dst.copy_(&v);
                }
            }
        });
    }

    /// Whether every parameter is finite.
    pub fn all_finite(&self) -> bool {
        self.vs
            .trainable_variables()
            .iter()
            .all(|t| t.isfinite().all().int64_value(&[]) == 1)
    }

    /// Parameters sorted by name (the blob and checkpoint order).
    pub fn named_parameters(&self) -> Vec<(String, Tensor)> {
        let mut v: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// Float tensor on this network's device.
    pub fn tensor_f32(&self, data: &[f32]) -> Tensor {
        Tensor::from_slice(data)
            .to_kind(Kind::Float)
            .to_device(self.device())
    }
}
