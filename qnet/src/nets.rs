//! The four Q-network variants. Each splits into `encode` (work that does not
//! depend on the action, done once per observation) and `score` (per action),
//! so scoring all actions is one batched pass over the action-dependent part.
//!
//! Token inputs follow the reference code's order: class one-hot (C), pose
//! (7), target flag (1), end-effector history (35), action (6). A linear
//! layer over that concatenation is evaluated part by part
//! ([`Linear::partial`]): `W [x; e; a] + b = W_x x + W_e e + W_a a + b`.

use sim::observation::{EE_HISTORY, MAX_OBJECTS, POSE_DIM};
use tch::nn::Path;
use tch::Tensor;

use crate::batch::ObsBatch;
use crate::fused::{FlatNet, TokenNet};
use crate::layers::{ConvEncoder, Linear, ObjectTransformer};

const EE: i64 = (EE_HISTORY * POSE_DIM) as i64;
const ACT: i64 = 6;
const D: i64 = 32;

/// Actions to score.
#[derive(Clone, Copy)]
pub enum Actions<'a> {
    /// Every motion, `M x 6`: the result is `B x M x H`.
    All(&'a Tensor),
    /// One motion per observation, `B x 6`: the result is `B x 1 x H`.
    Paired(&'a Tensor),
}

/// Action-independent intermediate results.
pub enum Encoded {
    /// Per-object pre-activations `B x O x D` (action part missing), an
    /// optional per-observation term added after the first ReLU (`B x D`,
    /// already passed through the mixing layer's image part), and the mask.
    Tokens {
        pre: Tensor,
        mix: Option<Tensor>,
        mask: Tensor,
    },
    /// Per-observation pre-activations of the action head, `B x W`.
    Flat(Tensor),
}

fn add_actions(pre: &Tensor, act: &Tensor, all: bool) -> Tensor {
    // pre: B x ... x W, act: M x W (all) or B x W (paired).
    let w = *act.size().last().expect("2-D");
    let extra = pre.dim() - 2;
    if all {
        let m = act.size()[0];
        let mut shape = vec![1, m];
        shape.extend(std::iter::repeat_n(1, extra));
        shape.push(w);
        pre.unsqueeze(1) + act.view(shape.as_slice())
    } else {
        let b = act.size()[0];
        let mut shape = vec![b];
        shape.extend(std::iter::repeat_n(1, extra));
        shape.push(w);
        (pre + act.view(shape.as_slice())).unsqueeze(1)
    }
}

/// How the heightmap encoder runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvEval {
    /// libtorch, with gradients where enabled (training).
    Libtorch,
    /// The fused encoder on this many threads where the CPU has AVX-512
    /// (libtorch elsewhere): evaluation without gradients only.
    Fused(usize),
}

impl ConvEval {
    fn run(self, conv: &ConvEncoder, obs: &ObsBatch) -> Tensor {
        match self {
            ConvEval::Libtorch => conv.forward(&obs.heightmap),
            ConvEval::Fused(threads) => conv.forward_eval(&obs.heightmap, threads),
        }
    }
}

fn actions_of<'a>(a: Actions<'a>) -> (&'a Tensor, bool) {
    match a {
        Actions::All(t) => (t, true),
        Actions::Paired(t) => (t, false),
    }
}

/// Pose+Raw: the reference `FusionNet`.
#[derive(Debug)]
pub struct Fusion {
    conv: ConvEncoder,
    fc_raw: Linear,
    fc_pose: Linear,
    fc_mix: Linear,
    transformer: ObjectTransformer,
    head: Linear,
    tdim: i64,
}

impl Fusion {
    pub fn new(p: &Path, num_classes: i64, head: i64, dropout: f64) -> Self {
        let tdim = num_classes + POSE_DIM as i64 + 1;
        Self {
            conv: ConvEncoder::new(&(p / "conv_encoder_raw"), 2),
            fc_raw: Linear::new(&(p / "fc_encoder_raw"), 64, D),
            fc_pose: Linear::new(&(p / "fc_encoder_pose"), tdim + EE + ACT, D),
            fc_mix: Linear::new(&(p / "fc_encoder_mix"), 2 * D, D),
            transformer: ObjectTransformer::new(&(p / "transformer_mix"), 4, D, 4, 64, dropout),
            head: Linear::new(&(p / "fc_output"), D, head),
            tdim,
        }
    }

    /// `conv`: evaluation with the fused encoder (see [`ConvEncoder::forward_eval`]).
    pub fn encode(&self, obs: &ObsBatch, conv: ConvEval) -> Encoded {
        let raw = self.fc_raw.forward(&conv.run(&self.conv, obs)).relu();
        let pre = token_part(&self.fc_pose, obs, self.tdim);
        let mix = self.fc_mix.partial(&raw, 0, D) + &self.fc_mix.b;
        Encoded::Tokens {
            pre,
            mix: Some(mix),
            mask: obs.mask.shallow_clone(),
        }
    }

