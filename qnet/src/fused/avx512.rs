//! The AVX-512 kernels (fp32). Every function here requires a CPU with
//! AVX-512F, AVX2 and FMA (callers check with [`super::Isa::detect`]).

// Index loops on purpose, as in the AVX2 kernels.
#![allow(clippy::needless_range_loop)]

use std::arch::x86_64::*;

use super::*;

pub(super) struct Avx512;

forward_kernels!(Avx512, gemm, attention, add_norm);

/// [`Tiled::tile`] with the AVX-512 kernels.
#[target_feature(enable = "avx512f,avx2,fma")]
pub(super) unsafe fn tile<X, N: Tiled<X>>(net: &N, x: &X, tile: Tile, s: &mut Scratch) {
    net.tile::<Avx512>(x, tile, s)
}

/// `out = act(bias + x W)` in register blocks of [`ROWS`] rows x 32
/// columns (two vectors), column block outer so the `k x 32` weight block
/// stays in L1 while every row block passes over it; constant shapes as in
/// the AVX2 kernel.
#[target_feature(enable = "avx512f")]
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
    assert!(bias.len() >= n);
    assert!(x.len() >= rows * k && out.len() >= rows * n && w.wt.len() == k * n);
    if !gemm_compiled(x, rows, w, bias, out, relu) {
        // Any other shape: the portable loops (not used by the networks).
        super::gemm_portable(x, rows, w, bias, out, relu)
    }
}

compiled_shapes!("avx512f");

/// Rows per register block: 12 x 32 columns is 24 accumulators, 2 weight
/// vectors and a broadcast, of the 32 vector registers.
const ROWS: usize = 12;

#[target_feature(enable = "avx512f")]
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
        let (wc, bc) = (w.add(cb), b.add(cb));
        let mut r = 0;
        while r + ROWS <= rows {
            block::<ROWS, K, N, RELU>(x.add(r * K), wc, bc, o.add(r * N + cb));
            r += ROWS;
        }
        // The rest in blocks of 8, 4, 2 and 1 rows.
        let rest = rows - r;
        if rest & 8 != 0 {
            block::<8, K, N, RELU>(x.add(r * K), wc, bc, o.add(r * N + cb));
            r += 8;
        }
        if rest & 4 != 0 {
            block::<4, K, N, RELU>(x.add(r * K), wc, bc, o.add(r * N + cb));
            r += 4;
        }
        if rest & 2 != 0 {
            block::<2, K, N, RELU>(x.add(r * K), wc, bc, o.add(r * N + cb));
            r += 2;
        }
        if rest & 1 != 0 {
            block::<1, K, N, RELU>(x.add(r * K), wc, bc, o.add(r * N + cb));
        }
        cb += 32;
    }
}

/// `R` rows (stride `K`) times the `K x 32` weight block at `w` (row
/// stride `N`), plus the bias at `b`, into `o` (row stride `N`).
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn block<const R: usize, const K: usize, const N: usize, const RELU: bool>(
    x: *const f32,
    w: *const f32,
    b: *const f32,
    o: *mut f32,
) {
    let b0 = _mm512_loadu_ps(b);
    let b1 = _mm512_loadu_ps(b.add(16));
    let mut acc = [[b0, b1]; R];
    for i in 0..K {
        let w0 = _mm512_loadu_ps(w.add(i * N));
        let w1 = _mm512_loadu_ps(w.add(i * N + 16));
        for (r, a) in acc.iter_mut().enumerate() {
            let v = _mm512_set1_ps(*x.add(r * K + i));
            a[0] = _mm512_fmadd_ps(v, w0, a[0]);
            a[1] = _mm512_fmadd_ps(v, w1, a[1]);
        }
    }
    let zero = _mm512_setzero_ps();
    for (r, a) in acc.iter().enumerate() {
        let (mut v0, mut v1) = (a[0], a[1]);
        if RELU {
            v0 = _mm512_max_ps(v0, zero);
            v1 = _mm512_max_ps(v1, zero);
        }
        _mm512_storeu_ps(o.add(r * N), v0);
        _mm512_storeu_ps(o.add(r * N + 16), v1);
    }
}

