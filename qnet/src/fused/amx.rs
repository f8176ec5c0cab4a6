//! Matrix products in bf16 on AMX tiles (fp32 accumulation), for the
//! reduced-precision option ([`super::Isa::AmxBf16`]): row-major for the
//! flat networks, feature-major ([`columns`]) for the token networks, whose
//! attention and layer norms stay fp32.
//!
//! Each product rounds its input rows and the weights to bf16 (8-bit
//! mantissa, round to nearest even) and accumulates in fp32 (`TDPBF16PS`:
//! a 16 x 32 bf16 tile times a 32 x 16 one into a 16 x 16 fp32 tile). The
//! AMX instructions are written as inline assembly (Rust's AMX intrinsics
//! are not stable); the tile registers are loaded, used and stored within
//! one `asm!` block, and the tile configuration is set at the start of
//! every scored tile (and released at its end) by the calling thread.

use std::arch::asm;
use std::arch::x86_64::*;
use std::sync::OnceLock;

use super::columns::Bufs;
use super::*;

/// Rows of one AMX tile.
const TR: usize = 16;

/// Whether this CPU has AMX-BF16 (with AVX-512F/BF16) and Linux grants the
/// process the tile state (`arch_prctl(ARCH_REQ_XCOMP_PERM)`, asked once
/// per process; the grant covers every thread).
pub(super) fn available() -> bool {
    static GRANTED: OnceLock<bool> = OnceLock::new();
    *GRANTED.get_or_init(|| {
        // CPUID.(7,0):EDX bit 22 AMX-BF16, bit 24 AMX-TILE.
        let leaf7 = __cpuid_count(7, 0);
        let amx = (leaf7.edx >> 22) & 1 == 1 && (leaf7.edx >> 24) & 1 == 1;
        if !(amx
            && is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx512bf16")
            && is_x86_feature_detected!("avx2")
            && is_x86_feature_detected!("fma"))
        {
            return false;
        }
        const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
        const XFEATURE_XTILEDATA: libc::c_long = 18;
        // SAFETY: a plain system call with two integer arguments.
        unsafe {
            libc::syscall(
                libc::SYS_arch_prctl,
                ARCH_REQ_XCOMP_PERM,
                XFEATURE_XTILEDATA,
            ) == 0
        }
    })
}

/// `LDTILECFG`'s 64-byte operand: palette 1, every tile 16 rows x 64 bytes.
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

const CONFIG: TileConfig = TileConfig {
    palette: 1,
    start_row: 0,
    reserved: [0; 14],
    colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
    rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
};

pub(super) struct Amx;

forward_kernels!(Amx, gemm, avx2::attention, avx2::add_norm);

/// [`Tiled::tile`] with bf16 matrix products; sets the tile configuration
/// for this thread and releases it after.
#[target_feature(enable = "avx512f,avx512bf16,avx512bw,avx2,fma")]
pub(super) unsafe fn tile<X, N: Tiled<X>>(net: &N, x: &X, tile: Tile, s: &mut Scratch) {
    with_tiles(|| net.tile::<Amx>(x, tile, s))
}

/// Runs `f` with this thread's tile configuration set, and releases the
/// tiles after. Requires [`available`].
#[inline(always)]
unsafe fn with_tiles<T>(f: impl FnOnce() -> T) -> T {
    asm!("ldtilecfg [{}]", in(reg) &CONFIG as *const TileConfig, options(nostack, readonly));
    let r = f();
    asm!("tilerelease", options(nostack, nomem));
    r
}

