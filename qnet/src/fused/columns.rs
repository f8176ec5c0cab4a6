//! The token networks (`fusion`, `pose`) on AVX-512 in feature-major
//! layout: one vector holds one feature of the same object for 16 motions
//! of one observation, so every step but the matrix products is vertical
//! arithmetic on whole vectors. The products are a [`Product`]: fp32 here
//! ([`Fp32`]), or bf16 on AMX tiles for the reduced-precision option
//! (`super::amx`), whose results are then bounded as tested, not 1e-5.
//!
//! A tile is `g` groups of 16 motions times the `n` present objects: `g * n`
//! *columns* of 16 tokens. An activation matrix has one row per feature,
//! each row `g * n` vectors (column `q * n + j` = object `j` of group `q`,
//! lane = motion), so
//!
//! * a matrix product `Y = W X` broadcasts one weight and multiplies it
//!   into whole token vectors (register blocks of 8 output features x up
//!   to 3 columns, or 4 x 4), with no transposes, the bias (and, after the
//!   attention output and the second feed-forward layer, the residual)
//!   added as the block is stored;
//! * attention over the objects of a group is 16 motions' 8 x 8 score
//!   matrix per head, one vector per (query, key) pair, with the softmax
//!   lane-wise: no horizontal reductions, no per-head small kernels;
//! * layer norm sums a column's 32 feature vectors (mean and variance of 16
//!   tokens at once), and the pooling over objects adds columns.
//!
//! The math and its order per token follow the row-major kernels (and so
//! libtorch) to float rounding: the same products, the same two-pass layer
//! norm, the same max-subtracted softmax; tested to 1e-5 like them.
//! Padding lanes (motions past the last, in the last group) compute on
//! zero action rows and are never written out.

// Index loops on purpose, as in the other kernels.
#![allow(clippy::needless_range_loop)]

use std::arch::x86_64::*;

use super::avx512::exp_nonpositive;
use super::*;

/// Motions per vector.
const L: usize = 16;
/// Most columns in one tile: groups are added while `g * n` stays at most
/// this (a 3-object tile has 2 groups, 6 columns; an 8-object tile 1).
pub(super) const MAX_COLS: usize = 10;
/// Columns a tile aims at (enough independent accumulators per product).
const TARGET_COLS: usize = 6;

/// The action part of the first token layer transposed for the columns:
/// `D x mp` with `mp` the motions rounded up to 16, zeros past the last.
pub(super) struct ActColumns {
    pub(super) t: Vec<f32>,
    pub(super) mp: usize,
}

impl ActColumns {
    /// `act` is `m x D`, row-major.
    pub(super) fn new(act: &[f32], m: usize) -> Self {
        let mp = m.div_ceil(L) * L;
        let mut t = vec![0.0f32; D * mp];
        for mi in 0..m {
            for f in 0..D {
                t[f * mp + mi] = act[mi * D + f];
            }
        }
        ActColumns { t, mp }
    }
}

/// A tile's activation buffers (see [`tile`]): feature rows of `stride`
/// floats over `cols` columns, `g` groups of the `n` present objects.
pub(super) struct Bufs {
    /// `D` rows: the tokens, a layer's input and output.
    pub(super) x: *mut f32,
    /// `D` rows: the sum before a layer norm.
    pub(super) y: *mut f32,
    /// `3D` rows: queries, keys, values.
    pub(super) qkv: *mut f32,
    /// `D` rows: the attention's output.
    pub(super) att: *mut f32,
    /// `FF` rows: the feed-forward hidden layer.
    pub(super) ff: *mut f32,
    /// Inputs of the bf16 products ([`Scratch::bf`]).
    pub(super) bf: *mut u16,
    pub(super) stride: usize,
    pub(super) cols: usize,
    pub(super) g: usize,
    pub(super) n: usize,
}

/// The matrix products of a tile, and the transformer layers built on
/// them: fp32 here ([`Fp32`]), bf16 on AMX (`super::amx`).
pub(super) trait Product {
    /// `o = relu(bias + W x)` over the tile's columns (`x` and `o` rows of
    /// `b.stride` floats; the mixing layer).
    ///
    /// # Safety
    ///
    /// As [`gemm`], on a CPU with the implementation's instructions.
    unsafe fn gemm_relu(x: *const f32, w: &Dense, bias: *const f32, o: *mut f32, b: &Bufs);

    /// One transformer layer, `b.x` in place (the other buffers are
    /// scratch). `fresh`: `b.x` was not written by the previous layer.
    ///
    /// # Safety
    ///
    /// As [`gemm`] for every buffer of `b`, on a CPU with the
    /// implementation's instructions.
    unsafe fn layer(l: &Layer, b: &Bufs, fresh: bool);
}

