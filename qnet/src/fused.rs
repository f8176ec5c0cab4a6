//! Fused CPU kernels that score every motion of a batch in evaluation mode
//! (no dropout, no gradients): the target network's max in a DQN update and
//! the action choice of actors, the evaluator and the policy server.
//!
//! The math is the libtorch path's ([`crate::nets`]), reordered for a CPU:
//!
//! * Work goes tile by tile: the tokens of a few motions of one observation
//!   (at most [`TILE_TOKENS`]) pass through every layer before the next tile
//!   starts, so activations stay in L1/L2 instead of streaming 100-300 MB
//!   intermediates through memory, and no per-operator dispatch is paid.
//! * Rows of absent objects are never computed. They are masked out of every
//!   attention and of the pooling, so they cannot change a Q-value.
//! * Matrix products run in an AVX2/FMA register-blocked kernel (5 rows x 16
//!   columns per pass) when the CPU has AVX2 and FMA, in portable loops
//!   otherwise; attention over the (at most 8) objects keeps one head's keys
//!   in one vector register and uses a vectorised exponential.
//!
//! Results agree with the libtorch path to float rounding (tested to 1e-5).
//! Work is split over at most `threads` scoped threads (fewer for small
//! calls) by observation and motion range; the call blocks until all are
//! done. Nothing here allocates per
//! token; each thread has its own scratch.

use sim::observation::MAX_OBJECTS;

/// Token width of the transformer networks.
pub const D: usize = 32;
const QKV: usize = 3 * D;
const FF: usize = 64;
const HEADS: usize = 4;
const DH: usize = D / HEADS;
/// Hidden width of the flat networks' action MLP.
pub const HIDDEN: usize = 64;
/// Most tokens in one tile (motions x present objects).
pub const TILE_TOKENS: usize = 96;
/// Motions per unit of work handed to a thread.
const MOTIONS_PER_ITEM: usize = 48;
/// Work (multiply-adds) below which one more thread does not pay: starting
/// a thread, and sharing the cores with libtorch's OpenMP workers that spin
/// after each operator, cost more than small calls gain (measured: a
/// `fusion-lite` action choice, 3 M multiply-adds, took 2.1 ms on
/// one thread and 4.8 ms on two; a `fusion` one, 210 M, 11.6 and 10.2 ms).
const MACS_PER_THREAD: usize = 25_000_000;

/// The instruction set the kernels use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// AVX2 and FMA (x86-64, detected at run time).
    Avx2Fma,
    /// Plain Rust loops (any CPU).
    Portable,
}

impl Isa {
    /// The fastest instruction set this CPU supports.
    pub fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                return Isa::Avx2Fma;
            }
        }
        Isa::Portable
    }
}

/// A dense layer stored for the kernels: `wt` is `k x n` (the transpose of
/// PyTorch's `n x k` weight), `b` has `n` entries.
#[derive(Clone, Debug)]
pub struct Dense {
    pub k: usize,
    pub n: usize,
    pub wt: Vec<f32>,
    pub b: Vec<f32>,
}

impl Dense {
    /// From a PyTorch weight (`n x k_total`, row-major), using columns
    /// `start..start + k`, and an optional bias (zeros without).
    pub fn from_torch(
        w: &[f32],
        n: usize,
        k_total: usize,
        start: usize,
        k: usize,
        b: Option<&[f32]>,
    ) -> Dense {
        assert_eq!(w.len(), n * k_total, "weight shape");
        assert!(start + k <= k_total, "column range");
        let mut wt = vec![0.0; k * n];
        for o in 0..n {
            for i in 0..k {
                wt[i * n + o] = w[o * k_total + start + i];
            }
        }
        let b = match b {
            Some(b) => {
                assert_eq!(b.len(), n, "bias shape");
                b.to_vec()
            }
            None => vec![0.0; n],
        };
        Dense { k, n, wt, b }
    }
}

/// One post-norm transformer encoder layer (PyTorch's layout, ReLU).
#[derive(Clone, Debug)]
pub struct Layer {
    /// `D -> 3D`: queries, keys, values.
    pub qkv: Dense,
    /// `D -> D`.
    pub out: Dense,
    /// `D -> 64`.
    pub ff1: Dense,
    /// `64 -> D`.
    pub ff2: Dense,
    /// Layer norm 1 and 2: (weight, bias), `D` each.
    pub norm1: (Vec<f32>, Vec<f32>),
    pub norm2: (Vec<f32>, Vec<f32>),
}

/// The action-dependent part of `fusion` / `pose`: first token layer's ReLU,
/// the mixing layer (fusion), the transformer, the masked mean and the head.
#[derive(Clone, Debug)]
pub struct TokenNet {
    /// `fusion`: the pose half of the mixing layer, `D -> D`, no bias (the
    /// image half and the bias come per observation in [`TokenInputs::mix`]).
    pub mix: Option<Dense>,
    pub layers: Vec<Layer>,
    /// `D -> H`.
    pub head: Dense,
}