/// `out = act(bias + bf16(x) bf16(W))` for `rows` rows: the input rows
/// rounded to bf16 into 16-row tiles (the last one padded with zero rows),
/// accumulator tiles started from the bias (a tile loaded with row stride
/// 0), two row blocks per pass where there are two, and two 16-column
/// blocks (`k` = 32) or one with both 32-row chunks of `W` (`k` = 64).
/// `out` is written in whole tiles: it must hold `rows` rounded up to 16
/// rows (the rows past `rows` are left meaningless). Shapes other than `k`
/// in {32, 64} and `n` a multiple of 32 go to the AVX-512 kernel.
#[target_feature(enable = "avx512f,avx512bf16,avx512bw")]
#[inline]
unsafe fn gemm(x: &[f32], rows: usize, w: &Dense, bias: &[f32], out: &mut [f32], relu: bool) {
    let (k, n) = (w.k, w.n);
    let padded = rows.div_ceil(TR) * TR;
    if !(k == 32 || k == 64)
        || !n.is_multiple_of(32)
        || w.bf16_tiles().len() != k * n
        || padded > TILE_TOKENS
    {
        return avx512::gemm(x, rows, w, bias, out, relu);
    }
    assert!(bias.len() >= n && x.len() >= rows * k && out.len() >= padded * n);
    // The input rows in bf16, `k` a row; the padding rows zero (every row
    // the tiles read is written here first).
    let mut a = std::mem::MaybeUninit::<[u16; TILE_TOKENS * 64]>::uninit();
    let ap = a.as_mut_ptr() as *mut u16;
    for r in 0..rows {
        let xr = x.as_ptr().add(r * k);
        for c in (0..k).step_by(32) {
            let lo = _mm512_loadu_ps(xr.add(c));
            let hi = _mm512_loadu_ps(xr.add(c + 16));
            let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
            _mm512_storeu_si512(ap.add(r * k + c) as *mut __m512i, v);
        }
    }
    std::ptr::write_bytes(ap.add(rows * k), 0, (padded - rows) * k);
    let nb = n / 16;
    let wb = w.bf16_tiles().as_ptr();
    let sa = k * 2;
    let sc = n * 4;
    // Two row blocks at a time where there are two (four accumulators in
    // flight hide the product's latency), then the last one alone.
    let mut rb = 0;
    while rb < padded {
        let pair = rb + 2 * TR <= padded;
        let at = ap.add(rb * k);
        let ot = out.as_mut_ptr().add(rb * n);
        if k == 32 {
            for c in (0..nb).step_by(2) {
                let (b0, b1) = (bias.as_ptr().add(c * 16), bias.as_ptr().add(c * 16 + 16));
                let (w0, w1) = (wb.add(c * 512), wb.add((c + 1) * 512));
                let (c0, c1) = (ot.add(c * 16), ot.add(c * 16 + 16));
                if pair {
                    let (a1, c2, c3) = (at.add(TR * k), c0.add(TR * n), c1.add(TR * n));
                    asm!(
                        "tileloadd tmm6, [{w0} + {sw}*1]",
                        "tileloadd tmm7, [{w1} + {sw}*1]",
                        "tileloadd tmm0, [{a0} + {sa}*1]",
                        "tileloadd tmm1, [{a1} + {sa}*1]",
                        "tileloadd tmm2, [{b0} + {z}*1]",
                        "tileloadd tmm3, [{b1} + {z}*1]",
                        "tileloadd tmm4, [{b0} + {z}*1]",
                        "tileloadd tmm5, [{b1} + {z}*1]",
                        "tdpbf16ps tmm2, tmm0, tmm6",
                        "tdpbf16ps tmm3, tmm0, tmm7",
                        "tdpbf16ps tmm4, tmm1, tmm6",
                        "tdpbf16ps tmm5, tmm1, tmm7",
                        "tilestored [{c0} + {sc}*1], tmm2",
                        "tilestored [{c1} + {sc}*1], tmm3",
                        "tilestored [{c2} + {sc}*1], tmm4",
                        "tilestored [{c3} + {sc}*1], tmm5",
                        a0 = in(reg) at, a1 = in(reg) a1, sa = in(reg) sa,
                        b0 = in(reg) b0, b1 = in(reg) b1, z = in(reg) 0usize,
                        w0 = in(reg) w0, w1 = in(reg) w1, sw = in(reg) 64usize,
                        c0 = in(reg) c0, c1 = in(reg) c1, c2 = in(reg) c2, c3 = in(reg) c3,
                        sc = in(reg) sc,
                        out("tmm0") _, out("tmm1") _, out("tmm2") _, out("tmm3") _,
                        out("tmm4") _, out("tmm5") _, out("tmm6") _, out("tmm7") _,
                        options(nostack),
                    );
                } else {
                    asm!(
                        "tileloadd tmm0, [{a} + {sa}*1]",
                        "tileloadd tmm2, [{b0} + {z}*1]",
                        "tileloadd tmm3, [{b1} + {z}*1]",
                        "tileloadd tmm6, [{w0} + {sw}*1]",
                        "tileloadd tmm7, [{w1} + {sw}*1]",
                        "tdpbf16ps tmm2, tmm0, tmm6",
                        "tdpbf16ps tmm3, tmm0, tmm7",
                        "tilestored [{c0} + {sc}*1], tmm2",
                        "tilestored [{c1} + {sc}*1], tmm3",
                        a = in(reg) at, sa = in(reg) sa,
                        b0 = in(reg) b0, b1 = in(reg) b1, z = in(reg) 0usize,
                        w0 = in(reg) w0, w1 = in(reg) w1, sw = in(reg) 64usize,
                        c0 = in(reg) c0, c1 = in(reg) c1, sc = in(reg) sc,
                        out("tmm0") _, out("tmm2") _, out("tmm3") _, out("tmm6") _,
                        out("tmm7") _,
                        options(nostack),
                    );
                }
            }
        } else {
            // k = 64: one column block at a time, both 32-row chunks of W
            // (the second `nb` blocks further on) resident.
            for c in 0..nb {
                let b0 = bias.as_ptr().add(c * 16);
                let (w0, w1) = (wb.add(c * 512), wb.add((nb + c) * 512));
                let c0 = ot.add(c * 16);
                if pair {
                    let (a1, c1) = (at.add(TR * k), c0.add(TR * n));
                    asm!(
                        "tileloadd tmm6, [{w0} + {sw}*1]",
                        "tileloadd tmm7, [{w1} + {sw}*1]",
                        "tileloadd tmm0, [{a0} + {sa}*1]",
                        "tileloadd tmm1, [{a0h} + {sa}*1]",
                        "tileloadd tmm2, [{a1} + {sa}*1]",
                        "tileloadd tmm3, [{a1h} + {sa}*1]",
                        "tileloadd tmm4, [{b0} + {z}*1]",
                        "tileloadd tmm5, [{b0} + {z}*1]",
                        "tdpbf16ps tmm4, tmm0, tmm6",
                        "tdpbf16ps tmm5, tmm2, tmm6",
                        "tdpbf16ps tmm4, tmm1, tmm7",
                        "tdpbf16ps tmm5, tmm3, tmm7",
                        "tilestored [{c0} + {sc}*1], tmm4",
                        "tilestored [{c1} + {sc}*1], tmm5",
                        a0 = in(reg) at, a0h = in(reg) at.add(32),
                        a1 = in(reg) a1, a1h = in(reg) a1.add(32), sa = in(reg) sa,
                        b0 = in(reg) b0, z = in(reg) 0usize,
                        w0 = in(reg) w0, w1 = in(reg) w1, sw = in(reg) 64usize,
                        c0 = in(reg) c0, c1 = in(reg) c1, sc = in(reg) sc,
                        out("tmm0") _, out("tmm1") _, out("tmm2") _, out("tmm3") _,
                        out("tmm4") _, out("tmm5") _, out("tmm6") _, out("tmm7") _,
                        options(nostack),
                    );
                } else {
                    asm!(
                        "tileloadd tmm6, [{w0} + {sw}*1]",
                        "tileloadd tmm7, [{w1} + {sw}*1]",
                        "tileloadd tmm0, [{a0} + {sa}*1]",
                        "tileloadd tmm1, [{a0h} + {sa}*1]",
                        "tileloadd tmm4, [{b0} + {z}*1]",
                        "tdpbf16ps tmm4, tmm0, tmm6",
                        "tdpbf16ps tmm4, tmm1, tmm7",
                        "tilestored [{c0} + {sc}*1], tmm4",
                        a0 = in(reg) at, a0h = in(reg) at.add(32), sa = in(reg) sa,
                        b0 = in(reg) b0, z = in(reg) 0usize,
                        w0 = in(reg) w0, w1 = in(reg) w1, sw = in(reg) 64usize,
                        c0 = in(reg) c0, sc = in(reg) sc,
                        out("tmm0") _, out("tmm1") _, out("tmm4") _, out("tmm6") _,
                        out("tmm7") _,
                        options(nostack),
                    );
                }
            }
        }
        rb += if pair { 2 * TR } else { TR };
    }
    if relu {
        let zero = _mm512_setzero_ps();
        let op = out.as_mut_ptr();
        for i in (0..rows * n).step_by(16) {
            _mm512_storeu_ps(op.add(i), _mm512_max_ps(_mm512_loadu_ps(op.add(i)), zero));
        }
    }
}

