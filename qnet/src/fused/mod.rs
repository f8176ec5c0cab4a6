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
//! * With AVX-512 (and with the bf16 option, whose products run on AMX) the
//!   token networks run feature-major (`columns`): a vector holds one
//!   feature of one object for 16 motions, so attention, layer norm and
//!   pooling are vertical arithmetic and the matrix products broadcast
//!   weights into whole token vectors. Elsewhere (the flat networks,
//!   AVX2/FMA, portable loops) activations are row-major: register-blocked
//!   products (AVX-512 12 rows x 32 columns, AVX2 5 x 16), attention over
//!   the (at most 8) objects with the queries across the lanes of a vector,
//!   and a vectorised exponential.
//! * With AVX-512 the heightmap encoder's forward pass is fused too
//!   ([`conv`]), for evaluation without gradients.
//!
//! Results agree with the libtorch path to float rounding (tested to 1e-5),
//! except with [`Isa::AmxBf16`], the reduced-precision option: its matrix
//! products round inputs and weights to bf16 (AMX tiles, fp32 sums).
//! Work is split over at most `threads` scoped threads (fewer for small
//! calls) by observation and motion range; the call blocks until all are
//! done. Nothing here allocates per token; each thread has its own scratch.

use std::sync::OnceLock;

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
/// Motions per unit of work handed to a thread (a multiple of 16, the
/// motions of one vector in the feature-major kernels).
const MOTIONS_PER_ITEM: usize = 48;
const _: () = assert!(MOTIONS_PER_ITEM.is_multiple_of(16));
/// Tokens the per-thread scratch holds: a row-major tile or a
/// feature-major one (`columns::MAX_COLS` vectors of 16).
const SCRATCH_TOKENS: usize = 160;
#[cfg(target_arch = "x86_64")]
const _: () = assert!(
    SCRATCH_TOKENS >= TILE_TOKENS
        && SCRATCH_TOKENS >= columns::MAX_COLS * 16
        // The bf16 pair tiles of a 64-input product: 2 x MAX_COLS tiles of 512.
        && 64 * SCRATCH_TOKENS >= 2 * columns::MAX_COLS * 512
);
/// Work (multiply-adds) below which one more thread does not pay: starting
/// a thread, and sharing the cores with libtorch's OpenMP workers that spin
/// after each operator, cost more than small calls gain (measured: a
/// `fusion-lite` action choice, 3 M multiply-adds, took 2.1 ms on
/// one thread and 4.8 ms on two; a `fusion` one, 210 M, 11.6 and 10.2 ms).
const MACS_PER_THREAD: usize = 25_000_000;

/// The instruction set the kernels use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512F with AVX2 and FMA (x86-64, detected at run time): fp32.
    Avx512,
    /// AVX2 and FMA (x86-64, detected at run time): fp32.
    Avx2Fma,
    /// Plain Rust loops (any CPU): fp32.
    Portable,
    /// The AVX-512 kernels with the matrix products in bf16 on AMX tiles
    /// (fp32 accumulation): the reduced-precision option, never detected,
    /// only chosen by configuration ([`Isa::amx_bf16`]). Its error is
    /// bounded as tested in `qnet/tests/fused.rs`, not 1e-5.
    AmxBf16,
}

impl Isa {
    /// The fastest exact (fp32) instruction set this CPU supports.
    pub fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            let avx2 = is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
            if avx2 && is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if avx2 {
                return Isa::Avx2Fma;
            }
        }
        Isa::Portable
    }

    /// [`Isa::AmxBf16`] where the CPU has AMX-BF16 and AVX-512-BF16 and the
    /// kernel grants this process the tile state (asked once per process).
    pub fn amx_bf16() -> Option<Isa> {
        #[cfg(target_arch = "x86_64")]
        if amx::available() {
            return Some(Isa::AmxBf16);
        }
        None
    }

    /// Whether this CPU can run the kernels of `self`.
    pub fn supported(self) -> bool {
        match self {
            Isa::Portable => true,
            Isa::Avx2Fma => Isa::detect() != Isa::Portable,
            Isa::Avx512 => Isa::detect() == Isa::Avx512,
            Isa::AmxBf16 => Isa::amx_bf16().is_some(),
        }
    }

    /// Whether results equal the libtorch path to float rounding (fp32).
    pub fn exact(self) -> bool {
        self != Isa::AmxBf16
    }
}