/// The action-dependent part of `conv` / `fusion-lite`: ReLU of the first
/// layer, a `64 -> 64` ReLU layer and the head.
#[derive(Clone, Debug)]
pub struct FlatNet {
    pub fc2: Dense,
    /// `64 -> H`.
    pub head: Dense,
}

/// Inputs of [`TokenNet::score`], all row-major `f32` on the CPU.
#[derive(Clone, Copy, Debug)]
pub struct TokenInputs<'a> {
    /// Observations.
    pub b: usize,
    /// `b x MAX_OBJECTS x D`: first-layer pre-activations without the action part.
    pub pre: &'a [f32],
    /// `fusion`: `b x D`, the image half of the mixing layer plus its bias.
    pub mix: Option<&'a [f32]>,
    /// `b x MAX_OBJECTS`: present objects.
    pub mask: &'a [bool],
    /// `m x D`: the action part of the first layer, one row per motion.
    pub act: &'a [f32],
    /// Motions.
    pub m: usize,
}

/// Inputs of [`FlatNet::score`], all row-major `f32` on the CPU.
#[derive(Clone, Copy, Debug)]
pub struct FlatInputs<'a> {
    pub b: usize,
    /// `b x 64`: first-layer pre-activations without the action part.
    pub pre: &'a [f32],
    /// `m x 64`: the action part of the first layer.
    pub act: &'a [f32],
    pub m: usize,
}

/// What to return.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reduce {
    /// Every Q-value, `b x m x H`.
    All,
    /// The largest Q-value of each observation, `b`.
    Max,
}

impl TokenNet {
    /// Outputs per motion.
    pub fn heads(&self) -> usize {
        self.head.n
    }

    fn check(&self, x: &TokenInputs) {
        assert_eq!(x.pre.len(), x.b * MAX_OBJECTS * D, "pre shape");
        assert_eq!(x.mask.len(), x.b * MAX_OBJECTS, "mask shape");
        assert_eq!(x.act.len(), x.m * D, "act shape");
        assert_eq!(x.mix.is_some(), self.mix.is_some(), "mix term");
        if let Some(mix) = x.mix {
            assert_eq!(mix.len(), x.b * D, "mix shape");
        }
        for l in &self.layers {
            assert!(l.qkv.k == D && l.qkv.n == QKV && l.out.k == D && l.out.n == D);
            assert!(l.ff1.k == D && l.ff1.n == FF && l.ff2.k == FF && l.ff2.n == D);
        }
        assert_eq!(self.head.k, D, "head width");
    }

    /// Scores every motion of every observation; see [`Reduce`] for the
    /// layout. Panics on inconsistent shapes (a programming error).
    pub fn score(&self, x: &TokenInputs, reduce: Reduce, isa: Isa, threads: usize) -> Vec<f32> {
        self.check(x);
        let h = self.heads();
        let tokens: usize = x.mask.iter().filter(|m| **m).count() * x.m;
        let per_token = D * D + self.layers.len() * (QKV * D + D * D + 2 * FF * D);
        let threads = threads.min((tokens * per_token / MACS_PER_THREAD).max(1));
        let item = |bi: usize, m0: usize, m1: usize, out: &mut [f32], s: &mut Scratch| {
            let objs: Vec<usize> = (0..MAX_OBJECTS)
                .filter(|&o| x.mask[bi * MAX_OBJECTS + o])
                .collect();
            if objs.is_empty() {
                // No token: the pooled vector is zero (the libtorch path
                // never sees this, batches refuse observations without objects).
                for q in out.chunks_mut(h) {
                    q.copy_from_slice(&self.head.b);
                }
                return;
            }
            let per_tile = (TILE_TOKENS / objs.len()).max(1);
            let tile = Tile::motions(bi, &objs, m0..m1, out);
            score_item(self, x, tile, per_tile, s, isa);
        };
        run_items(x.b, x.m, h, reduce, threads, item)
    }
}

impl FlatNet {
    /// Outputs per motion.
    pub fn heads(&self) -> usize {
        self.head.n
    }

    /// Scores every motion of every observation; see [`Reduce`].
    pub fn score(&self, x: &FlatInputs, reduce: Reduce, isa: Isa, threads: usize) -> Vec<f32> {
        assert_eq!(x.pre.len(), x.b * HIDDEN, "pre shape");
        assert_eq!(x.act.len(), x.m * HIDDEN, "act shape");
        assert!(self.fc2.k == HIDDEN && self.fc2.n == HIDDEN && self.head.k == HIDDEN);
        let h = self.heads();
        let macs = x.b * x.m * HIDDEN * (2 * HIDDEN + h);
        let threads = threads.min((macs / MACS_PER_THREAD).max(1));
        let item = |bi: usize, m0: usize, m1: usize, out: &mut [f32], s: &mut Scratch| {
            let tile = Tile::motions(bi, &[], m0..m1, out);
            score_item(self, x, tile, TILE_TOKENS, s, isa);
        };
        run_items(x.b, x.m, h, reduce, threads, item)
    }
}

/// Per-thread scratch, sized for one tile.
struct Scratch {
    x: Vec<f32>,
    qkv: Vec<f32>,
    att: Vec<f32>,
    ff: Vec<f32>,
    y: Vec<f32>,
}