/// The fp32 AVX-512 product.
pub(super) struct Fp32;

impl Product for Fp32 {
    #[inline(always)]
    unsafe fn gemm_relu(x: *const f32, w: &Dense, bias: *const f32, o: *mut f32, b: &Bufs) {
        gemm::<true, false>(x, b.stride, b.cols, w, bias, std::ptr::null(), o)
    }

    #[inline(always)]
    unsafe fn layer(l: &Layer, b: &Bufs, _fresh: bool) {
        let (stride, cols) = (b.stride, b.cols);
        let null = std::ptr::null();
        gemm::<false, false>(b.x, stride, cols, &l.qkv, l.qkv.b.as_ptr(), null, b.qkv);
        for q in 0..b.g {
            attention(b.qkv, b.att, stride, q * b.n, b.n);
        }
        // y = x + out(att), then x = LayerNorm(y).
        gemm::<false, true>(b.att, stride, cols, &l.out, l.out.b.as_ptr(), b.x, b.y);
        norm(b.y, b.x, stride, cols, &l.norm1.0, &l.norm1.1);
        gemm::<true, false>(b.x, stride, cols, &l.ff1, l.ff1.b.as_ptr(), null, b.ff);
        gemm::<false, true>(b.ff, stride, cols, &l.ff2, l.ff2.b.as_ptr(), b.x, b.y);
        norm(b.y, b.x, stride, cols, &l.norm2.0, &l.norm2.1);
    }
}

/// Scores motions `m0..m1` of observation `bi` (present objects `objs`,
/// at least one) into `out` (`(m1 - m0) x H`), tile by tile. `m0` is a
/// multiple of 16.
///
/// # Safety
///
/// The CPU must have AVX-512F, AVX2 and FMA.
#[target_feature(enable = "avx512f,avx2,fma")]
#[allow(clippy::too_many_arguments)]
#[inline]
pub(super) unsafe fn token_item<P: Product>(
    net: &TokenNet,
    x: &TokenInputs,
    act: &ActColumns,
    bi: usize,
    objs: &[usize],
    m0: usize,
    m1: usize,
    out: &mut [f32],
    s: &mut Scratch,
) {
    assert!(m0.is_multiple_of(L) && m1 <= x.m && m0 < m1);
    let n = objs.len();
    assert!((1..=MAX_OBJECTS).contains(&n));
    let h = net.head.n;
    assert_eq!(out.len(), (m1 - m0) * h);
    let groups_total = (m1 - m0).div_ceil(L);
    let g = TARGET_COLS
        .div_ceil(n)
        .clamp(1, (MAX_COLS / n).max(1))
        .min(groups_total);
    let mut start = m0;
    while start < m1 {
        let t = (g * L).min(m1 - start);
        let o = &mut out[(start - m0) * h..(start - m0 + t) * h];
        tile::<P>(net, x, act, bi, objs, start, t, o, s);
        start += t;
    }
}