/// A dense layer stored for the kernels: `wt` is `k x n` (the transpose of
/// PyTorch's `n x k` weight), `b` has `n` entries. The bf16 copies the AMX
/// products read ([`Dense::bf16_tiles`], [`Dense::bf16_rows`]) are made on
/// first use, so the fp32 kernels never pay for them.
#[derive(Clone, Debug)]
pub struct Dense {
    pub k: usize,
    pub n: usize,
    pub wt: Vec<f32>,
    pub b: Vec<f32>,
    bf16_tiles: OnceLock<Vec<u16>>,
    bf16_rows: OnceLock<Vec<u16>>,
}

impl Dense {
    /// A layer from `wt` (`k x n`) and `b` (`n`).
    pub fn new(k: usize, n: usize, wt: Vec<f32>, b: Vec<f32>) -> Dense {
        assert_eq!(wt.len(), k * n, "weight shape");
        assert_eq!(b.len(), n, "bias shape");
        Dense {
            k,
            n,
            wt,
            b,
            bf16_tiles: OnceLock::new(),
            bf16_rows: OnceLock::new(),
        }
    }

    /// The weights rounded to bf16 in the row-major AMX product's tile
    /// order ([`pack_bf16`]); empty where the shape does not suit (`k` a
    /// multiple of 32, `n` of 16), and such layers run in fp32.
    pub fn bf16_tiles(&self) -> &[u16] {
        self.bf16_tiles
            .get_or_init(|| pack_bf16(&self.wt, self.k, self.n))
    }

    /// The weights rounded to bf16 in PyTorch's `n x k` order (the
    /// feature-major AMX product's weight tiles); empty where
    /// [`Dense::bf16_tiles`] is.
    pub fn bf16_rows(&self) -> &[u16] {
        self.bf16_rows.get_or_init(|| {
            let (k, n) = (self.k, self.n);
            if !k.is_multiple_of(32) || !n.is_multiple_of(16) || k == 0 || n == 0 {
                return Vec::new();
            }
            (0..n * k)
                .map(|i| bf16(self.wt[(i % k) * n + i / k]))
                .collect()
        })
    }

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
            Some(b) => b.to_vec(),
            None => vec![0.0; n],
        };
        Dense::new(k, n, wt, b)
    }
}