impl Scratch {
    fn new() -> Self {
        Self {
            x: vec![0.0; TILE_TOKENS * D.max(HIDDEN)],
            qkv: vec![0.0; TILE_TOKENS * QKV],
            att: vec![0.0; TILE_TOKENS * D],
            ff: vec![0.0; TILE_TOKENS * FF.max(HIDDEN)],
            y: vec![0.0; TILE_TOKENS * D],
        }
    }
}

/// Splits `b x m` into items of at most [`MOTIONS_PER_ITEM`] motions of one
/// observation, runs `f(b, m0, m1, out, scratch)` on them over `threads`
/// threads (`out`: `(m1 - m0) x h`), and assembles the result.
fn run_items<F>(b: usize, m: usize, h: usize, reduce: Reduce, threads: usize, f: F) -> Vec<f32>
where
    F: Fn(usize, usize, usize, &mut [f32], &mut Scratch) + Sync,
{
    let mut all = vec![0.0f32; b * m * h];
    if b == 0 || m == 0 {
        return match reduce {
            Reduce::All => all,
            Reduce::Max => vec![f32::NEG_INFINITY; b],
        };
    }
    let per = MOTIONS_PER_ITEM.min(m);
    let items_per_obs = m.div_ceil(per);
    let items = b * items_per_obs;
    let threads = threads.clamp(1, items);
    {
        // Disjoint output ranges, one per item, handed out in order.
        let chunks: Vec<&mut [f32]> = {
            let mut v = Vec::with_capacity(items);
            let mut rest: &mut [f32] = &mut all;
            for i in 0..items {
                let j = i % items_per_obs;
                let len = (per.min(m - j * per)) * h;
                let (a, r) = rest.split_at_mut(len);
                v.push(a);
                rest = r;
            }
            v
        };
        let work = std::sync::Mutex::new(chunks.into_iter().enumerate());
        let worker = || {
            let mut s = Scratch::new();
            loop {
                let next = work.lock().unwrap_or_else(|e| e.into_inner()).next();
                let Some((i, out)) = next else { break };
                let (bi, j) = (i / items_per_obs, i % items_per_obs);
                let m0 = j * per;
                let m1 = (m0 + per).min(m);
                f(bi, m0, m1, out, &mut s);
            }
        };
        if threads == 1 {
            worker();
        } else {
            std::thread::scope(|sc| {
                for _ in 1..threads {
                    sc.spawn(worker);
                }
                worker();
            });
        }
    }
    match reduce {
        Reduce::All => all,
        Reduce::Max => all
            .chunks(m * h)
            .map(|r| r.iter().copied().fold(f32::NEG_INFINITY, f32::max))
            .collect(),
    }
}

/// Motions `m0..m0 + t` of observation `bi` (with present objects `objs`;
/// token networks only), scored into `out` (`t x H`).
struct Tile<'a> {
    bi: usize,
    objs: &'a [usize],
    m0: usize,
    t: usize,
    out: &'a mut [f32],
}

impl<'a> Tile<'a> {
    fn motions(
        bi: usize,
        objs: &'a [usize],
        m: std::ops::Range<usize>,
        out: &'a mut [f32],
    ) -> Self {
        Tile {
            bi,
            objs,
            m0: m.start,
            t: m.len(),
            out,
        }
    }
}

/// A network that scores a [`Tile`] of inputs `X` with the kernels `K`.
trait Tiled<X> {
    fn tile<K: Kernels>(&self, x: &X, tile: Tile, s: &mut Scratch);
}

impl Tiled<TokenInputs<'_>> for TokenNet {
    #[inline(always)]
    fn tile<K: Kernels>(&self, x: &TokenInputs, tile: Tile, s: &mut Scratch) {
        token_tile::<K>(self, x, tile, s)
    }
}

impl Tiled<FlatInputs<'_>> for FlatNet {
    #[inline(always)]
    fn tile<K: Kernels>(&self, x: &FlatInputs, tile: Tile, s: &mut Scratch) {
        flat_tile::<K>(self, x, tile, s)
    }
}