/// `x = LayerNorm(x + y)` over rows of `D = 32` (two vectors a row).
#[target_feature(enable = "avx512f")]
#[inline]
pub(super) unsafe fn add_norm(x: &mut [f32], y: &[f32], rows: usize, g: &[f32], b: &[f32]) {
    assert!(x.len() >= rows * D && y.len() >= rows * D && g.len() == D && b.len() == D);
    let (g0, g1) = (
        _mm512_loadu_ps(g.as_ptr()),
        _mm512_loadu_ps(g.as_ptr().add(16)),
    );
    let (b0, b1) = (
        _mm512_loadu_ps(b.as_ptr()),
        _mm512_loadu_ps(b.as_ptr().add(16)),
    );
    let inv_d = 1.0 / D as f32;
    for r in 0..rows {
        let xp = x.as_mut_ptr().add(r * D);
        let yp = y.as_ptr().add(r * D);
        let v0 = _mm512_add_ps(_mm512_loadu_ps(xp), _mm512_loadu_ps(yp));
        let v1 = _mm512_add_ps(_mm512_loadu_ps(xp.add(16)), _mm512_loadu_ps(yp.add(16)));
        let mean = _mm512_set1_ps(_mm512_reduce_add_ps(_mm512_add_ps(v0, v1)) * inv_d);
        let d0 = _mm512_sub_ps(v0, mean);
        let d1 = _mm512_sub_ps(v1, mean);
        let q = _mm512_fmadd_ps(d0, d0, _mm512_mul_ps(d1, d1));
        let inv = _mm512_set1_ps(1.0 / (_mm512_reduce_add_ps(q) * inv_d + 1e-5).sqrt());
        _mm512_storeu_ps(xp, _mm512_fmadd_ps(_mm512_mul_ps(d0, inv), g0, b0));
        _mm512_storeu_ps(xp.add(16), _mm512_fmadd_ps(_mm512_mul_ps(d1, inv), g1, b1));
    }
}

/// `exp(x)` lane by lane for `x <= 0`: the AVX2 kernel's polynomial on 16
/// lanes (inputs below -87 give 0).
#[target_feature(enable = "avx512f")]
#[inline]
pub(super) unsafe fn exp_nonpositive(x: __m512) -> __m512 {
    let lo = _mm512_set1_ps(-87.0);
    let keep = _mm512_cmp_ps_mask(x, lo, _CMP_GE_OQ);
    let x = _mm512_max_ps(x, lo);
    let fx = _mm512_roundscale_ps(
        _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC,
    );
    let x = _mm512_fnmadd_ps(fx, _mm512_set1_ps(0.693_359_4), x);
    let x = _mm512_fnmadd_ps(fx, _mm512_set1_ps(-2.121_944_4e-4), x);
    let mut y = _mm512_set1_ps(1.987_569_1e-4);
    y = _mm512_fmadd_ps(y, x, _mm512_set1_ps(1.398_199_9e-3));
    y = _mm512_fmadd_ps(y, x, _mm512_set1_ps(8.333_452e-3));
    y = _mm512_fmadd_ps(y, x, _mm512_set1_ps(4.166_579_6e-2));
    y = _mm512_fmadd_ps(y, x, _mm512_set1_ps(1.666_666_5e-1));
    y = _mm512_fmadd_ps(y, x, _mm512_set1_ps(0.5));
    let x2 = _mm512_mul_ps(x, x);
    y = _mm512_fmadd_ps(y, x2, _mm512_add_ps(x, _mm512_set1_ps(1.0)));
    let e = _mm512_slli_epi32::<23>(_mm512_add_epi32(
        _mm512_cvtps_epi32(fx),
        _mm512_set1_epi32(127),
    ));
    _mm512_maskz_mov_ps(keep, _mm512_mul_ps(y, _mm512_castsi512_ps(e)))
}