/// One tile: motions `m0..m0 + t` (`t <= g * 16`), `out` is `t x H`.
#[target_feature(enable = "avx512f,avx2,fma")]
#[allow(clippy::too_many_arguments)]
#[inline]
unsafe fn tile<P: Product>(
    net: &TokenNet,
    x: &TokenInputs,
    act: &ActColumns,
    bi: usize,
    objs: &[usize],
    m0: usize,
    t: usize,
    out: &mut [f32],
    s: &mut Scratch,
) {
    let n = objs.len();
    let g = t.div_ceil(L);
    let cols = g * n;
    assert!(cols <= MAX_COLS && m0 + g * L <= act.mp);
    let stride = cols * L;
    assert!(s.x.len() >= D * stride && s.y.len() >= D * stride && s.att.len() >= D * stride);
    assert!(s.qkv.len() >= QKV * stride && s.ff.len() >= FF * stride);
    let bf = s.bf.as_mut_ptr();
    let (xp, yp, qp, ap, fp) = (
        s.x.as_mut_ptr(),
        s.y.as_mut_ptr(),
        s.qkv.as_mut_ptr(),
        s.att.as_mut_ptr(),
        s.ff.as_mut_ptr(),
    );
    // First token layer: relu(pre[object] + act[motion]).
    let first = if net.mix.is_some() { yp } else { xp };
    let zero = _mm512_setzero_ps();
    for f in 0..D {
        let arow = act.t.as_ptr().add(f * act.mp + m0);
        for q in 0..g {
            let a = _mm512_loadu_ps(arow.add(q * L));
            for (j, &o) in objs.iter().enumerate() {
                let p = _mm512_set1_ps(x.pre[(bi * MAX_OBJECTS + o) * D + f]);
                let v = _mm512_max_ps(_mm512_add_ps(p, a), zero);
                _mm512_storeu_ps(first.add(f * stride + (q * n + j) * L), v);
            }
        }
    }
    let bufs = Bufs {
        x: xp,
        y: yp,
        qkv: qp,
        att: ap,
        ff: fp,
        bf,
        stride,
        cols,
        g,
        n,
    };
    if let (Some(mix), Some(term)) = (&net.mix, x.mix) {
        let bias = &term[bi * D..(bi + 1) * D];
        P::gemm_relu(yp, mix, bias.as_ptr(), xp, &bufs);
    }
    for (i, l) in net.layers.iter().enumerate() {
        P::layer(l, &bufs, i == 0);
    }
    // Mean over the objects of each group, then the head.
    let hn = net.head.n;
    let inv = _mm512_set1_ps(1.0 / n as f32);
    let mut pooled = [zero; D];
    for q in 0..g {
        for f in 0..D {
            let row = xp.add(f * stride + q * n * L);
            let mut acc = _mm512_loadu_ps(row);
            for j in 1..n {
                acc = _mm512_add_ps(acc, _mm512_loadu_ps(row.add(j * L)));
            }
            pooled[f] = _mm512_mul_ps(acc, inv);
        }
        let lanes = (t - q * L).min(L);
        for c in 0..hn {
            let mut acc = _mm512_set1_ps(net.head.b[c]);
            for f in 0..D {
                acc = _mm512_fmadd_ps(pooled[f], _mm512_set1_ps(net.head.wt[f * hn + c]), acc);
            }
            let mut v = [0.0f32; L];
            _mm512_storeu_ps(v.as_mut_ptr(), acc);
            for lane in 0..lanes {
                out[(q * L + lane) * hn + c] = v[lane];
            }
        }
    }
}

/// `o = relu(b + W x)` over `cols` columns of 16 (row stride `stride`),
/// with the layer's own bias: the encoder's convolutions ([`super::conv`]).
///
/// # Safety
///
/// The CPU must have AVX-512F; `x` must hold `w.k` rows and `o` `w.n`
/// rows of `stride >= cols * 16` floats; `w.n` must be a multiple of 4.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn gemm_relu(x: *const f32, stride: usize, cols: usize, w: &Dense, o: *mut f32) {
    gemm::<true, false>(x, stride, cols, w, w.b.as_ptr(), std::ptr::null(), o)
}

/// `o = act(bias + W x) [+ res]` over `cols` columns: `x` is `w.k` rows,
/// `o` (and `res`) `w.n` rows, all of row stride `stride` floats. The
/// residual is added after the bias-and-product sum, as the libtorch path
/// adds the layer's output to its input.
#[target_feature(enable = "avx512f")]
#[inline]
pub(super) unsafe fn gemm<const RELU: bool, const RES: bool>(
    x: *const f32,
    stride: usize,
    cols: usize,
    w: &Dense,
    bias: *const f32,
    res: *const f32,
    o: *mut f32,
) {
    assert!(w.n.is_multiple_of(4) && w.wt.len() == w.k * w.n);
    // Blocks of 4 columns at most (up to 8 output rows each): each input
    // vector then feeds at least 4 products, and the column block stays in L1.
    let rf8 = w.n.is_multiple_of(8);
    let chunks = cols.div_ceil(4);
    let mut c0 = 0;
    for ch in 0..chunks {
        let v = (cols - c0) / (chunks - ch);
        let off = c0 * L;
        let (xs, os) = (x.add(off), o.add(off));
        let rs = if RES { res.add(off) } else { res };
        match (v, rf8) {
            (1, true) => run::<8, 1, RELU, RES>(xs, stride, w, bias, rs, os),
            (2, true) => run::<8, 2, RELU, RES>(xs, stride, w, bias, rs, os),
            (3, true) => run::<8, 3, RELU, RES>(xs, stride, w, bias, rs, os),
            (1, false) => run::<4, 1, RELU, RES>(xs, stride, w, bias, rs, os),
            (2, false) => run::<4, 2, RELU, RES>(xs, stride, w, bias, rs, os),
            (3, false) => run::<4, 3, RELU, RES>(xs, stride, w, bias, rs, os),
            _ => run::<4, 4, RELU, RES>(xs, stride, w, bias, rs, os),
        }
        c0 += v;
    }
}