/// Scores `item` in tiles of at most `per_tile` motions.
fn score_item<X, N: Tiled<X>>(
    net: &N,
    x: &X,
    item: Tile,
    per_tile: usize,
    s: &mut Scratch,
    isa: Isa,
) {
    let Tile {
        bi,
        objs,
        m0,
        t,
        out,
    } = item;
    let h = out.len() / t;
    for (k, o) in out.chunks_mut(per_tile * h).enumerate() {
        let tile = Tile {
            bi,
            objs,
            m0: m0 + k * per_tile,
            t: o.len() / h,
            out: o,
        };
        match isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Isa::Avx2Fma` is only chosen (by `detect`, or by a
            // caller that checked) on CPUs with AVX2 and FMA.
            Isa::Avx2Fma => unsafe { avx2::tile(net, x, tile, s) },
            _ => net.tile::<Portable>(x, tile, s),
        }
    }
}

/// Times `reps` products of a `rows x k` block with a `k x n` layer (the
/// kernels' inner loop alone, for profiling); returns seconds.
#[doc(hidden)]
pub fn time_gemm(isa: Isa, rows: usize, k: usize, n: usize, reps: usize) -> f64 {
    let x: Vec<f32> = (0..rows * k).map(|i| (i % 7) as f32 * 0.1).collect();
    let w = Dense {
        k,
        n,
        wt: (0..k * n).map(|i| (i % 5) as f32 * 0.01).collect(),
        b: vec![0.0; n],
    };
    let mut out = vec![0.0f32; rows * n];
    let t = std::time::Instant::now();
    for _ in 0..reps {
        match isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the caller passes `Avx2Fma` only where detected.
            Isa::Avx2Fma => unsafe { avx2::gemm_entry(&x, rows, &w, &w.b, &mut out, false) },
            _ => gemm_portable(&x, rows, &w, &w.b, &mut out, false),
        }
        std::hint::black_box(&mut out);
    }
    t.elapsed().as_secs_f64()
}

/// The two kernels whose fast versions need intrinsics.
trait Kernels {
    /// `out[r] = act(bias + x[r] W)` for `rows` rows; `x`: `rows x k`,
    /// `out`: `rows x n`.
    fn gemm(x: &[f32], rows: usize, w: &Dense, bias: &[f32], out: &mut [f32], relu: bool);
    /// Multi-head attention of one set of `n` tokens: `qkv` is `n x 3D`,
    /// `att` (`n x D`) receives the heads' outputs, concatenated.
    fn attention(qkv: &[f32], n: usize, att: &mut [f32]);
    /// `x = LayerNorm(x + y)` over `rows` rows of `D`.
    fn add_norm(x: &mut [f32], y: &[f32], rows: usize, g: &[f32], b: &[f32]);
}

struct Portable;

impl Kernels for Portable {
    #[inline(always)]
    fn gemm(x: &[f32], rows: usize, w: &Dense, bias: &[f32], out: &mut [f32], relu: bool) {
        gemm_portable(x, rows, w, bias, out, relu)
    }
    #[inline(always)]
    fn attention(qkv: &[f32], n: usize, att: &mut [f32]) {
        attention_portable(qkv, n, att)
    }
    #[inline(always)]
    fn add_norm(x: &mut [f32], y: &[f32], rows: usize, g: &[f32], b: &[f32]) {
        add_norm_portable(x, y, rows, g, b)
    }
}

#[inline(always)]
fn gemm_portable(x: &[f32], rows: usize, w: &Dense, bias: &[f32], out: &mut [f32], relu: bool) {
    let (k, n) = (w.k, w.n);
    for r in 0..rows {
        let o = &mut out[r * n..(r + 1) * n];
        o.copy_from_slice(&bias[..n]);
        let xr = &x[r * k..(r + 1) * k];
        for (i, &xv) in xr.iter().enumerate() {
            let wr = &w.wt[i * n..(i + 1) * n];
            for (a, &wv) in o.iter_mut().zip(wr) {
                *a += xv * wv;
            }
        }
        if relu {
            for a in o.iter_mut() {
                *a = a.max(0.0);
            }
        }
    }
}

#[inline(always)]
fn attention_portable(qkv: &[f32], n: usize, att: &mut [f32]) {
    let scale = 1.0 / (DH as f32).sqrt();
    let mut w = [0.0f32; MAX_OBJECTS];
    for h in 0..HEADS {
        for i in 0..n {
            let q = &qkv[i * QKV + h * DH..i * QKV + h * DH + DH];
            let mut mx = f32::NEG_INFINITY;
            for (j, wj) in w.iter_mut().enumerate().take(n) {
                let k = &qkv[j * QKV + D + h * DH..j * QKV + D + h * DH + DH];
                let s: f32 = q.iter().zip(k).map(|(a, b)| a * b).sum::<f32>() * scale;
                *wj = s;
                mx = mx.max(s);
            }
            let mut sum = 0.0;
            for wj in w.iter_mut().take(n) {
                *wj = (*wj - mx).exp();
                sum += *wj;
            }
            let inv = 1.0 / sum;
            let o = &mut att[i * D + h * DH..i * D + h * DH + DH];
            o.fill(0.0);
            for (j, wj) in w.iter().enumerate().take(n) {
                let v = &qkv[j * QKV + 2 * D + h * DH..j * QKV + 2 * D + h * DH + DH];
                let c = wj * inv;
                for (a, b) in o.iter_mut().zip(v) {
                    *a += c * b;
                }
            }
        }
    }
}

/// `x = LayerNorm(x + y)` over rows of `D` (PyTorch's biased variance, eps 1e-5).
#[inline(always)]
fn add_norm_portable(x: &mut [f32], y: &[f32], rows: usize, g: &[f32], b: &[f32]) {
    for r in 0..rows {
        let xr = &mut x[r * D..(r + 1) * D];
        let yr = &y[r * D..(r + 1) * D];
        let mut sum = 0.0f32;
        for (a, &c) in xr.iter_mut().zip(yr) {
            *a += c;
            sum += *a;
        }
        let mean = sum / D as f32;
        let mut var = 0.0f32;
        for a in xr.iter() {
            let d = a - mean;
            var += d * d;
        }
        let inv = 1.0 / (var / D as f32 + 1e-5).sqrt();
        for ((a, &gg), &bb) in xr.iter_mut().zip(g).zip(b) {
            *a = (*a - mean) * inv * gg + bb;
        }
    }
}

#[inline(always)]
fn token_tile<K: Kernels>(net: &TokenNet, x: &TokenInputs, tile: Tile, s: &mut Scratch) {
    let Tile {
        bi,
        objs,
        m0,
        t,
        out,
    } = tile;
    let n = objs.len();
    let rows = t * n;
    // First token layer: relu(pre[object] + act[motion]).
    {
        let dst = if net.mix.is_some() {
            &mut s.y
        } else {
            &mut s.x
        };
        for mi in 0..t {
            let a = &x.act[(m0 + mi) * D..(m0 + mi + 1) * D];
            for (j, &o) in objs.iter().enumerate() {
                let p = &x.pre[(bi * MAX_OBJECTS + o) * D..(bi * MAX_OBJECTS + o + 1) * D];
                let r = &mut dst[(mi * n + j) * D..(mi * n + j + 1) * D];
                for ((d, &pv), &av) in r.iter_mut().zip(p).zip(a) {
                    *d = (pv + av).max(0.0);
                }
            }
        }
    }
    if let (Some(mix), Some(term)) = (&net.mix, x.mix) {
        K::gemm(&s.y, rows, mix, &term[bi * D..(bi + 1) * D], &mut s.x, true);
    }
    for l in &net.layers {
        K::gemm(&s.x, rows, &l.qkv, &l.qkv.b, &mut s.qkv, false);
        for mi in 0..t {
            K::attention(
                &s.qkv[mi * n * QKV..(mi + 1) * n * QKV],
                n,
                &mut s.att[mi * n * D..(mi + 1) * n * D],
            );
        }
        K::gemm(&s.att, rows, &l.out, &l.out.b, &mut s.y, false);
        K::add_norm(&mut s.x, &s.y, rows, &l.norm1.0, &l.norm1.1);
        K::gemm(&s.x, rows, &l.ff1, &l.ff1.b, &mut s.ff, true);
        K::gemm(&s.ff, rows, &l.ff2, &l.ff2.b, &mut s.y, false);
        K::add_norm(&mut s.x, &s.y, rows, &l.norm2.0, &l.norm2.1);
    }
    // Masked mean over the present objects, then the head.
    let h = net.head.n;
    let inv = 1.0 / n as f32;
    for mi in 0..t {
        let mut pooled = [0.0f32; D];
        for j in 0..n {
            let r = &s.x[(mi * n + j) * D..(mi * n + j + 1) * D];
            for (p, &v) in pooled.iter_mut().zip(r) {
                *p += v;
            }
        }
        for p in pooled.iter_mut() {
            *p *= inv;
        }
        for (c, q) in out[mi * h..(mi + 1) * h].iter_mut().enumerate() {
            let mut acc = net.head.b[c];
            for (d, &p) in pooled.iter().enumerate() {
                acc += p * net.head.wt[d * h + c];
            }
            *q = acc;
        }
    }
}

#[inline(always)]
fn flat_tile<K: Kernels>(net: &FlatNet, x: &FlatInputs, tile: Tile, s: &mut Scratch) {
    let Tile { bi, m0, t, out, .. } = tile;
    let p = &x.pre[bi * HIDDEN..(bi + 1) * HIDDEN];
    for mi in 0..t {
        let a = &x.act[(m0 + mi) * HIDDEN..(m0 + mi + 1) * HIDDEN];
        let r = &mut s.x[mi * HIDDEN..(mi + 1) * HIDDEN];
        for ((d, &pv), &av) in r.iter_mut().zip(p).zip(a) {
            *d = (pv + av).max(0.0);
        }
    }
    K::gemm(&s.x, t, &net.fc2, &net.fc2.b, &mut s.ff, true);
    let h = net.head.n;
    for mi in 0..t {
        let r = &s.ff[mi * HIDDEN..(mi + 1) * HIDDEN];
        for (c, q) in out[mi * h..(mi + 1) * h].iter_mut().enumerate() {
            let mut acc = net.head.b[c];
            for (d, &v) in r.iter().enumerate() {
                acc += v * net.head.wt[d * h + c];
            }
            *q = acc;
        }
    }
}

#[cfg(target_arch = "x86_64")]
// Index loops on purpose: iterator adapters (`skip`, `take`) were not
// inlined into these `target_feature` functions (measured: a call per
// element, a quarter of the attention's time).
#[allow(clippy::needless_range_loop)]
mod avx2 {
    //! The AVX2/FMA kernels. Every function here requires a CPU with AVX2
    //! and FMA (callers check with [`super::Isa::detect`]).

    use std::arch::x86_64::*;

    use super::*;

    struct Avx2;

    impl Kernels for Avx2 {
        #[inline(always)]
        fn gemm(x: &[f32], rows: usize, w: &Dense, bias: &[f32], out: &mut [f32], relu: bool) {
            // SAFETY: only reached from the `target_feature` entry points below.
            unsafe { gemm(x, rows, w, bias, out, relu) }
        }
        #[inline(always)]
        fn attention(qkv: &[f32], n: usize, att: &mut [f32]) {
            // SAFETY: as above.
            unsafe { attention(qkv, n, att) }
        }
        #[inline(always)]
        fn add_norm(x: &mut [f32], y: &[f32], rows: usize, g: &[f32], b: &[f32]) {
            // SAFETY: as above.
            unsafe { add_norm(x, y, rows, g, b) }
        }
    }

    /// [`Tiled::tile`] with the AVX2 kernels.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn tile<X, N: Tiled<X>>(net: &N, x: &X, tile: Tile, s: &mut Scratch) {
        net.tile::<Avx2>(x, tile, s)
    }

    /// `out = act(bias + x W)` in register blocks of [`ROWS`] rows x 16
    /// columns, column block outer so the `k x 16` weight block stays in
    /// L1 while every row block passes over it. The shapes the networks
    /// use are compiled with constant `k` and `n` (fully unrolled).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn gemm(x: &[f32], rows: usize, w: &Dense, bias: &[f32], out: &mut [f32], relu: bool) {
        let (k, n) = (w.k, w.n);
        assert!(n % 16 == 0 && bias.len() >= n);
        assert!(x.len() >= rows * k && out.len() >= rows * n && w.wt.len() == k * n);
        let (xp, wp, bp, op) = (x.as_ptr(), w.wt.as_ptr(), bias.as_ptr(), out.as_mut_ptr());
        match (k, n) {
            (32, 96) => gemm_kn::<32, 96>(xp, rows, wp, bp, op, relu),
            (32, 64) => gemm_kn::<32, 64>(xp, rows, wp, bp, op, relu),
            (32, 32) => gemm_kn::<32, 32>(xp, rows, wp, bp, op, relu),
            (64, 32) => gemm_kn::<64, 32>(xp, rows, wp, bp, op, relu),
            (64, 64) => gemm_kn::<64, 64>(xp, rows, wp, bp, op, relu),
            _ => {
                // Any other shape: the portable loops (not used by the networks).
                super::gemm_portable(x, rows, w, bias, out, relu)
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn gemm_kn<const K: usize, const N: usize>(
        x: *const f32,
        rows: usize,
        w: *const f32,
        b: *const f32,
        o: *mut f32,
        relu: bool,
    ) {
        if relu {
            gemm_knr::<K, N, true>(x, rows, w, b, o)
        } else {
            gemm_knr::<K, N, false>(x, rows, w, b, o)
        }
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn gemm_knr<const K: usize, const N: usize, const RELU: bool>(
        x: *const f32,
        rows: usize,
        w: *const f32,
        b: *const f32,
        o: *mut f32,
    ) {
        let mut cb = 0;
        while cb < N {
            let mut r = 0;
            while r + ROWS <= rows {
                block::<ROWS, K, N, RELU>(x.add(r * K), w.add(cb), b.add(cb), o.add(r * N + cb));
                r += ROWS;
            }
            let (xr, orr) = (x.add(r * K), o.add(r * N + cb));
            match rows - r {
                0 => {}
                1 => block::<1, K, N, RELU>(xr, w.add(cb), b.add(cb), orr),
                2 => block::<2, K, N, RELU>(xr, w.add(cb), b.add(cb), orr),
                3 => block::<3, K, N, RELU>(xr, w.add(cb), b.add(cb), orr),
                _ => block::<4, K, N, RELU>(xr, w.add(cb), b.add(cb), orr),
            }
            cb += 16;
        }
    }

    /// Rows per register block: 5 x 16 columns is 10 accumulators, 2 weight
    /// vectors and the broadcasts (with 6 rows the compiler spilled one
    /// accumulator every step; 5 measured the same speed, with room).
    const ROWS: usize = 5;

    /// `R` rows (stride `K`) times the `K x 16` weight block at `w` (row
    /// stride `N`), plus the bias at `b`, into `o` (row stride `N`).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn block<const R: usize, const K: usize, const N: usize, const RELU: bool>(
        x: *const f32,
        w: *const f32,
        b: *const f32,
        o: *mut f32,
    ) {
        let b0 = _mm256_loadu_ps(b);
        let b1 = _mm256_loadu_ps(b.add(8));
        let mut acc = [[b0, b1]; R];
        for i in 0..K {
            let w0 = _mm256_loadu_ps(w.add(i * N));
            let w1 = _mm256_loadu_ps(w.add(i * N + 8));
            for (r, a) in acc.iter_mut().enumerate() {
                let v = _mm256_broadcast_ss(&*x.add(r * K + i));
                a[0] = _mm256_fmadd_ps(v, w0, a[0]);
                a[1] = _mm256_fmadd_ps(v, w1, a[1]);
            }
        }
        for (r, a) in acc.iter().enumerate() {
            let (mut v0, mut v1) = (a[0], a[1]);
            if RELU {
                let zero = _mm256_setzero_ps();
                v0 = _mm256_max_ps(v0, zero);
                v1 = _mm256_max_ps(v1, zero);
            }
            _mm256_storeu_ps(o.add(r * N), v0);
            _mm256_storeu_ps(o.add(r * N + 8), v1);
        }
    }

    /// `x = LayerNorm(x + y)` over rows of `D = 32` (four vectors a row).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn add_norm(x: &mut [f32], y: &[f32], rows: usize, g: &[f32], b: &[f32]) {
        assert!(x.len() >= rows * D && y.len() >= rows * D && g.len() == D && b.len() == D);
        let (gp, bp) = (g.as_ptr(), b.as_ptr());
        let gv = [
            _mm256_loadu_ps(gp),
            _mm256_loadu_ps(gp.add(8)),
            _mm256_loadu_ps(gp.add(16)),
            _mm256_loadu_ps(gp.add(24)),
        ];
        let bv = [
            _mm256_loadu_ps(bp),
            _mm256_loadu_ps(bp.add(8)),
            _mm256_loadu_ps(bp.add(16)),
            _mm256_loadu_ps(bp.add(24)),
        ];
        let inv_d = 1.0 / D as f32;
        for r in 0..rows {
            let xp = x.as_mut_ptr().add(r * D);
            let yp = y.as_ptr().add(r * D);
            let mut v = [_mm256_setzero_ps(); 4];
            for c in 0..4 {
                v[c] = _mm256_add_ps(
                    _mm256_loadu_ps(xp.add(8 * c)),
                    _mm256_loadu_ps(yp.add(8 * c)),
                );
            }
            let s = _mm256_add_ps(_mm256_add_ps(v[0], v[1]), _mm256_add_ps(v[2], v[3]));
            let mean = _mm256_set1_ps(hsum(s) * inv_d);
            let mut d = [_mm256_setzero_ps(); 4];
            for c in 0..4 {
                d[c] = _mm256_sub_ps(v[c], mean);
            }
            let q = _mm256_fmadd_ps(
                d[0],
                d[0],
                _mm256_fmadd_ps(
                    d[1],
                    d[1],
                    _mm256_fmadd_ps(d[2], d[2], _mm256_mul_ps(d[3], d[3])),
                ),
            );
            let inv = _mm256_set1_ps(1.0 / (hsum(q) * inv_d + 1e-5).sqrt());
            for c in 0..4 {
                let t = _mm256_mul_ps(d[c], inv);
                _mm256_storeu_ps(xp.add(8 * c), _mm256_fmadd_ps(t, gv[c], bv[c]));
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn gemm_entry(
        x: &[f32],
        rows: usize,
        w: &Dense,
        bias: &[f32],
        out: &mut [f32],
        relu: bool,
    ) {
        gemm(x, rows, w, bias, out, relu)
    }

    /// `exp(x)` lane by lane for `x <= 0` (Cephes' single-precision
    /// polynomial, about 1 ulp; inputs below -87 give 0).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub(super) unsafe fn exp_nonpositive(x: __m256) -> __m256 {
        let lo = _mm256_set1_ps(-87.0);
        let under = _mm256_cmp_ps(x, lo, _CMP_LT_OQ);
        let x = _mm256_max_ps(x, lo);
        let log2e = _mm256_set1_ps(std::f32::consts::LOG2_E);
        let fx = _mm256_round_ps(
            _mm256_mul_ps(x, log2e),
            _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC,
        );
        let x = _mm256_fnmadd_ps(fx, _mm256_set1_ps(0.693_359_4), x);
        let x = _mm256_fnmadd_ps(fx, _mm256_set1_ps(-2.121_944_4e-4), x);
        let mut y = _mm256_set1_ps(1.987_569_1e-4);
        y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(1.398_199_9e-3));
        y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(8.333_452e-3));
        y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(4.166_579_6e-2));
        y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(1.666_666_5e-1));
        y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(0.5));
        let x2 = _mm256_mul_ps(x, x);
        y = _mm256_fmadd_ps(y, x2, _mm256_add_ps(x, _mm256_set1_ps(1.0)));
        let e = _mm256_slli_epi32(
            _mm256_add_epi32(_mm256_cvtps_epi32(fx), _mm256_set1_epi32(127)),
            23,
        );
        let r = _mm256_mul_ps(y, _mm256_castsi256_ps(e));
        _mm256_andnot_ps(under, r)
    }

    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn hsum(v: __m256) -> f32 {
        let m = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let m = _mm_add_ps(m, _mm_movehl_ps(m, m));
        let m = _mm_add_ss(m, _mm_shuffle_ps(m, m, 1));
        _mm_cvtss_f32(m)
    }

    /// Transposes an 8 x 8 block held as 8 row vectors.
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn transpose8(r: [__m256; 8]) -> [__m256; 8] {
        let t0 = _mm256_unpacklo_ps(r[0], r[1]);
        let t1 = _mm256_unpackhi_ps(r[0], r[1]);
        let t2 = _mm256_unpacklo_ps(r[2], r[3]);
        let t3 = _mm256_unpackhi_ps(r[2], r[3]);
        let t4 = _mm256_unpacklo_ps(r[4], r[5]);
        let t5 = _mm256_unpackhi_ps(r[4], r[5]);
        let t6 = _mm256_unpacklo_ps(r[6], r[7]);
        let t7 = _mm256_unpackhi_ps(r[6], r[7]);
        let u0 = _mm256_shuffle_ps(t0, t2, 0x44);
        let u1 = _mm256_shuffle_ps(t0, t2, 0xEE);
        let u2 = _mm256_shuffle_ps(t1, t3, 0x44);
        let u3 = _mm256_shuffle_ps(t1, t3, 0xEE);
        let u4 = _mm256_shuffle_ps(t4, t6, 0x44);
        let u5 = _mm256_shuffle_ps(t4, t6, 0xEE);
        let u6 = _mm256_shuffle_ps(t5, t7, 0x44);
        let u7 = _mm256_shuffle_ps(t5, t7, 0xEE);
        [
            _mm256_permute2f128_ps(u0, u4, 0x20),
            _mm256_permute2f128_ps(u1, u5, 0x20),
            _mm256_permute2f128_ps(u2, u6, 0x20),
            _mm256_permute2f128_ps(u3, u7, 0x20),
            _mm256_permute2f128_ps(u0, u4, 0x31),
            _mm256_permute2f128_ps(u1, u5, 0x31),
            _mm256_permute2f128_ps(u2, u6, 0x31),
            _mm256_permute2f128_ps(u3, u7, 0x31),
        ]
    }

    /// Attention of one set of `n <= 8` tokens with the queries across the
    /// lanes: per head, the (transposed) queries give one score vector per
    /// key (`n` x 8 broadcast FMAs), the softmax over keys is lane-wise
    /// (vertical max and sum, one vectorised exponential per key), and the
    /// weighted values are accumulated transposed and transposed back.
    /// Lanes past `n` carry zeros and are never stored.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn attention(qkv: &[f32], n: usize, att: &mut [f32]) {
        assert!((1..=8).contains(&n) && qkv.len() >= n * QKV && att.len() >= n * D);
        let scale = _mm256_set1_ps(1.0 / (DH as f32).sqrt());
        let p = qkv.as_ptr();
        let zero = _mm256_setzero_ps();
        for h in 0..HEADS {
            // qt[d]: lane i = query i's component d, scaled.
            let mut rows = [zero; 8];
            for i in 0..n {
                rows[i] = _mm256_mul_ps(_mm256_loadu_ps(p.add(i * QKV + h * DH)), scale);
            }
            let qt = transpose8(rows);
            // s[j]: lane i = score of query i against key j.
            let mut s = [zero; 8];
            for j in 0..n {
                let k = p.add(j * QKV + D + h * DH);
                let mut a = _mm256_mul_ps(qt[0], _mm256_broadcast_ss(&*k));
                for d in 1..DH {
                    a = _mm256_fmadd_ps(qt[d], _mm256_broadcast_ss(&*k.add(d)), a);
                }
                s[j] = a;
            }
            let mut mx = s[0];
            for j in 1..n {
                mx = _mm256_max_ps(mx, s[j]);
            }
            let mut sum = zero;
            for j in 0..n {
                s[j] = exp_nonpositive(_mm256_sub_ps(s[j], mx));
                sum = _mm256_add_ps(sum, s[j]);
            }
            let inv = _mm256_div_ps(_mm256_set1_ps(1.0), sum);
            // ot[d]: lane i = output component d of query i.
            let mut ot = [zero; 8];
            for j in 0..n {
                let w = _mm256_mul_ps(s[j], inv);
                let v = p.add(j * QKV + 2 * D + h * DH);
                for d in 0..DH {
                    ot[d] = _mm256_fmadd_ps(w, _mm256_broadcast_ss(&*v.add(d)), ot[d]);
                }
            }
            let out = transpose8(ot);
            for i in 0..n {
                _mm256_storeu_ps(att.as_mut_ptr().add(i * D + h * DH), out[i]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vector_exp_matches_std() {
        #[cfg(target_arch = "x86_64")]
        if Isa::detect() == Isa::Avx2Fma {
            use std::arch::x86_64::*;
            let xs: Vec<f32> = (0..2000).map(|i| -(i as f32) * 0.05).collect();
            for c in xs.chunks(8) {
                let mut a = [0.0f32; 8];
                a[..c.len()].copy_from_slice(c);
                let mut o = [0.0f32; 8];
                // SAFETY: AVX2 and FMA checked above.
                unsafe {
                    let v = avx2::exp_nonpositive(_mm256_loadu_ps(a.as_ptr()));
                    _mm256_storeu_ps(o.as_mut_ptr(), v);
                }
                for (x, y) in a.iter().zip(o) {
                    let want = x.exp();
                    assert!(
                        (y - want).abs() <= 4e-7 * want.max(1e-30),
                        "{x}: {y} vs {want}"
                    );
                }
            }
        }
    }
}