/// Attention of one set of `n <= 8` tokens, two heads at a time: as the
/// AVX2 kernel (queries across the lanes, softmax over keys lane-wise),
/// with head `h` in lanes 0-7 and head `h + 1` in lanes 8-15. A key's (or
/// value's) component `d` of both heads reaches its half by one permute.
#[target_feature(enable = "avx512f,avx2,fma")]
#[inline]
pub(super) unsafe fn attention(qkv: &[f32], n: usize, att: &mut [f32]) {
    assert!((1..=8).contains(&n) && qkv.len() >= n * QKV && att.len() >= n * D);
    let scale = _mm256_set1_ps(1.0 / (DH as f32).sqrt());
    let p = qkv.as_ptr();
    let zero = _mm512_setzero_ps();
    // idx[d]: component d of the first head in lanes 0-7, of the second in 8-15.
    let idx: [__m512i; DH] = std::array::from_fn(|d| {
        _mm512_setr_epi32(
            d as i32,
            d as i32,
            d as i32,
            d as i32,
            d as i32,
            d as i32,
            d as i32,
            d as i32,
            (DH + d) as i32,
            (DH + d) as i32,
            (DH + d) as i32,
            (DH + d) as i32,
            (DH + d) as i32,
            (DH + d) as i32,
            (DH + d) as i32,
            (DH + d) as i32,
        )
    });
    for h in (0..HEADS).step_by(2) {
        // qt[d]: lane i = query i's component d (first head), lane 8 + i the
        // same for the second head; scaled.
        let mut r0 = [_mm256_setzero_ps(); 8];
        let mut r1 = [_mm256_setzero_ps(); 8];
        for i in 0..n {
            r0[i] = _mm256_mul_ps(_mm256_loadu_ps(p.add(i * QKV + h * DH)), scale);
            r1[i] = _mm256_mul_ps(_mm256_loadu_ps(p.add(i * QKV + (h + 1) * DH)), scale);
        }
        let (t0, t1) = (avx2::transpose8(r0), avx2::transpose8(r1));
        let qt: [__m512; DH] = std::array::from_fn(|d| join(t0[d], t1[d]));
        // s[j]: lane i = score of query i against key j (per half).
        let mut s = [zero; 8];
        for j in 0..n {
            let kv = _mm512_loadu_ps(p.add(j * QKV + D + h * DH));
            let mut a = _mm512_mul_ps(qt[0], _mm512_permutexvar_ps(idx[0], kv));
            for d in 1..DH {
                a = _mm512_fmadd_ps(qt[d], _mm512_permutexvar_ps(idx[d], kv), a);
            }
            s[j] = a;
        }
        let mut mx = s[0];
        for j in 1..n {
            mx = _mm512_max_ps(mx, s[j]);
        }
        let mut sum = zero;
        for j in 0..n {
            s[j] = exp_nonpositive(_mm512_sub_ps(s[j], mx));
            sum = _mm512_add_ps(sum, s[j]);
        }
        let inv = _mm512_div_ps(_mm512_set1_ps(1.0), sum);
        // ot[d]: lane i = output component d of query i (per half).
        let mut ot = [zero; DH];
        for j in 0..n {
            let w = _mm512_mul_ps(s[j], inv);
            let vv = _mm512_loadu_ps(p.add(j * QKV + 2 * D + h * DH));
            for d in 0..DH {
                ot[d] = _mm512_fmadd_ps(w, _mm512_permutexvar_ps(idx[d], vv), ot[d]);
            }
        }
        let lo = avx2::transpose8(std::array::from_fn(|d| _mm512_castps512_ps256(ot[d])));
        let hi = avx2::transpose8(std::array::from_fn(|d| high(ot[d])));
        for i in 0..n {
            _mm256_storeu_ps(att.as_mut_ptr().add(i * D + h * DH), lo[i]);
            _mm256_storeu_ps(att.as_mut_ptr().add(i * D + (h + 1) * DH), hi[i]);
        }
    }
}

/// `lo` in lanes 0-7, `hi` in lanes 8-15.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn join(lo: __m256, hi: __m256) -> __m512 {
    _mm512_castpd_ps(_mm512_insertf64x4::<1>(
        _mm512_castps_pd(_mm512_castps256_ps512(lo)),
        _mm256_castps_pd(hi),
    ))
}

/// Lanes 8-15.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn high(v: __m512) -> __m256 {
    _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(v)))
}
