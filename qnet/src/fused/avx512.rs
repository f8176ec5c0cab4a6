//! The AVX-512 row-major kernels (fp32): the matrix product of the flat
//! networks and the exponential of the feature-major attention. Every
//! function here requires a CPU with AVX-512F, AVX2 and FMA (callers check
//! with [`super::Isa::detect`]).

// Index loops on purpose, as in the AVX2 kernels.
#![allow(clippy::needless_range_loop)]

use std::arch::x86_64::*;

use super::*;

pub(super) struct Avx512;

// The row-major attention and layer norm are AVX2's: with AVX-512 the token
// networks run feature-major (`columns`), so only the flat networks' products
// take this path.
forward_kernels!(Avx512, gemm, avx2::attention, avx2::add_norm);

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