    /// The action part of the first token layer, `M x D`.
    pub fn action_part(&self, act: &Tensor) -> Tensor {
        self.fc_pose.partial(act, self.tdim + EE, ACT)
    }

    /// The action-dependent layers for the fused kernels.
    pub fn fused(&self) -> TokenNet {
        TokenNet {
            mix: Some(self.fc_mix.dense(D as usize, D as usize, false)),
            layers: self.transformer.fused(),
            head: self.head.dense_all(),
        }
    }

    pub fn score(&self, enc: &Encoded, actions: Actions, train: bool) -> Tensor {
        let Encoded::Tokens { pre, mix, mask } = enc else {
            unreachable!("fusion encodes tokens")
        };
        let (act, all) = actions_of(actions);
        let h_pose = add_actions(pre, &self.action_part(act), all).relu(); // B x A x O x D
        let s = h_pose.size();
        let (b, na) = (s[0], s[1]);
        let mix = mix
            .as_ref()
            .expect("fusion has an image term")
            .view([b, 1, 1, D]);
        let h = (self.fc_mix.partial(&h_pose, D, D) + mix).relu();
        score_tokens(&self.transformer, &self.head, &h, mask, b, na, train)
    }
}

/// The observation part of a first token layer `fc` (object rows, then the
/// tool history, then the action): `B x O x out`, bias included.
fn token_part(fc: &Linear, obs: &ObsBatch, tdim: i64) -> Tensor {
    fc.partial(&obs.tokens, 0, tdim) + fc.partial(&obs.ee, tdim, EE).unsqueeze(1) + &fc.b
}

/// Runs the transformer over `B*A` token sets and the head: `B x A x H`.
fn score_tokens(
    t: &ObjectTransformer,
    head: &Linear,
    h: &Tensor,
    mask: &Tensor,
    b: i64,
    na: i64,
    train: bool,
) -> Tensor {
    let o = MAX_OBJECTS as i64;
    let x = h.reshape([b * na, o, D]);
    let m = mask
        .unsqueeze(1)
        .expand([b, na, o], false)
        .reshape([b * na, o]);
    let pooled = t.forward_pooled(&x, &m, train);
    let out = head.forward(&pooled);
    let hsz = *out.size().last().expect("2-D");
    out.view([b, na, hsz])
}

/// Pose-only: the reference `PoseNet` (open loop: initial poses + history).
#[derive(Debug)]
pub struct PoseOnly {
    fc: Linear,
    transformer: ObjectTransformer,
    head: Linear,
    tdim: i64,
}

impl PoseOnly {
    pub fn new(p: &Path, num_classes: i64, head: i64, dropout: f64) -> Self {
        let tdim = num_classes + POSE_DIM as i64 + 1;
        Self {
            fc: Linear::new(&(p / "fc_encoder"), tdim + EE + ACT, D),
            transformer: ObjectTransformer::new(&(p / "transformer_object"), 4, D, 4, 64, dropout),
            head: Linear::new(&(p / "fc_output"), D, head),
            tdim,
        }
    }

    pub fn encode(&self, obs: &ObsBatch) -> Encoded {
        let pre = token_part(&self.fc, obs, self.tdim);
        Encoded::Tokens {
            pre,
            mix: None,
            mask: obs.mask.shallow_clone(),
        }
    }

    /// The action part of the first token layer, `M x D`.
    pub fn action_part(&self, act: &Tensor) -> Tensor {
        self.fc.partial(act, self.tdim + EE, ACT)
    }

    /// The action-dependent layers for the fused kernels.
    pub fn fused(&self) -> TokenNet {
        TokenNet {
            mix: None,
            layers: self.transformer.fused(),
            head: self.head.dense_all(),
        }
    }

    pub fn score(&self, enc: &Encoded, actions: Actions, train: bool) -> Tensor {
        let Encoded::Tokens { pre, mask, .. } = enc else {
            unreachable!("pose encodes tokens")
        };
        let (act, all) = actions_of(actions);
        let h = add_actions(pre, &self.action_part(act), all).relu();
        let s = h.size();
        score_tokens(&self.transformer, &self.head, &h, mask, s[0], s[1], train)
    }
}

/// Raw-only: conv features, end-effector history and action through an MLP.
#[derive(Debug)]
pub struct ConvOnly {
    conv: ConvEncoder,
    fc_raw: Linear,
    mlp: ActionMlp,
}