#[target_feature(enable = "avx512f,avx512bf16,avx512bw,avx2,fma")]
pub(super) unsafe fn gemm_entry(
    x: &[f32],
    rows: usize,
    w: &Dense,
    bias: &[f32],
    out: &mut [f32],
    relu: bool,
) {
    with_tiles(|| gemm(x, rows, w, bias, out, relu))
}

/// The token networks' feature-major tile ([`columns`]) with the matrix
/// products on AMX; sets this thread's tile configuration for the item and
/// releases it after. Requires [`available`]; `m0` a multiple of 16.
#[target_feature(enable = "avx512f,avx512bf16,avx512bw,avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn token_item(
    net: &TokenNet,
    x: &TokenInputs,
    act: &columns::ActColumns,
    bi: usize,
    objs: &[usize],
    m0: usize,
    m1: usize,
    out: &mut [f32],
    s: &mut Scratch,
) {
    with_tiles(|| columns::token_item::<Columns>(net, x, act, bi, objs, m0, m1, out, s))
}

/// The feature-major product in bf16: output features x 16-token columns.
/// The weight tiles are 16 output rows x 32 inputs of `W` (PyTorch's
/// order, [`Dense::bf16_rows`]); each input tile is one column's 32 input
/// features in (even, odd) pairs, as `TDPBF16PS` reads its second operand,
/// rounded from the fp32 rows into `bf` (or written so by the layer norm
/// before); each 16 x 16 fp32 accumulator is 16 output rows of one
/// column, started from the bias or the residual and stored straight into
/// `o` ([`layer`]).
struct Columns;

