//! Building blocks with PyTorch's parameter layout and initialisation, so
//! parameter counts and names match the reference networks.

use tch::nn::{Init, Path};
use tch::{Kind, Tensor};

use crate::fused::{self, Dense};

/// A linear layer `y = x W^T + b`. [`Linear::partial`] applies a column range
/// of `W`, so a layer over concatenated inputs can be evaluated part by part
/// (the same math, without materialising the concatenation).
#[derive(Debug)]
pub struct Linear {
    pub w: Tensor,
    pub b: Tensor,
}

impl Linear {
    /// PyTorch's default init: weights and bias uniform in +-1/sqrt(fan_in).
    pub fn new(p: &Path, in_dim: i64, out_dim: i64) -> Self {
        let bound = 1.0 / (in_dim as f64).sqrt();
        Self {
            w: p.var(
                "weight",
                &[out_dim, in_dim],
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            ),
            b: p.var(
                "bias",
                &[out_dim],
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            ),
        }
    }

    /// `x W^T + b`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.linear(&self.w, Some(&self.b))
    }

    /// `x W[:, start..start + len]^T` (no bias).
    pub fn partial(&self, x: &Tensor, start: i64, len: i64) -> Tensor {
        x.linear::<Tensor>(&self.w.narrow(1, start, len), None)
    }

    /// Columns `start..start + len` for the fused kernels, with the bias or
    /// without (zeros).
    pub fn dense(&self, start: usize, len: usize, bias: bool) -> Dense {
        let s = self.w.size();
        let (n, k) = (s[0] as usize, s[1] as usize);
        let b = bias.then(|| host(&self.b));
        Dense::from_torch(&host(&self.w), n, k, start, len, b.as_deref())
    }

    /// The whole layer for the fused kernels.
    pub fn dense_all(&self) -> Dense {
        self.dense(0, self.w.size()[1] as usize, true)
    }
}

/// A tensor's values, row-major, as `f32` on the host. Contiguous CPU
/// float tensors (parameters, encoder outputs) are read in place, without a
/// libtorch call per tensor: the fused kernels read about 60 per action
/// choice.
pub(crate) fn host(t: &Tensor) -> Vec<f32> {
    host_with(t, <[f32]>::to_vec)
}

/// `f` of a tensor's values as row-major `f32`, read in place where the
/// tensor is a contiguous CPU float tensor (a batch of heightmaps is 16 MB),
/// copied otherwise.
fn host_with<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> R {
    if t.device() == tch::Device::Cpu && t.kind() == Kind::Float && t.is_contiguous() {
        let n = t.numel();
        if n == 0 {
            return f(&[]);
        }
        // SAFETY: a contiguous CPU float tensor holds `numel` f32 values
        // from `data_ptr` (which accounts for the storage offset); `t` is
        // borrowed for the call, so the storage outlives the slice.
        return f(unsafe { std::slice::from_raw_parts(t.data_ptr() as *const f32, n) });
    }
    let t = t
        .detach()
        .to_device(tch::Device::Cpu)
        .to_kind(Kind::Float)
        .contiguous()
        .view([-1]);
    f(&Vec::<f32>::try_from(&t).expect("a float tensor converts to Vec<f32>"))
}

/// The reference heightmap encoder: six 3x3 convolutions (4, 8, 16, 24, 32, 64
/// channels) with ReLU, 2x2 max-pooling after the first five, then 4x4 average
/// pooling: `B x 2 x 128 x 128` -> `B x 64`.
#[derive(Debug)]
pub struct ConvEncoder {
    layers: Vec<(Tensor, Tensor)>,
}

