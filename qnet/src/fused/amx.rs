//! Matrix products in bf16 on AMX tiles (fp32 accumulation), for the
//! reduced-precision option ([`super::Isa::AmxBf16`]); everything else as
//! the AVX-512 kernels do it, in fp32.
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

forward_kernels!(Amx, gemm, avx512::attention, avx512::add_norm);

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
        || w.bf16.len() != k * n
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
    let wb = w.bf16.as_ptr();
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