impl columns::Product for Columns {
    #[inline(always)]
    unsafe fn gemm_relu(x: *const f32, w: &Dense, bias: *const f32, o: *mut f32, b: &Bufs) {
        gemm_relu(x, w, bias, o, b)
    }

    #[inline(always)]
    unsafe fn layer(l: &Layer, b: &Bufs, fresh: bool) {
        layer(l, b, fresh)
    }
}

/// One transformer layer with every product on AMX and no pass of its
/// own after any product: the accumulators start from the bias
/// (broadcast over the tokens) or from the residual, the feed-forward
/// ReLU is applied as the second product rounds its input, and the bias
/// of a product followed by a layer norm is added by the norm, which also
/// writes its output in bf16 pairs for the next product. So each layer
/// reads the tokens' fp32 rows only in the norms, the attention and the
/// two roundings (attention output, hidden layer). `fresh`: `b.x` has no
/// pair tiles in `b.bf` yet.
#[target_feature(enable = "avx512f,avx512bf16,avx512bw")]
#[inline]
unsafe fn layer(l: &Layer, b: &Bufs, fresh: bool) {
    let (stride, cols) = (b.stride, b.cols);
    assert!(cols <= columns::MAX_COLS);
    // Every layer has the same shapes (`TokenNet::check`), so either all
    // run here (and `fresh` is right) or all in fp32.
    let fits = |w: &Dense| w.bf16_rows().len() == w.k * w.n;
    if ![&l.qkv, &l.out, &l.ff1, &l.ff2].into_iter().all(fits) {
        return <columns::Fp32 as columns::Product>::layer(l, b, fresh);
    }
    // Bias rows broadcast over 16 tokens, the accumulators' start.
    let mut bias = std::mem::MaybeUninit::<[f32; QKV * 16]>::uninit();
    let bp = bias.as_mut_ptr() as *mut f32;
    let broadcast = |v: &[f32]| {
        for (f, &x) in v.iter().enumerate() {
            _mm512_storeu_ps(bp.add(f * 16), _mm512_set1_ps(x));
        }
    };
    if fresh {
        to_pairs::<false>(b.x, stride, D, cols, b.bf);
    }
    broadcast(&l.qkv.b);
    products(b.bf, cols, &l.qkv, bp, 16, 0, b.qkv, stride);
    for q in 0..b.g {
        columns::attention(b.qkv, b.att, stride, q * b.n, b.n);
    }
    to_pairs::<false>(b.att, stride, D, cols, b.bf);
    // y = x + W att; the norm adds the bias.
    products(b.bf, cols, &l.out, b.x, stride, 16, b.y, stride);
    norm_pairs(b.y, b.x, stride, cols, &l.norm1, &l.out.b, b.bf);
    broadcast(&l.ff1.b);
    products(b.bf, cols, &l.ff1, bp, 16, 0, b.ff, stride);
    to_pairs::<true>(b.ff, stride, FF, cols, b.bf);
    products(b.bf, cols, &l.ff2, b.x, stride, 16, b.y, stride);
    norm_pairs(b.y, b.x, stride, cols, &l.norm2, &l.ff2.b, b.bf);
}