/// Every output row in blocks of `RF` rows x `V` columns.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn run<const RF: usize, const V: usize, const RELU: bool, const RES: bool>(
    x: *const f32,
    stride: usize,
    w: &Dense,
    bias: *const f32,
    res: *const f32,
    o: *mut f32,
) {
    let (k, n) = (w.k, w.n);
    let wt = w.wt.as_ptr();
    let mut f0 = 0;
    while f0 < n {
        let rs = if RES { res.add(f0 * stride) } else { res };
        block::<RF, V, RELU, RES>(
            x,
            stride,
            k,
            n,
            wt.add(f0),
            bias.add(f0),
            rs,
            o.add(f0 * stride),
        );
        f0 += RF;
    }
}

/// Output rows `0..RF` (weights `wt[i * n + r]`, bias `b[r]`) over `V`
/// columns: `RF * V` accumulators, one weight broadcast per row and one
/// load per column for each of the `k` inputs (at most 28 of the 32
/// vector registers for the shapes [`gemm`] uses).
#[target_feature(enable = "avx512f")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn block<const RF: usize, const V: usize, const RELU: bool, const RES: bool>(
    x: *const f32,
    stride: usize,
    k: usize,
    n: usize,
    wt: *const f32,
    b: *const f32,
    res: *const f32,
    o: *mut f32,
) {
    let mut acc = [[_mm512_setzero_ps(); V]; RF];
    for r in 0..RF {
        let bv = _mm512_set1_ps(*b.add(r));
        for v in 0..V {
            acc[r][v] = bv;
        }
    }
    for i in 0..k {
        let xr = x.add(i * stride);
        let wr = wt.add(i * n);
        // Keep the smaller operand set in registers.
        if V <= RF {
            let xv: [__m512; V] = std::array::from_fn(|v| _mm512_loadu_ps(xr.add(v * L)));
            for r in 0..RF {
                let wv = _mm512_set1_ps(*wr.add(r));
                for v in 0..V {
                    acc[r][v] = _mm512_fmadd_ps(wv, xv[v], acc[r][v]);
                }
            }
        } else {
            let wv: [__m512; RF] = std::array::from_fn(|r| _mm512_set1_ps(*wr.add(r)));
            for v in 0..V {
                let xv = _mm512_loadu_ps(xr.add(v * L));
                for r in 0..RF {
                    acc[r][v] = _mm512_fmadd_ps(wv[r], xv, acc[r][v]);
                }
            }
        }
    }
    let zero = _mm512_setzero_ps();
    for r in 0..RF {
        for v in 0..V {
            let mut a = acc[r][v];
            if RES {
                a = _mm512_add_ps(_mm512_loadu_ps(res.add(r * stride + v * L)), a);
            }
            if RELU {
                a = _mm512_max_ps(a, zero);
            }
            _mm512_storeu_ps(o.add(r * stride + v * L), a);
        }
    }
}

/// `x = LayerNorm(y)` column by column (PyTorch's biased variance, eps
/// 1e-5), four columns at a time for independent sums.
#[target_feature(enable = "avx512f")]
#[inline]
pub(super) unsafe fn norm(
    y: *const f32,
    x: *mut f32,
    stride: usize,
    cols: usize,
    g: &[f32],
    b: &[f32],
) {
    assert!(g.len() == D && b.len() == D);
    let mut c = 0;
    while c + 4 <= cols {
        norm_cols::<4>(y.add(c * L), x.add(c * L), stride, g, b);
        c += 4;
    }
    while c < cols {
        norm_cols::<1>(y.add(c * L), x.add(c * L), stride, g, b);
        c += 1;
    }
}

#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn norm_cols<const V: usize>(
    y: *const f32,
    x: *mut f32,
    stride: usize,
    g: &[f32],
    b: &[f32],
) {
    let inv_d = _mm512_set1_ps(1.0 / D as f32);
    let mut sum = [_mm512_setzero_ps(); V];
    for f in 0..D {
        for v in 0..V {
            sum[v] = _mm512_add_ps(sum[v], _mm512_loadu_ps(y.add(f * stride + v * L)));
        }
    }
    let mean: [__m512; V] = std::array::from_fn(|v| _mm512_mul_ps(sum[v], inv_d));
    let mut sq = [_mm512_setzero_ps(); V];
    for f in 0..D {
        for v in 0..V {
            let d = _mm512_sub_ps(_mm512_loadu_ps(y.add(f * stride + v * L)), mean[v]);
            sq[v] = _mm512_fmadd_ps(d, d, sq[v]);
        }
    }
    let one = _mm512_set1_ps(1.0);
    let eps = _mm512_set1_ps(1e-5);
    let inv: [__m512; V] = std::array::from_fn(|v| {
        _mm512_div_ps(one, _mm512_sqrt_ps(_mm512_fmadd_ps(sq[v], inv_d, eps)))
    });
    for f in 0..D {
        let (gv, bv) = (_mm512_set1_ps(g[f]), _mm512_set1_ps(b[f]));
        for v in 0..V {
            let d = _mm512_sub_ps(_mm512_loadu_ps(y.add(f * stride + v * L)), mean[v]);
            _mm512_storeu_ps(
                x.add(f * stride + v * L),
                _mm512_fmadd_ps(_mm512_mul_ps(d, inv[v]), gv, bv),
            );
        }
    }
}

