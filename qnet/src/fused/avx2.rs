//! The AVX2/FMA kernels. Every function here requires a CPU with AVX2
//! and FMA (callers check with [`super::Isa::detect`]).

// Index loops on purpose: iterator adapters (`skip`, `take`) were not
// inlined into these `target_feature` functions (measured: a call per
// element, a quarter of the attention's time).
#![allow(clippy::needless_range_loop)]

use std::arch::x86_64::*;

use super::*;

struct Avx2;

forward_kernels!(Avx2, gemm, attention, add_norm);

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
pub(super) unsafe fn gemm(
    x: &[f32],
    rows: usize,
    w: &Dense,
    bias: &[f32],
    out: &mut [f32],
    relu: bool,
) {
    let (k, n) = (w.k, w.n);
    assert!(n % 16 == 0 && bias.len() >= n);
    assert!(x.len() >= rows * k && out.len() >= rows * n && w.wt.len() == k * n);
    if !gemm_compiled(x, rows, w, bias, out, relu) {
        // Any other shape: the portable loops (not used by the networks).
        super::gemm_portable(x, rows, w, bias, out, relu)
    }
}

compiled_shapes!("avx2,fma");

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
pub(super) unsafe fn add_norm(x: &mut [f32], y: &[f32], rows: usize, g: &[f32], b: &[f32]) {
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
pub(super) unsafe fn transpose8(r: [__m256; 8]) -> [__m256; 8] {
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
pub(super) unsafe fn attention(qkv: &[f32], n: usize, att: &mut [f32]) {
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