/// The permutation that interleaves two rounded feature rows (low and
/// high half of a `VCVTNE2PS2BF16` result) into `TDPBF16PS` pairs.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn pair_index() -> __m512i {
    _mm512_set_epi16(
        31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20, 4,
        19, 3, 18, 2, 17, 1, 16, 0,
    )
}

/// Rounds `k` feature rows (a multiple of 32) of `cols` columns to bf16
/// pair tiles: tile `(kc, c)` at `bf + (kc * cols + c) * 512`, its row `p`
/// features `kc * 32 + 2p` and `+ 1` of the column's 16 tokens,
/// interleaved; with `RELU`, negative inputs become zero first.
#[target_feature(enable = "avx512f,avx512bf16,avx512bw")]
#[inline]
unsafe fn to_pairs<const RELU: bool>(
    x: *const f32,
    stride: usize,
    k: usize,
    cols: usize,
    bf: *mut u16,
) {
    let idx = pair_index();
    let zero = _mm512_setzero_ps();
    for kc in 0..k / 32 {
        for c in 0..cols {
            let dst = bf.add((kc * cols + c) * 512);
            for p in 0..16 {
                let r0 = x.add((kc * 32 + 2 * p) * stride + c * 16);
                let (mut lo, mut hi) = (_mm512_loadu_ps(r0), _mm512_loadu_ps(r0.add(stride)));
                if RELU {
                    lo = _mm512_max_ps(lo, zero);
                    hi = _mm512_max_ps(hi, zero);
                }
                let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
                _mm512_storeu_si512(
                    dst.add(p * 32) as *mut __m512i,
                    _mm512_permutexvar_epi16(idx, v),
                );
            }
        }
    }
}

