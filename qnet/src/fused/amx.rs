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
/// rounded from the fp32 rows into `bf`; each 16 x 16 fp32 accumulator is
/// 16 output rows of one column, stored straight into `o`. The bias (and
/// residual, and ReLU) follow in one vector pass.
struct Columns;

impl columns::Product for Columns {
    #[inline(always)]
    unsafe fn gemm<const RELU: bool, const RES: bool>(
        x: *const f32,
        stride: usize,
        cols: usize,
        w: &Dense,
        bias: *const f32,
        res: *const f32,
        o: *mut f32,
        bf: *mut u16,
    ) {
        gemm_columns::<RELU, RES>(x, stride, cols, w, bias, res, o, bf)
    }
}

#[target_feature(enable = "avx512f,avx512bf16,avx512bw")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_columns<const RELU: bool, const RES: bool>(
    x: *const f32,
    stride: usize,
    cols: usize,
    w: &Dense,
    bias: *const f32,
    res: *const f32,
    o: *mut f32,
    bf: *mut u16,
) {
    let (k, n) = (w.k, w.n);
    if w.bf16_rows().len() != k * n || !(k == 32 || k == 64) || !n.is_multiple_of(32) {
        return columns::gemm::<RELU, RES>(x, stride, cols, w, bias, res, o);
    }
    assert!(cols <= columns::MAX_COLS);
    let kcs = k / 32;
    // Inputs in bf16 pairs: tile (kc, c) at `bf + (kc * cols + c) * 512`,
    // row p = features kc*32 + 2p and + 2p + 1 of the column's 16 tokens,
    // interleaved.
    let idx = _mm512_set_epi16(
        31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20, 4,
        19, 3, 18, 2, 17, 1, 16, 0,
    );
    for kc in 0..kcs {
        for c in 0..cols {
            let dst = bf.add((kc * cols + c) * 512);
            for p in 0..16 {
                let r0 = x.add((kc * 32 + 2 * p) * stride + c * 16);
                let r1 = r0.add(stride);
                let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(
                    _mm512_loadu_ps(r1),
                    _mm512_loadu_ps(r0),
                ));
                _mm512_storeu_si512(
                    dst.add(p * 32) as *mut __m512i,
                    _mm512_permutexvar_epi16(idx, v),
                );
            }
        }
    }
    let wb = w.bf16_rows().as_ptr();
    let sw = k * 2; // bytes per weight row
    let so = stride * 4; // bytes per output row
    let sb = 64usize; // bytes per input-tile row
    for fb in (0..n / 16).step_by(2) {
        let (a0, a1) = (wb.add(fb * 16 * k), wb.add((fb + 1) * 16 * k));
        let mut c = 0;
        while c < cols {
            let pair = c + 1 < cols;
            let o00 = o.add(fb * 16 * stride + c * 16);
            let o10 = o00.add(16 * stride);
            let b0 = bf.add(c * 512);
            match (kcs, pair) {
                (1, true) => asm!(
                    "tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3",
                    "tileloadd tmm4, [{a0} + {sw}*1]",
                    "tileloadd tmm5, [{a1} + {sw}*1]",
                    "tileloadd tmm6, [{b0} + {sb}*1]",
                    "tileloadd tmm7, [{b1} + {sb}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    "tilestored [{o00} + {so}*1], tmm0",
                    "tilestored [{o01} + {so}*1], tmm1",
                    "tilestored [{o10} + {so}*1], tmm2",
                    "tilestored [{o11} + {so}*1], tmm3",
                    a0 = in(reg) a0, a1 = in(reg) a1, sw = in(reg) sw,
                    b0 = in(reg) b0, b1 = in(reg) b0.add(512), sb = in(reg) sb,
                    o00 = in(reg) o00, o01 = in(reg) o00.add(16), o10 = in(reg) o10,
                    o11 = in(reg) o10.add(16), so = in(reg) so,
                    out("tmm0") _, out("tmm1") _, out("tmm2") _, out("tmm3") _,
                    out("tmm4") _, out("tmm5") _, out("tmm6") _, out("tmm7") _,
                    options(nostack),
                ),
                (1, false) => asm!(
                    "tilezero tmm0", "tilezero tmm2",
                    "tileloadd tmm4, [{a0} + {sw}*1]",
                    "tileloadd tmm5, [{a1} + {sw}*1]",
                    "tileloadd tmm6, [{b0} + {sb}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tilestored [{o00} + {so}*1], tmm0",
                    "tilestored [{o10} + {so}*1], tmm2",
                    a0 = in(reg) a0, a1 = in(reg) a1, sw = in(reg) sw,
                    b0 = in(reg) b0, sb = in(reg) sb,
                    o00 = in(reg) o00, o10 = in(reg) o10, so = in(reg) so,
                    out("tmm0") _, out("tmm2") _, out("tmm4") _, out("tmm5") _,
                    out("tmm6") _,
                    options(nostack),
                ),
                (_, true) => {
                    // k = 64: the second 32 inputs' weight columns are 64
                    // bytes further on in each row, their input tiles
                    // `cols` tiles further on.
                    let b2 = b0.add(cols * 512);
                    asm!(
                        "tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3",
                        "tileloadd tmm4, [{a0} + {sw}*1]",
                        "tileloadd tmm5, [{a1} + {sw}*1]",
                        "tileloadd tmm6, [{b0} + {sb}*1]",
                        "tileloadd tmm7, [{b1} + {sb}*1]",
                        "tdpbf16ps tmm0, tmm4, tmm6",
                        "tdpbf16ps tmm1, tmm4, tmm7",
                        "tdpbf16ps tmm2, tmm5, tmm6",
                        "tdpbf16ps tmm3, tmm5, tmm7",
                        "tileloadd tmm4, [{a0h} + {sw}*1]",
                        "tileloadd tmm5, [{a1h} + {sw}*1]",
                        "tileloadd tmm6, [{b2} + {sb}*1]",
                        "tileloadd tmm7, [{b3} + {sb}*1]",
                        "tdpbf16ps tmm0, tmm4, tmm6",
                        "tdpbf16ps tmm1, tmm4, tmm7",
                        "tdpbf16ps tmm2, tmm5, tmm6",
                        "tdpbf16ps tmm3, tmm5, tmm7",
                        "tilestored [{o00} + {so}*1], tmm0",
                        "tilestored [{o01} + {so}*1], tmm1",
                        "tilestored [{o10} + {so}*1], tmm2",
                        "tilestored [{o11} + {so}*1], tmm3",
                        a0 = in(reg) a0, a1 = in(reg) a1, a0h = in(reg) a0.add(32),
                        a1h = in(reg) a1.add(32), sw = in(reg) sw,
                        b0 = in(reg) b0, b1 = in(reg) b0.add(512), b2 = in(reg) b2,
                        b3 = in(reg) b2.add(512), sb = in(reg) sb,
                        o00 = in(reg) o00, o01 = in(reg) o00.add(16), o10 = in(reg) o10,
                        o11 = in(reg) o10.add(16), so = in(reg) so,
                        out("tmm0") _, out("tmm1") _, out("tmm2") _, out("tmm3") _,
                        out("tmm4") _, out("tmm5") _, out("tmm6") _, out("tmm7") _,
                        options(nostack),
                    )
                }
                (_, false) => {
                    let b2 = b0.add(cols * 512);
                    asm!(
                        "tilezero tmm0", "tilezero tmm2",
                        "tileloadd tmm4, [{a0} + {sw}*1]",
                        "tileloadd tmm5, [{a1} + {sw}*1]",
                        "tileloadd tmm6, [{b0} + {sb}*1]",
                        "tdpbf16ps tmm0, tmm4, tmm6",
                        "tdpbf16ps tmm2, tmm5, tmm6",
                        "tileloadd tmm4, [{a0h} + {sw}*1]",
                        "tileloadd tmm5, [{a1h} + {sw}*1]",
                        "tileloadd tmm6, [{b2} + {sb}*1]",
                        "tdpbf16ps tmm0, tmm4, tmm6",
                        "tdpbf16ps tmm2, tmm5, tmm6",
                        "tilestored [{o00} + {so}*1], tmm0",
                        "tilestored [{o10} + {so}*1], tmm2",
                        a0 = in(reg) a0, a1 = in(reg) a1, a0h = in(reg) a0.add(32),
                        a1h = in(reg) a1.add(32), sw = in(reg) sw,
                        b0 = in(reg) b0, b2 = in(reg) b2, sb = in(reg) sb,
                        o00 = in(reg) o00, o10 = in(reg) o10, so = in(reg) so,
                        out("tmm0") _, out("tmm2") _, out("tmm4") _, out("tmm5") _,
                        out("tmm6") _,
                        options(nostack),
                    )
                }
            }
            c += if pair { 2 } else { 1 };
        }
    }
    // Bias, residual and ReLU, row by row.
    let zero = _mm512_setzero_ps();
    for f in 0..n {
        let bv = _mm512_set1_ps(*bias.add(f));
        let row = o.add(f * stride);
        for c in 0..cols {
            let mut v = _mm512_add_ps(_mm512_loadu_ps(row.add(c * 16)), bv);
            if RES {
                v = _mm512_add_ps(_mm512_loadu_ps(res.add(f * stride + c * 16)), v);
            }
            if RELU {
                v = _mm512_max_ps(v, zero);
            }
            _mm512_storeu_ps(row.add(c * 16), v);
        }
    }
}