impl ConvEncoder {
    pub fn new(p: &Path, in_channels: i64) -> Self {
        let mut layers = Vec::new();
        let mut c_in = in_channels;
        for (i, c_out) in [4i64, 8, 16, 24, 32, 64].into_iter().enumerate() {
            let q = p / format!("conv{i}");
            let bound = 1.0 / ((c_in * 9) as f64).sqrt();
            let w = q.var(
                "weight",
                &[c_out, c_in, 3, 3],
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            );
            let b = q.var(
                "bias",
                &[c_out],
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            );
            layers.push((w, b));
            c_in = c_out;
        }
        Self { layers }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        let n = self.layers.len();
        // Channels-last memory layout: oneDNN's convolutions run about twice
        // as fast on it for these few-channel images (measured, CPU). The
        // values are the same; only the strides differ.
        let mut h = x.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2]);
        // ReLU and 2x2 max pooling commute (both are monotone), so the ReLU
        // runs after the pooling, on a quarter of the values: the same
        // numbers, and the same gradients (the pooling picks the same
        // element) for less memory traffic forward and backward.
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = h.conv2d(w, Some(b), [1, 1], [1, 1], [1, 1], 1);
            h = if i + 1 < n {
                h.max_pool2d([2, 2], [2, 2], [0, 0], [1, 1], false).relu()
            } else {
                h.relu()
                    .avg_pool2d([4, 4], [4, 4], [0, 0], false, true, None::<i64>)
            };
        }
        h.flatten(1, -1)
    }

    /// The layers for the fused encoder ([`fused::conv`]), a copy of the
    /// current parameters.
    #[cfg(target_arch = "x86_64")]
    pub fn fused(&self) -> fused::conv::ConvStack {
        let layers = self
            .layers
            .iter()
            .map(|(w, b)| {
                let s = w.size();
                let (cout, cin) = (s[0] as usize, s[1] as usize);
                fused::conv::ConvLayer::from_torch(&host(w), &host(b), cin, cout)
            })
            .collect();
        fused::conv::ConvStack { layers }
    }

    /// [`ConvEncoder::forward`] without gradients: on a CPU with AVX-512,
    /// for square maps, by the fused encoder on at most `threads` threads
    /// (the same values to float rounding), otherwise by libtorch. Only for
    /// evaluation: the result carries no gradient.
    pub fn forward_eval(&self, x: &Tensor, threads: usize) -> Tensor {
        #[cfg(target_arch = "x86_64")]
        if fused::Isa::Avx512.supported()
            && x.device() == tch::Device::Cpu
            && x.dim() == 4
            && x.size()[2] == x.size()[3]
        {
            let s = x.size();
            let (n, size) = (s[0] as usize, s[2] as usize);
            let stack = self.fused();
            let out = host_with(x, |v| stack.forward(v, n, size, threads));
            return Tensor::from_slice(&out).view([s[0], stack.out_dim() as i64]);
        }
        let _ = threads;
        self.forward(x)
    }
}

/// One post-norm transformer encoder layer with ReLU, as PyTorch's
/// `TransformerEncoderLayer` (dropout on attention weights, after attention,
/// inside and after the feed-forward block).
#[derive(Debug)]
pub struct EncoderLayer {
    in_proj_w: Tensor,
    in_proj_b: Tensor,
    out_proj: Linear,
    linear1: Linear,
    linear2: Linear,
    norm1: (Tensor, Tensor),
    norm2: (Tensor, Tensor),
    heads: i64,
    dropout: f64,
}

impl EncoderLayer {
    pub fn new(p: &Path, d: i64, heads: i64, ff: i64, dropout: f64) -> Self {
        let a = p / "self_attn";
        let bound = (6.0 / (d + 3 * d) as f64).sqrt();
        let out_proj = {
            let q = &a / "out_proj";
            let bound = 1.0 / (d as f64).sqrt();
            Linear {
                w: q.var(
                    "weight",
                    &[d, d],
                    Init::Uniform {
                        lo: -bound,
                        up: bound,
                    },
                ),
                b: q.zeros("bias", &[d]),
            }
        };
        Self {
            in_proj_w: a.var(
                "in_proj_weight",
                &[3 * d, d],
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            ),
            in_proj_b: a.zeros("in_proj_bias", &[3 * d]),
            out_proj,
            linear1: Linear::new(&(p / "linear1"), d, ff),
            linear2: Linear::new(&(p / "linear2"), ff, d),
            norm1: (p.ones("norm1_weight", &[d]), p.zeros("norm1_bias", &[d])),
            norm2: (p.ones("norm2_weight", &[d]), p.zeros("norm2_bias", &[d])),
            heads,
            dropout,
        }
    }