/// `x = LayerNorm(y + bias)` column by column as `columns::norm` does,
/// also written to `bf` in pair tiles (as [`to_pairs`] for `k` = 32).
#[target_feature(enable = "avx512f,avx512bf16,avx512bw")]
#[inline]
unsafe fn norm_pairs(
    y: *const f32,
    x: *mut f32,
    stride: usize,
    cols: usize,
    (g, beta): &(Vec<f32>, Vec<f32>),
    bias: &[f32],
    bf: *mut u16,
) {
    assert!(g.len() == D && beta.len() == D && bias.len() == D);
    let mut c = 0;
    while c + 4 <= cols {
        norm_pairs_cols::<4>(y, x, stride, c, g, beta, bias, bf);
        c += 4;
    }
    while c < cols {
        norm_pairs_cols::<1>(y, x, stride, c, g, beta, bias, bf);
        c += 1;
    }
}

#[target_feature(enable = "avx512f,avx512bf16,avx512bw")]
#[inline]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
unsafe fn norm_pairs_cols<const V: usize>(
    y: *const f32,
    x: *mut f32,
    stride: usize,
    c0: usize,
    g: &[f32],
    beta: &[f32],
    bias: &[f32],
    bf: *mut u16,
) {
    let at = |f: usize, v: usize| f * stride + (c0 + v) * 16;
    let inv_d = _mm512_set1_ps(1.0 / D as f32);
    let mut sum = [_mm512_setzero_ps(); V];
    for f in 0..D {
        let bv = _mm512_set1_ps(bias[f]);
        for v in 0..V {
            sum[v] = _mm512_add_ps(sum[v], _mm512_add_ps(_mm512_loadu_ps(y.add(at(f, v))), bv));
        }
    }
    let mean: [__m512; V] = std::array::from_fn(|v| _mm512_mul_ps(sum[v], inv_d));
    let mut sq = [_mm512_setzero_ps(); V];
    for f in 0..D {
        let bv = _mm512_set1_ps(bias[f]);
        for v in 0..V {
            let d = _mm512_sub_ps(_mm512_add_ps(_mm512_loadu_ps(y.add(at(f, v))), bv), mean[v]);
            sq[v] = _mm512_fmadd_ps(d, d, sq[v]);
        }
    }
    let one = _mm512_set1_ps(1.0);
    let eps = _mm512_set1_ps(1e-5);
    let inv: [__m512; V] = std::array::from_fn(|v| {
        _mm512_div_ps(one, _mm512_sqrt_ps(_mm512_fmadd_ps(sq[v], inv_d, eps)))
    });
    let idx = pair_index();
    for p in 0..D / 2 {
        let out = |f: usize, v: usize| {
            let y = _mm512_add_ps(_mm512_loadu_ps(y.add(at(f, v))), _mm512_set1_ps(bias[f]));
            let d = _mm512_sub_ps(y, mean[v]);
            let r = _mm512_fmadd_ps(
                _mm512_mul_ps(d, inv[v]),
                _mm512_set1_ps(g[f]),
                _mm512_set1_ps(beta[f]),
            );
            _mm512_storeu_ps(x.add(at(f, v)), r);
            r
        };
        for v in 0..V {
            let (lo, hi) = (out(2 * p, v), out(2 * p + 1, v));
            let pr: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
            _mm512_storeu_si512(
                bf.add((c0 + v) * 512 + p * 32) as *mut __m512i,
                _mm512_permutexvar_epi16(idx, pr),
            );
        }
    }
}