/// Multi-head attention among the `n` objects of one group (columns
/// `c0..c0 + n`): `qkv` is `3D` rows (queries, keys, values), `att`
/// receives `D` rows.
#[target_feature(enable = "avx512f")]
#[inline]
pub(super) unsafe fn attention(qkv: *const f32, att: *mut f32, stride: usize, c0: usize, n: usize) {
    match n {
        1 => attention_n::<1>(qkv, att, stride, c0),
        2 => attention_n::<2>(qkv, att, stride, c0),
        3 => attention_n::<3>(qkv, att, stride, c0),
        4 => attention_n::<4>(qkv, att, stride, c0),
        5 => attention_n::<5>(qkv, att, stride, c0),
        6 => attention_n::<6>(qkv, att, stride, c0),
        7 => attention_n::<7>(qkv, att, stride, c0),
        _ => attention_n::<8>(qkv, att, stride, c0),
    }
}

#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn attention_n<const N: usize>(qkv: *const f32, att: *mut f32, stride: usize, c0: usize) {
    for h in 0..HEADS {
        let mut i = 0;
        while i + 3 <= N {
            queries::<N, 3>(qkv, att, stride, c0, h, i);
            i += 3;
        }
        match N - i {
            2 => queries::<N, 2>(qkv, att, stride, c0, h, i),
            1 => queries::<N, 1>(qkv, att, stride, c0, h, i),
            _ => {}
        }
    }
}

/// Queries `i..i + Q` of head `h` against the `N` keys: each key and
/// value vector is loaded once for the `Q` queries (the arithmetic per
/// query is the same for any `Q`).
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn queries<const N: usize, const Q: usize>(
    qkv: *const f32,
    att: *mut f32,
    stride: usize,
    c0: usize,
    h: usize,
    i: usize,
) {
    let scale = _mm512_set1_ps(1.0 / (DH as f32).sqrt());
    let col = |row: usize, j: usize| qkv.add(row * stride + (c0 + j) * L);
    // s[a][j]: query i + a against key j, for 16 motions.
    let mut s = [[_mm512_setzero_ps(); N]; Q];
    for d in 0..DH {
        let q: [__m512; Q] =
            std::array::from_fn(|a| _mm512_mul_ps(_mm512_loadu_ps(col(h * DH + d, i + a)), scale));
        for j in 0..N {
            let k = _mm512_loadu_ps(col(D + h * DH + d, j));
            for a in 0..Q {
                s[a][j] = _mm512_fmadd_ps(q[a], k, s[a][j]);
            }
        }
    }
    for sa in s.iter_mut() {
        let mut mx = sa[0];
        for j in 1..N {
            mx = _mm512_max_ps(mx, sa[j]);
        }
        let mut sum = _mm512_setzero_ps();
        for j in 0..N {
            sa[j] = exp_nonpositive(_mm512_sub_ps(sa[j], mx));
            sum = _mm512_add_ps(sum, sa[j]);
        }
        let inv = _mm512_div_ps(_mm512_set1_ps(1.0), sum);
        for j in 0..N {
            sa[j] = _mm512_mul_ps(sa[j], inv);
        }
    }
    for d in 0..DH {
        let vrow = 2 * D + h * DH + d;
        let v0 = _mm512_loadu_ps(col(vrow, 0));
        let mut o: [__m512; Q] = std::array::from_fn(|a| _mm512_mul_ps(s[a][0], v0));
        for j in 1..N {
            let v = _mm512_loadu_ps(col(vrow, j));
            for a in 0..Q {
                o[a] = _mm512_fmadd_ps(s[a][j], v, o[a]);
            }
        }
        for a in 0..Q {
            _mm512_storeu_ps(att.add((h * DH + d) * stride + (c0 + i + a) * L), o[a]);
        }
    }
}