/// `x` rounded to bf16 (to nearest, ties to even, as `VCVTNE2PS2BF16`
/// does; a NaN stays a NaN), as its 16 bits.
pub fn bf16(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// `wt` (`k x n`) in bf16 in the order `TDPBF16PS` reads a weight tile: for
/// each 32-row chunk and each 16-column block, 16 rows of 16 (even row,
/// odd row) pairs, 64 bytes a row. Empty unless `k` is a multiple of 32 and
/// `n` one of 16.
pub fn pack_bf16(wt: &[f32], k: usize, n: usize) -> Vec<u16> {
    if !k.is_multiple_of(32) || !n.is_multiple_of(16) || k == 0 || n == 0 {
        return Vec::new();
    }
    let nb = n / 16;
    let mut data = vec![0u16; k * n];
    for kc in 0..k / 32 {
        for c in 0..nb {
            let base = (kc * nb + c) * 512;
            for r in 0..16 {
                for j in 0..16 {
                    for p in 0..2 {
                        let v = wt[(kc * 32 + 2 * r + p) * n + c * 16 + j];
                        data[base + r * 32 + j * 2 + p] = bf16(v);
                    }
                }
            }
        }
    }
    data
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
        let threads = self.threads_for(x, x.m, threads);
        // AVX-512 and the bf16 option run the feature-major kernels, which
        // read the action part transposed.
        let columns = Columns::of(isa, x.act, x.m);
        let item = |bi: usize, m0: usize, m1: usize, out: &mut [f32], s: &mut Scratch| {
            self.score_motions(x, &columns, isa, bi, m0, m1, out, s)
        };
        run_items(x.b, x.m, self.heads(), reduce, threads, item)
    }

    /// Scores `k` chosen motions of each observation, `b x k x H`:
    /// `chosen[bi * k + j]` is the `j`-th motion (a row of `x.act`) of
    /// observation `bi`. Each Q-value is the one [`TokenNet::score`] gives
    /// that motion with the same `isa` (the same arithmetic per token).
    /// Panics on inconsistent shapes or an index past `x.m`.
    pub fn score_chosen(
        &self,
        x: &TokenInputs,
        chosen: &[usize],
        k: usize,
        isa: Isa,
        threads: usize,
    ) -> Vec<f32> {
        self.check(x);
        let act = chosen_rows(x.act, D, x.m, chosen, x.b * k);
        let threads = self.threads_for(x, k, threads);
        let item = |bi: usize, m0: usize, m1: usize, out: &mut [f32], s: &mut Scratch| {
            // Observation `bi` alone, with its own `k` motions.
            let xi = TokenInputs {
                act: &act[bi * k * D..(bi + 1) * k * D],
                m: k,
                ..*x
            };
            let columns = Columns::of(isa, xi.act, k);
            self.score_motions(&xi, &columns, isa, bi, m0, m1, out, s)
        };
        run_items(x.b, k, self.heads(), Reduce::All, threads, item)
    }

    /// At most `threads`, fewer where `m` motions per observation are too
    /// little work ([`MACS_PER_THREAD`]).
    fn threads_for(&self, x: &TokenInputs, m: usize, threads: usize) -> usize {
        let tokens: usize = x.mask.iter().filter(|m| **m).count() * m;
        let per_token = D * D + self.layers.len() * (QKV * D + D * D + 2 * FF * D);
        threads.min((tokens * per_token / MACS_PER_THREAD).max(1))
    }

    /// Motions `m0..m1` of observation `bi` into `out` (`(m1 - m0) x H`).
    #[allow(clippy::too_many_arguments)]
    fn score_motions(
        &self,
        x: &TokenInputs,
        columns: &Columns,
        isa: Isa,
        bi: usize,
        m0: usize,
        m1: usize,
        out: &mut [f32],
        s: &mut Scratch,
    ) {
        let objs: Vec<usize> = (0..MAX_OBJECTS)
            .filter(|&o| x.mask[bi * MAX_OBJECTS + o])
            .collect();
        if objs.is_empty() {
            // No token: the pooled vector is zero (the libtorch path
            // never sees this, batches refuse observations without objects).
            for q in out.chunks_mut(self.heads()) {
                q.copy_from_slice(&self.head.b);
            }
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if let Some(act) = &columns.0 {
            // SAFETY: `Isa::Avx512` is only chosen on CPUs with AVX-512F,
            // AVX2 and FMA, `Isa::AmxBf16` where AMX is granted too;
            // `m0` is a multiple of 16 (`MOTIONS_PER_ITEM`).
            unsafe {
                if isa == Isa::AmxBf16 {
                    amx::token_item(self, x, act, bi, &objs, m0, m1, out, s)
                } else {
                    columns::token_item::<columns::Fp32>(self, x, act, bi, &objs, m0, m1, out, s)
                }
            };
            return;
        }
        let _ = columns;
        let per_tile = (TILE_TOKENS / objs.len()).max(1);
        let tile = Tile::motions(bi, &objs, m0..m1, out);
        score_item(self, x, tile, per_tile, s, isa);
    }
}

/// The action part transposed for the feature-major kernels, where `isa`
/// runs them (AVX-512 and the bf16 option); empty elsewhere.
struct Columns(#[cfg(target_arch = "x86_64")] Option<columns::ActColumns>);

impl Columns {
    fn of(isa: Isa, act: &[f32], m: usize) -> Self {
        #[cfg(target_arch = "x86_64")]
        return Columns(
            matches!(isa, Isa::Avx512 | Isa::AmxBf16).then(|| columns::ActColumns::new(act, m)),
        );
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (isa, act, m);
            Columns()
        }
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

    /// Scores `k` chosen motions of each observation, `b x k x H`, as
    /// [`TokenNet::score_chosen`] does for the token networks.
    pub fn score_chosen(
        &self,
        x: &FlatInputs,
        chosen: &[usize],
        k: usize,
        isa: Isa,
        threads: usize,
    ) -> Vec<f32> {
        assert_eq!(x.pre.len(), x.b * HIDDEN, "pre shape");
        assert_eq!(x.act.len(), x.m * HIDDEN, "act shape");
        let act = chosen_rows(x.act, HIDDEN, x.m, chosen, x.b * k);
        let macs = x.b * k * HIDDEN * (2 * HIDDEN + self.heads());
        let threads = threads.min((macs / MACS_PER_THREAD).max(1));
        let item = |bi: usize, m0: usize, m1: usize, out: &mut [f32], s: &mut Scratch| {
            let xi = FlatInputs {
                act: &act[bi * k * HIDDEN..(bi + 1) * k * HIDDEN],
                m: k,
                ..*x
            };
            let tile = Tile::motions(bi, &[], m0..m1, out);
            score_item(self, &xi, tile, TILE_TOKENS, s, isa);
        };
        run_items(x.b, k, self.heads(), Reduce::All, threads, item)
    }
}

/// The rows of `act` (`m` rows of `width`) that `chosen` names, in its
/// order: the action parts of `score_chosen`. Panics unless `chosen` has
/// `n` entries, each below `m`.
fn chosen_rows(act: &[f32], width: usize, m: usize, chosen: &[usize], n: usize) -> Vec<f32> {
    assert_eq!(chosen.len(), n, "chosen shape");
    assert!(chosen.iter().all(|&c| c < m), "chosen motion out of range");
    chosen
        .iter()
        .flat_map(|&c| &act[c * width..(c + 1) * width])
        .copied()
        .collect()
}

/// Per-thread scratch, sized for one tile.
struct Scratch {
    x: Vec<f32>,
    qkv: Vec<f32>,
    att: Vec<f32>,
    ff: Vec<f32>,
    y: Vec<f32>,
    /// A feature-major tile's input in bf16 pairs (AMX): up to 64 input
    /// features x `columns::MAX_COLS` columns of 16.
    bf: Vec<u16>,
}

impl Scratch {
    fn new() -> Self {
        Self {
            x: vec![0.0; SCRATCH_TOKENS * D.max(HIDDEN)],
            qkv: vec![0.0; SCRATCH_TOKENS * QKV],
            att: vec![0.0; SCRATCH_TOKENS * D],
            ff: vec![0.0; SCRATCH_TOKENS * FF.max(HIDDEN)],
            y: vec![0.0; SCRATCH_TOKENS * D],
            bf: vec![0; 64 * SCRATCH_TOKENS],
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
            // SAFETY (all three): an `Isa` other than `Portable` is only
            // chosen (by `detect`, `amx_bf16`, or a caller that checked
            // `supported`) on CPUs that have its instructions.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => unsafe { avx2::tile(net, x, tile, s) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { avx512::tile(net, x, tile, s) },
            #[cfg(target_arch = "x86_64")]
            Isa::AmxBf16 => unsafe { amx::tile(net, x, tile, s) },
            _ => net.tile::<Portable>(x, tile, s),
        }
    }
}

/// Times `reps` products of a `rows x k` block with a `k x n` layer (the
/// kernels' inner loop alone, for profiling); returns seconds. Panics if
/// the CPU lacks `isa`.
#[doc(hidden)]
pub fn time_gemm(isa: Isa, rows: usize, k: usize, n: usize, reps: usize) -> f64 {
    assert!(isa.supported(), "this CPU lacks {isa:?}");
    let x: Vec<f32> = (0..rows * k).map(|i| (i % 7) as f32 * 0.1).collect();
    let w = Dense::new(
        k,
        n,
        (0..k * n).map(|i| (i % 5) as f32 * 0.01).collect(),
        vec![0.0; n],
    );
    let mut out = vec![0.0f32; rows.div_ceil(16) * 16 * n];
    let t = std::time::Instant::now();
    for _ in 0..reps {
        match isa {
            // SAFETY: checked above.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => unsafe { avx2::gemm(&x, rows, &w, &w.b, &mut out, false) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { avx512::gemm(&x, rows, &w, &w.b, &mut out, false) },
            #[cfg(target_arch = "x86_64")]
            Isa::AmxBf16 => unsafe { amx::gemm_entry(&x, rows, &w, &w.b, &mut out, false) },
            _ => gemm_portable(&x, rows, &w, &w.b, &mut out, false),
        }
        std::hint::black_box(&mut out);
    }
    t.elapsed().as_secs_f64()
}

/// `impl Kernels for $name` forwarding each kernel to the given
/// `target_feature` functions. Only for the instruction-set modules, whose
/// `tile` entry point (with those features enabled, and called only where
/// the CPU has them) is the one way their kernels are reached.
#[cfg(target_arch = "x86_64")]
macro_rules! forward_kernels {
    ($name:ident, $gemm:path, $attention:path, $add_norm:path) => {
        impl Kernels for $name {
            #[inline(always)]
            fn gemm(x: &[f32], rows: usize, w: &Dense, bias: &[f32], out: &mut [f32], relu: bool) {
                // SAFETY: only reached from the module's `target_feature`
                // entry point, on a CPU with those features.
                unsafe { $gemm(x, rows, w, bias, out, relu) }
            }
            #[inline(always)]
            fn attention(qkv: &[f32], n: usize, att: &mut [f32]) {
                // SAFETY: as above.
                unsafe { $attention(qkv, n, att) }
            }
            #[inline(always)]
            fn add_norm(x: &mut [f32], y: &[f32], rows: usize, g: &[f32], b: &[f32]) {
                // SAFETY: as above.
                unsafe { $add_norm(x, y, rows, g, b) }
            }
        }
    };
}

/// In an instruction-set module with a `gemm_knr::<K, N, RELU>` kernel:
/// `gemm_compiled`, which runs the product for the shapes the networks use
/// (compiled with constant `k`, `n` and ReLU) and returns `false` for any
/// other shape. One list of shapes for every such module.
#[cfg(target_arch = "x86_64")]
macro_rules! compiled_shapes {
    ($features:literal) => {
        /// `gemm_knr` for the networks' shapes; `false` (nothing done) for others.
        #[target_feature(enable = $features)]
        #[inline]
        unsafe fn gemm_compiled(
            x: &[f32],
            rows: usize,
            w: &Dense,
            bias: &[f32],
            out: &mut [f32],
            relu: bool,
        ) -> bool {
            let (xp, wp, bp, op) = (x.as_ptr(), w.wt.as_ptr(), bias.as_ptr(), out.as_mut_ptr());
            match (w.k, w.n) {
                (32, 96) => gemm_kn::<32, 96>(xp, rows, wp, bp, op, relu),
                (32, 64) => gemm_kn::<32, 64>(xp, rows, wp, bp, op, relu),
                (32, 32) => gemm_kn::<32, 32>(xp, rows, wp, bp, op, relu),
                (64, 32) => gemm_kn::<64, 32>(xp, rows, wp, bp, op, relu),
                (64, 64) => gemm_kn::<64, 64>(xp, rows, wp, bp, op, relu),
                _ => return false,
            }
            true
        }

        #[target_feature(enable = $features)]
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
    };
}

/// The kernels whose fast versions need intrinsics.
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

#[cfg(target_arch = "x86_64")]
mod amx;
#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
#[cfg(target_arch = "x86_64")]
mod columns;
#[cfg(target_arch = "x86_64")]
pub mod conv;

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vector_exp_matches_std() {
        #[cfg(target_arch = "x86_64")]
        if Isa::detect() != Isa::Portable {
            use std::arch::x86_64::*;
            let xs: Vec<f32> = (0..2000).map(|i| -(i as f32) * 0.05).collect();
            // `exp` on `LANES` inputs at a time, every result within 4e-7 of std's.
            fn check<const LANES: usize>(
                xs: &[f32],
                name: &str,
                exp: impl Fn(&[f32; LANES]) -> [f32; LANES],
            ) {
                for c in xs.chunks(LANES) {
                    let mut a = [0.0f32; LANES];
                    a[..c.len()].copy_from_slice(c);
                    for (x, y) in a.iter().zip(exp(&a)) {
                        let want = x.exp();
                        assert!(
                            (y - want).abs() <= 4e-7 * want.max(1e-30),
                            "{name} {x}: {y} vs {want}"
                        );
                    }
                }
            }
            check::<8>(&xs, "AVX2", |a| {
                let mut o = [0.0f32; 8];
                // SAFETY: AVX2 and FMA checked above.
                unsafe {
                    _mm256_storeu_ps(
                        o.as_mut_ptr(),
                        avx2::exp_nonpositive(_mm256_loadu_ps(a.as_ptr())),
                    )
                };
                o
            });
            if Isa::detect() == Isa::Avx512 {
                check::<16>(&xs, "AVX-512", |a| {
                    let mut o = [0.0f32; 16];
                    // SAFETY: AVX-512F checked above.
                    unsafe {
                        _mm512_storeu_ps(
                            o.as_mut_ptr(),
                            avx512::exp_nonpositive(_mm512_loadu_ps(a.as_ptr())),
                        )
                    };
                    o
                });
            }
        }
    }

    /// Random inputs in `[-scale, scale)`.
    fn random(rng: &mut impl rand::Rng, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| rng.gen_range(-scale..scale)).collect()
    }

    /// `score_chosen` gives each chosen motion the Q-values `score` gives
    /// it, for both kinds of network and every instruction set this CPU
    /// has (bitwise where the kernels run feature-major, whose lanes are
    /// independent; to float rounding elsewhere).
    #[test]
    fn chosen_motions_score_as_in_the_full_pass() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (b, m, k) = (5, 81, 16);
        let chosen: Vec<usize> = (0..b * k).map(|_| rng.gen_range(0..m)).collect();
        let mut isas = vec![Isa::Portable, Isa::Avx2Fma, Isa::Avx512];
        isas.extend(Isa::amx_bf16());
        for kind in [crate::ModelKind::Fusion, crate::ModelKind::Pose] {
            tch::manual_seed(5);
            let net = crate::QNet::new(
                crate::NetConfig::new(kind, sim::actions::ActionSetKind::Reference),
                tch::Device::Cpu,
            );
            let tn = net.fused_token_net().expect("a token network");
            let pre = random(&mut rng, b * MAX_OBJECTS * D, 1.0);
            let mix = random(&mut rng, b * D, 1.0);
            let act = random(&mut rng, m * D, 1.0);
            let mask: Vec<bool> = (0..b * MAX_OBJECTS)
                .map(|i| i % MAX_OBJECTS <= i / 3)
                .collect();
            let x = TokenInputs {
                b,
                pre: &pre,
                mix: tn.mix.is_some().then_some(&mix[..]),
                mask: &mask,
                act: &act,
                m,
            };
            let h = tn.heads();
            for &isa in isas.iter().filter(|i| i.supported()) {
                let all = tn.score(&x, Reduce::All, isa, 2);
                let got = tn.score_chosen(&x, &chosen, k, isa, 2);
                let exact = matches!(isa, Isa::Avx512 | Isa::AmxBf16);
                for bi in 0..b {
                    for j in 0..k {
                        for c in 0..h {
                            let want = all[(bi * m + chosen[bi * k + j]) * h + c];
                            let g = got[(bi * k + j) * h + c];
                            let tol = if exact {
                                0.0
                            } else {
                                1e-6 * want.abs().max(1.0)
                            };
                            assert!((g - want).abs() <= tol, "{kind} {isa:?}: {g} vs {want}");
                        }
                    }
                }
            }
        }
        let flat = FlatNet {
            fc2: Dense::new(
                HIDDEN,
                HIDDEN,
                random(&mut rng, HIDDEN * HIDDEN, 0.2),
                random(&mut rng, HIDDEN, 0.2),
            ),
            head: Dense::new(HIDDEN, 3, random(&mut rng, HIDDEN * 3, 0.2), vec![0.1; 3]),
        };
        let pre = random(&mut rng, b * HIDDEN, 1.0);
        let act = random(&mut rng, m * HIDDEN, 1.0);
        let x = FlatInputs {
            b,
            pre: &pre,
            act: &act,
            m,
        };
        for &isa in isas.iter().filter(|i| i.supported()) {
            let all = flat.score(&x, Reduce::All, isa, 2);
            let got = flat.score_chosen(&x, &chosen, k, isa, 2);
            for bi in 0..b {
                for j in 0..k {
                    for c in 0..3 {
                        let want = all[(bi * m + chosen[bi * k + j]) * 3 + c];
                        let g = got[(bi * k + j) * 3 + c];
                        assert!(
                            (g - want).abs() <= 1e-6 * want.abs().max(1.0),
                            "flat {isa:?}"
                        );
                    }
                }
            }
        }
    }
}