/// `o = init + W bf` on AMX over `cols` columns: `w.n` output rows (a
/// multiple of 32) of row stride `stride` floats, `bf` the input's pair
/// tiles ([`to_pairs`]; `w.k` 32 or 64), the accumulator of row `f`,
/// column `c` started from `init + f * irs + c * ics` (floats): the
/// broadcast bias (`irs` 16, `ics` 0) or the residual rows (`stride`, 16).
///
/// The weight tiles of a pass (32 output rows for `k` = 32, 16 for 64)
/// stay loaded while the columns go by two at a time on disjoint tile
/// registers, so one column's loads overlap the other's products (tile
/// registers are not renamed: reusing one waits for its last use).
#[target_feature(enable = "avx512f,avx512bf16,avx512bw")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn products(
    bf: *const u16,
    cols: usize,
    w: &Dense,
    init: *const f32,
    irs: usize,
    ics: usize,
    o: *mut f32,
    stride: usize,
) {
    let (k, n) = (w.k, w.n);
    assert!((k == 32 || k == 64) && n.is_multiple_of(32) && w.bf16_rows().len() == k * n);
    let wb = w.bf16_rows().as_ptr();
    // Byte strides: a weight row is `k` bf16 (64 or 128 bytes: the input
    // tiles' row stride `sb`, scaled by 1 or 2), an output row `stride`
    // floats, an init row `irs` floats; `ic` bytes from one column's init
    // to the next. The second 16 weight rows are `16 k` bf16 further on,
    // the second 32 inputs' weights 64 bytes on, their input tiles `cols`
    // tiles on.
    let (so, si, ic, sb) = (stride * 4, irs * 4, ics * 4, 64usize);
    let (pairs, odd) = (cols / 2, cols % 2);
    if k == 32 {
        for fb in (0..n / 16).step_by(2) {
            let i = init.add(fb * 16 * irs);
            let ot = o.add(fb * 16 * stride);
            asm!(
                "tileloadd tmm0, [{a0} + {sb}*1]",
                "tileloadd tmm1, [{a0} + {sb}*1 + 1024]",
                "test {cnt}, {cnt}",
                "jz 3f",
                "2:",
                "tileloadd tmm2, [{b} + {sb}*1]",
                "tileloadd tmm3, [{i} + {si}*1]",
                "tileloadd tmm4, [{ih} + {si}*1]",
                "tdpbf16ps tmm3, tmm0, tmm2",
                "tdpbf16ps tmm4, tmm1, tmm2",
                "tilestored [{o} + {so}*1], tmm3",
                "tilestored [{oh} + {so}*1], tmm4",
                "add {i}, {ic}",
                "add {ih}, {ic}",
                "tileloadd tmm5, [{b} + {sb}*1 + 1024]",
                "tileloadd tmm6, [{i} + {si}*1]",
                "tileloadd tmm7, [{ih} + {si}*1]",
                "tdpbf16ps tmm6, tmm0, tmm5",
                "tdpbf16ps tmm7, tmm1, tmm5",
                "tilestored [{o} + {so}*1 + 64], tmm6",
                "tilestored [{oh} + {so}*1 + 64], tmm7",
                "add {i}, {ic}",
                "add {ih}, {ic}",
                "add {b}, 2048",
                "add {o}, 128",
                "add {oh}, 128",
                "dec {cnt}",
                "jnz 2b",
                "3:",
                "test {odd}, {odd}",
                "jz 4f",
                "tileloadd tmm2, [{b} + {sb}*1]",
                "tileloadd tmm3, [{i} + {si}*1]",
                "tileloadd tmm4, [{ih} + {si}*1]",
                "tdpbf16ps tmm3, tmm0, tmm2",
                "tdpbf16ps tmm4, tmm1, tmm2",
                "tilestored [{o} + {so}*1], tmm3",
                "tilestored [{oh} + {so}*1], tmm4",
                "4:",
                a0 = in(reg) wb.add(fb * 16 * k), sb = in(reg) sb,
                b = inout(reg) bf => _, i = inout(reg) i => _,
                ih = inout(reg) i.add(16 * irs) => _, si = in(reg) si, ic = in(reg) ic,
                o = inout(reg) ot => _, oh = inout(reg) ot.add(16 * stride) => _,
                so = in(reg) so, cnt = inout(reg) pairs => _, odd = in(reg) odd,
                out("tmm0") _, out("tmm1") _, out("tmm2") _, out("tmm3") _,
                out("tmm4") _, out("tmm5") _, out("tmm6") _, out("tmm7") _,
                options(nostack),
            );
        }
    } else {
        for fb in 0..n / 16 {
            let i = init.add(fb * 16 * irs);
            let ot = o.add(fb * 16 * stride);
            asm!(
                "tileloadd tmm0, [{a0} + {sb}*2]",
                "tileloadd tmm1, [{a0} + {sb}*2 + 64]",
                "test {cnt}, {cnt}",
                "jz 3f",
                "2:",
                "tileloadd tmm2, [{b} + {sb}*1]",
                "tileloadd tmm3, [{b2} + {sb}*1]",
                "tileloadd tmm4, [{i} + {si}*1]",
                "tdpbf16ps tmm4, tmm0, tmm2",
                "tdpbf16ps tmm4, tmm1, tmm3",
                "tilestored [{o} + {so}*1], tmm4",
                "add {i}, {ic}",
                "tileloadd tmm5, [{b} + {sb}*1 + 1024]",
                "tileloadd tmm6, [{b2} + {sb}*1 + 1024]",
                "tileloadd tmm7, [{i} + {si}*1]",
                "tdpbf16ps tmm7, tmm0, tmm5",
                "tdpbf16ps tmm7, tmm1, tmm6",
                "tilestored [{o} + {so}*1 + 64], tmm7",
                "add {i}, {ic}",
                "add {b}, 2048",
                "add {b2}, 2048",
                "add {o}, 128",
                "dec {cnt}",
                "jnz 2b",
                "3:",
                "test {odd}, {odd}",
                "jz 4f",
                "tileloadd tmm2, [{b} + {sb}*1]",
                "tileloadd tmm3, [{b2} + {sb}*1]",
                "tileloadd tmm4, [{i} + {si}*1]",
                "tdpbf16ps tmm4, tmm0, tmm2",
                "tdpbf16ps tmm4, tmm1, tmm3",
                "tilestored [{o} + {so}*1], tmm4",
                "4:",
                a0 = in(reg) wb.add(fb * 16 * k), sb = in(reg) sb,
                b = inout(reg) bf => _, b2 = inout(reg) bf.add(cols * 512) => _,
                i = inout(reg) i => _, si = in(reg) si, ic = in(reg) ic,
                o = inout(reg) ot => _, so = in(reg) so,
                cnt = inout(reg) pairs => _, odd = in(reg) odd,
                out("tmm0") _, out("tmm1") _, out("tmm2") _, out("tmm3") _,
                out("tmm4") _, out("tmm5") _, out("tmm6") _, out("tmm7") _,
                options(nostack),
            );
        }
    }
}