    /// This layer for the fused kernels.
    pub fn fused(&self) -> fused::Layer {
        let d = self.out_proj.w.size()[0] as usize;
        let qkv_w = host(&self.in_proj_w);
        let qkv_b = host(&self.in_proj_b);
        fused::Layer {
            qkv: Dense::from_torch(&qkv_w, 3 * d, d, 0, d, Some(&qkv_b)),
            out: self.out_proj.dense_all(),
            ff1: self.linear1.dense_all(),
            ff2: self.linear2.dense_all(),
            norm1: (host(&self.norm1.0), host(&self.norm1.1)),
            norm2: (host(&self.norm2.0), host(&self.norm2.1)),
        }
    }

    /// `x`: `N x O x d`; `key_bias`: `N x 1 x 1 x O`, 0 where a key may be
    /// attended to (present objects) and -inf elsewhere.
    pub fn forward(&self, x: &Tensor, key_bias: &Tensor, train: bool) -> Tensor {
        let s = x.size();
        let (n, o, d) = (s[0], s[1], s[2]);
        let dh = d / self.heads;
        let qkv = x.linear(&self.in_proj_w, Some(&self.in_proj_b));
        let split = |i: i64| {
            qkv.narrow(2, i * d, d)
                .view([n, o, self.heads, dh])
                .transpose(1, 2)
        };
        let (q, k, v) = (split(0), split(1), split(2));
        let scores = q.matmul(&k.transpose(-2, -1)) * (1.0 / (dh as f64).sqrt()) + key_bias;
        // Softmax over the (8) keys written out: libtorch's softmax kernel is
        // slow for such short rows (a quarter of the time of a forward pass).
        let e = (&scores - scores.amax([-1], true)).exp();
        let weights =
            (&e / e.sum_dim_intlist(-1, true, tch::Kind::Float)).dropout(self.dropout, train);
        let att = weights.matmul(&v).transpose(1, 2).reshape([n, o, d]);
        let h = (x + self.out_proj.forward(&att).dropout(self.dropout, train)).layer_norm(
            [d],
            Some(&self.norm1.0),
            Some(&self.norm1.1),
            1e-5,
            true,
        );
        let ff = self
            .linear2
            .forward(&self.linear1.forward(&h).relu().dropout(self.dropout, train))
            .dropout(self.dropout, train);
        (&h + ff).layer_norm([d], Some(&self.norm2.0), Some(&self.norm2.1), 1e-5, true)
    }
}

/// A stack of [`EncoderLayer`]s followed by the masked mean over objects.
#[derive(Debug)]
pub struct ObjectTransformer {
    layers: Vec<EncoderLayer>,
}

impl ObjectTransformer {
    pub fn new(p: &Path, layers: usize, d: i64, heads: i64, ff: i64, dropout: f64) -> Self {
        let p = p / "layers";
        Self {
            layers: (0..layers)
                .map(|i| EncoderLayer::new(&(&p / i), d, heads, ff, dropout))
                .collect(),
        }
    }

    /// The layers for the fused kernels.
    pub fn fused(&self) -> Vec<fused::Layer> {
        self.layers.iter().map(EncoderLayer::fused).collect()
    }

    /// `x`: `N x O x d`, `mask`: `N x O` booleans (present objects). Returns
    /// the mean over present objects of the encoded tokens, `N x d`.
    pub fn forward_pooled(&self, x: &Tensor, mask: &Tensor, train: bool) -> Tensor {
        let s = mask.size();
        let key_bias = Tensor::zeros([s[0], 1, 1, s[1]], (Kind::Float, x.device())).masked_fill(
            &mask.logical_not().view([s[0], 1, 1, s[1]]),
            f64::NEG_INFINITY,
        );
        let mut h = x.shallow_clone();
        for l in &self.layers {
            h = l.forward(&h, &key_bias, train);
        }
        let m = mask.to_kind(Kind::Float).unsqueeze(-1);
        (h * &m).sum_dim_intlist(1, false, Kind::Float)
            / m.sum_dim_intlist(1, false, Kind::Float).clamp_min(1.0)
    }
}