impl ConvOnly {
    pub fn new(p: &Path, head: i64) -> Self {
        Self {
            conv: ConvEncoder::new(&(p / "conv_encoder_raw"), 2),
            fc_raw: Linear::new(&(p / "fc_encoder_raw"), 64, D),
            mlp: ActionMlp::new(p, D + EE, head),
        }
    }

    pub fn encode(&self, obs: &ObsBatch, conv: ConvEval) -> Encoded {
        let raw = self.fc_raw.forward(&conv.run(&self.conv, obs)).relu();
        let fc1 = &self.mlp.fc1;
        Encoded::Flat(fc1.partial(&raw, 0, D) + fc1.partial(&obs.ee, D, EE) + &fc1.b)
    }

    /// The action MLP (scoring, the fused kernels' layers).
    pub(crate) fn mlp(&self) -> &ActionMlp {
        &self.mlp
    }
}

/// The action MLP that Raw-only and fusion-lite end in: `fc1` over the
/// observation's features (`obs_dim` columns) and the action (the last
/// `ACT`), `fc2`, the output layer.
#[derive(Debug)]
pub(crate) struct ActionMlp {
    fc1: Linear,
    fc2: Linear,
    head: Linear,
    obs_dim: i64,
}

impl ActionMlp {
    fn new(p: &Path, obs_dim: i64, head: i64) -> Self {
        Self {
            fc1: Linear::new(&(p / "fc1"), obs_dim + ACT, 64),
            fc2: Linear::new(&(p / "fc2"), 64, 64),
            head: Linear::new(&(p / "fc_output"), 64, head),
            obs_dim,
        }
    }

    /// The action part of `fc1`, `M x 64`.
    pub(crate) fn action_part(&self, act: &Tensor) -> Tensor {
        self.fc1.partial(act, self.obs_dim, ACT)
    }

    /// The action-dependent layers for the fused kernels.
    pub(crate) fn fused(&self) -> FlatNet {
        FlatNet {
            fc2: self.fc2.dense_all(),
            head: self.head.dense_all(),
        }
    }

    /// Scores `actions` from a flat encoding (`fc1`'s observation part).
    pub(crate) fn score(&self, enc: &Encoded, actions: Actions) -> Tensor {
        let Encoded::Flat(pre) = enc else {
            unreachable!("the action MLP scores flat encodings")
        };
        let (act, all) = actions_of(actions);
        let h = add_actions(pre, &self.action_part(act), all).relu();
        self.head.forward(&self.fc2.forward(&h).relu())
    }
}

/// The CPU-speed variant: the observation (heightmap, objects, history) is
/// encoded once by the fusion encoder without the action; a small MLP scores
/// each action from that encoding and the action.
#[derive(Debug)]
pub struct FusionLite {
    conv: ConvEncoder,
    fc_raw: Linear,
    fc_pose: Linear,
    fc_mix: Linear,
    transformer: ObjectTransformer,
    mlp: ActionMlp,
    tdim: i64,
}

impl FusionLite {
    pub fn new(p: &Path, num_classes: i64, head: i64, dropout: f64) -> Self {
        let tdim = num_classes + POSE_DIM as i64 + 1;
        Self {
            conv: ConvEncoder::new(&(p / "conv_encoder_raw"), 2),
            fc_raw: Linear::new(&(p / "fc_encoder_raw"), 64, D),
            fc_pose: Linear::new(&(p / "fc_encoder_pose"), tdim + EE, D),
            fc_mix: Linear::new(&(p / "fc_encoder_mix"), 2 * D, D),
            transformer: ObjectTransformer::new(&(p / "transformer_mix"), 4, D, 4, 64, dropout),
            mlp: ActionMlp::new(p, D, head),
            tdim,
        }
    }

    /// The observation embedding, `B x D` (runs the transformer once per observation).
    pub fn embed(&self, obs: &ObsBatch, train: bool, conv: ConvEval) -> Tensor {
        let raw = self.fc_raw.forward(&conv.run(&self.conv, obs)).relu();
        let tok = token_part(&self.fc_pose, obs, self.tdim).relu();
        let b = obs.len();
        let h = (self.fc_mix.partial(&tok, D, D)
            + (self.fc_mix.partial(&raw, 0, D) + &self.fc_mix.b).view([b, 1, D]))
        .relu();
        self.transformer.forward_pooled(&h, &obs.mask, train)
    }

    pub fn encode(&self, obs: &ObsBatch, train: bool, conv: ConvEval) -> Encoded {
        let e = self.embed(obs, train, conv);
        Encoded::Flat(self.mlp.fc1.partial(&e, 0, D) + &self.mlp.fc1.b)
    }

    /// The action MLP (scoring, the fused kernels' layers).
    pub(crate) fn mlp(&self) -> &ActionMlp {
        &self.mlp
    }
}