/// `o = relu(bias + W x)` over the tile's columns: rounded into pair
/// tiles, the accumulators started from the broadcast bias, the ReLU in
/// one pass after. Shapes the tiles do not suit run in fp32.
#[target_feature(enable = "avx512f,avx512bf16,avx512bw")]
#[inline]
unsafe fn gemm_relu(x: *const f32, w: &Dense, bias: *const f32, o: *mut f32, b: &Bufs) {
    let (k, n, stride, cols) = (w.k, w.n, b.stride, b.cols);
    if w.bf16_rows().len() != k * n || !(k == 32 || k == 64) || !n.is_multiple_of(32) || n > QKV {
        return columns::gemm::<true, false>(x, stride, cols, w, bias, std::ptr::null(), o);
    }
    assert!(cols <= columns::MAX_COLS);
    to_pairs::<false>(x, stride, k, cols, b.bf);
    let mut bb = std::mem::MaybeUninit::<[f32; QKV * 16]>::uninit();
    let bp = bb.as_mut_ptr() as *mut f32;
    for f in 0..n {
        _mm512_storeu_ps(bp.add(f * 16), _mm512_set1_ps(*bias.add(f)));
    }
    products(b.bf, cols, w, bp, 16, 0, o, stride);
    let zero = _mm512_setzero_ps();
    for f in 0..n {
        let row = o.add(f * stride);
        for c in 0..cols {
            _mm512_storeu_ps(
                row.add(c * 16),
                _mm512_max_ps(_mm512_loadu_ps(row.add(c * 16)), zero),
            );
        }
    }
}
