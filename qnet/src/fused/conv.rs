//! The heightmap encoder's forward pass without gradients (the target
//! network's max, action choice) on AVX-512. Each layer's input keeps a
//! zero border, so a 3x3 convolution (padding 1, stride 1) on maps whose
//! rows are whole 16-pixel vectors is direct: every output vector sums the
//! nine shifted input vectors of each input channel times broadcast
//! weights. The small maps (8 x 8, 4 x 4) go through an im2col copy and
//! the token kernels' feature-major product ([`super::columns`]). ReLU as
//! the result is stored, then 2x2 max pooling (vectorised), or 4x4 average
//! pooling after the last layer. The same math as libtorch's `conv2d` to
//! float rounding (both ways sum bias and inputs in one order); images go
//! to threads whole.

use std::sync::Mutex;

use super::{columns, Dense};

/// One 3x3 convolution, padding 1, stride 1, with ReLU.
#[derive(Clone, Debug)]
pub struct ConvLayer {
    pub cin: usize,
    pub cout: usize,
    /// `cin * 9 -> cout`, inputs in PyTorch's weight order `(ci, dy, dx)`.
    pub dense: Dense,
}

impl ConvLayer {
    /// From PyTorch's `cout x cin x 3 x 3` weight (row-major) and bias.
    /// Panics on inconsistent shapes or a `cout` that is not a multiple of
    /// 4 (the product's row blocks).
    pub fn from_torch(w: &[f32], b: &[f32], cin: usize, cout: usize) -> Self {
        assert!(cout.is_multiple_of(4), "output channels in fours");
        let k = cin * 9;
        ConvLayer {
            cin,
            cout,
            dense: Dense::from_torch(w, cout, k, 0, k, Some(b)),
        }
    }
}

/// The encoder: 3x3 convolutions with ReLU, 2x2 max pooling after each
/// but the last, 4x4 average pooling after the last (which must leave a
/// 4 x 4 map).
#[derive(Clone, Debug)]
pub struct ConvStack {
    pub layers: Vec<ConvLayer>,
}

/// Per-thread buffers kept between calls, so that no call pays for
/// allocating and zeroing them (action choice encodes one image per call,
/// a target max 128 on scoped threads that end with the call).
static POOL: Mutex<Vec<Buffers>> = Mutex::new(Vec::new());

#[derive(Default)]
struct Buffers {
    col: Vec<f32>,
    out: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
}

impl Buffers {
    /// One from the pool (or a new one), at least as large as `stack`
    /// needs for `size x size` images.
    fn take(stack: &ConvStack, size: usize) -> Buffers {
        let mut b = POOL
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .pop()
            .unwrap_or_default();
        let (mut col, mut out, mut map) = (0, 0, 0);
        let mut s = size;
        for l in &stack.layers {
            let p = s * s;
            if !direct(s) {
                col = col.max(l.cin * 9 * p);
            }
            out = out.max(l.cout * p);
            let h = s / 2;
            map = map
                .max(l.cin * (s + 2) * (s + 2))
                .max(l.cout * (h + 2) * (h + 2));
            s = h;
        }
        let grow = |v: &mut Vec<f32>, n: usize| {
            if v.len() < n {
                v.resize(n, 0.0);
            }
        };
        grow(&mut b.col, col);
        grow(&mut b.out, out);
        grow(&mut b.a, map);
        grow(&mut b.b, map);
        b
    }

    /// Back to the pool.
    fn give(self) {
        POOL.lock().unwrap_or_else(|e| e.into_inner()).push(self);
    }
}

impl ConvStack {
    /// Output features per image (the last layer's channels).
    pub fn out_dim(&self) -> usize {
        self.layers.last().map_or(0, |l| l.cout)
    }

    /// Encodes `n` images (`n x cin x size x size`, row-major) into
    /// `n x out_dim` on at most `threads` threads (blocks until done).
    /// Panics if the CPU lacks AVX-512F (callers check
    /// [`super::Isa::supported`]) or on inconsistent shapes.
    pub fn forward(&self, x: &[f32], n: usize, size: usize, threads: usize) -> Vec<f32> {
        assert!(super::Isa::Avx512.supported(), "the encoder needs AVX-512");
        let first = self.layers.first().expect("at least one layer");
        let per_image = first.cin * size * size;
        assert_eq!(x.len(), n * per_image, "input shape");
        assert_eq!(size >> (self.layers.len() - 1), 4, "the last map is 4 x 4");
        for w in self.layers.windows(2) {
            assert_eq!(w[0].cout, w[1].cin, "layer widths");
        }
        let od = self.out_dim();
        let mut out = vec![0.0f32; n * od];
        let threads = threads.clamp(1, n.max(1));
        let per = n.div_ceil(threads).max(1);
        let work = |xs: &[f32], os: &mut [f32]| {
            let mut buf = Buffers::take(self, size);
            for (img, o) in xs.chunks(per_image).zip(os.chunks_mut(od)) {
                self.image(img, size, o, &mut buf);
            }
            buf.give();
        };
        std::thread::scope(|sc| {
            let mut parts = x.chunks(per * per_image).zip(out.chunks_mut(per * od));
            let mine = parts.next();
            for (xs, os) in parts {
                sc.spawn(move || work(xs, os));
            }
            if let Some((xs, os)) = mine {
                work(xs, os);
            }
        });
        out
    }

    /// One image through every layer into `o` (`out_dim`); `buf` as
    /// [`Buffers::take`] sized it. Each layer's input is kept with a zero
    /// border (`(s + 2)^2` per channel), so no product tests for the map's
    /// edge.
    fn image(&self, img: &[f32], size: usize, o: &mut [f32], buf: &mut Buffers) {
        let Buffers { col, out, a, b } = buf;
        let first = &self.layers[0];
        pad(img, first.cin, size, a);
        let mut s = size;
        let last = self.layers.len() - 1;
        for (li, l) in self.layers.iter().enumerate() {
            let p = s * s;
            let out = &mut out[..l.cout * p];
            if direct(s) {
                // SAFETY: `forward` checked AVX-512F; `a` holds `cin`
                // padded maps, `out` `cout` maps of `s x s`, `cout` is a
                // multiple of 4 and `s` of 16.
                unsafe { conv_direct(a, s, l, out) };
            } else {
                let k = l.cin * 9;
                let col = &mut col[..k * p];
                im2col(a, l.cin, s, col);
                // SAFETY: `forward` checked AVX-512F; `col` holds `k` rows
                // of `p` (a multiple of 16, since `s` is at least 4), `out`
                // `cout` rows of `p`, and the layer's rows are in fours.
                unsafe { columns::gemm_relu(col.as_ptr(), p, p / 16, &l.dense, out.as_mut_ptr()) };
            }
            if li < last {
                let h = s / 2;
                max_pool2(out, l.cout, s, b);
                std::mem::swap(a, b);
                s = h;
            } else {
                let inv = 1.0 / p as f32;
                for (c, v) in o.iter_mut().enumerate() {
                    *v = out[c * p..(c + 1) * p].iter().sum::<f32>() * inv;
                }
            }
        }
    }
}

/// Whether a layer on `s x s` maps runs as a direct convolution (rows of
/// whole 16-pixel vectors) rather than im2col and a product.
fn direct(s: usize) -> bool {
    s.is_multiple_of(16)
}

/// `c` maps of `s x s` into `out` with a zero border: `(s + 2)^2` each.
fn pad(x: &[f32], c: usize, s: usize, out: &mut [f32]) {
    let w = s + 2;
    for ch in 0..c {
        let dst = &mut out[ch * w * w..(ch + 1) * w * w];
        dst[..w].fill(0.0);
        dst[(w - 1) * w..].fill(0.0);
        for y in 0..s {
            let row = &mut dst[(y + 1) * w..(y + 2) * w];
            row[0] = 0.0;
            row[w - 1] = 0.0;
            row[1..=s].copy_from_slice(&x[ch * s * s + y * s..][..s]);
        }
    }
}

/// `col[(ci * 9 + dy * 3 + dx) * s * s + y * s + x] = x[ci][y + dy][x + dx]`
/// from `cin` padded maps ([`pad`]).
fn im2col(x: &[f32], cin: usize, s: usize, col: &mut [f32]) {
    let (p, w) = (s * s, s + 2);
    for ci in 0..cin {
        let plane = &x[ci * w * w..(ci + 1) * w * w];
        for dy in 0..3 {
            for dx in 0..3 {
                let row = &mut col[(ci * 9 + dy * 3 + dx) * p..][..p];
                for y in 0..s {
                    let src = &plane[(y + dy) * w + dx..][..s];
                    for (d, &v) in row[y * s..(y + 1) * s].iter_mut().zip(src) {
                        *d = v;
                    }
                }
            }
        }
    }
}

/// One convolution with ReLU straight from the padded input (`cin` maps
/// of `(s + 2)^2`) into `out` (`cout` maps of `s x s`): each output vector
/// of 16 pixels sums the 9 shifted input vectors of every input channel,
/// in the im2col product's order (bias first, then input `ci * 9 + dy * 3
/// + dx`), so the two ways give the same values.
///
/// # Safety
///
/// The CPU must have AVX-512F; `s` a multiple of 16, `cout` of 4.
#[target_feature(enable = "avx512f")]
unsafe fn conv_direct(x: &[f32], s: usize, l: &ConvLayer, out: &mut [f32]) {
    let (cin, cout, w) = (l.cin, l.cout, s + 2);
    assert!(s.is_multiple_of(16) && cout.is_multiple_of(4));
    assert!(x.len() >= cin * w * w && out.len() >= cout * s * s);
    assert!(l.dense.k == cin * 9 && l.dense.n == cout);
    let vecs = s / 16;
    let (xp, op) = (x.as_ptr(), out.as_mut_ptr());
    for y in 0..s {
        let mut co = 0;
        while co < cout {
            let mut v = 0;
            if cout - co >= 8 {
                while v + 2 <= vecs {
                    conv_block::<8, 2>(xp, w, s, l, co, y, v * 16, op);
                    v += 2;
                }
                if v < vecs {
                    conv_block::<8, 1>(xp, w, s, l, co, y, v * 16, op);
                }
                co += 8;
            } else {
                while v + 4 <= vecs {
                    conv_block::<4, 4>(xp, w, s, l, co, y, v * 16, op);
                    v += 4;
                }
                while v < vecs {
                    conv_block::<4, 1>(xp, w, s, l, co, y, v * 16, op);
                    v += 1;
                }
                co += 4;
            }
        }
    }
}

/// Output channels `co..co + CO` at row `y`, pixels `x0..x0 + 16 V`.
#[target_feature(enable = "avx512f")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn conv_block<const CO: usize, const V: usize>(
    x: *const f32,
    w: usize,
    s: usize,
    l: &ConvLayer,
    co: usize,
    y: usize,
    x0: usize,
    out: *mut f32,
) {
    use std::arch::x86_64::*;
    let n = l.dense.n;
    let wt = l.dense.wt.as_ptr();
    let b = l.dense.b.as_ptr();
    let mut acc = [[_mm512_setzero_ps(); V]; CO];
    for (c, row) in acc.iter_mut().enumerate() {
        *row = [_mm512_set1_ps(*b.add(co + c)); V];
    }
    for ci in 0..l.cin {
        for dy in 0..3 {
            let row = x.add(ci * w * w + (y + dy) * w + x0);
            for dx in 0..3 {
                let xv: [__m512; V] =
                    std::array::from_fn(|v| _mm512_loadu_ps(row.add(dx + v * 16)));
                let wr = wt.add((ci * 9 + dy * 3 + dx) * n + co);
                for (c, a) in acc.iter_mut().enumerate() {
                    let wv = _mm512_set1_ps(*wr.add(c));
                    for v in 0..V {
                        a[v] = _mm512_fmadd_ps(wv, xv[v], a[v]);
                    }
                }
            }
        }
    }
    let zero = _mm512_setzero_ps();
    for (c, a) in acc.iter().enumerate() {
        let dst = out.add((co + c) * s * s + y * s + x0);
        for (v, &a) in a.iter().enumerate() {
            _mm512_storeu_ps(dst.add(v * 16), _mm512_max_ps(a, zero));
        }
    }
}

/// 2x2 max pooling, stride 2, of `c` maps of `s x s` into `c` padded maps
/// of `s/2` ([`pad`]'s layout, the border zero).
fn max_pool2(x: &[f32], c: usize, s: usize, out: &mut [f32]) {
    let h = s / 2;
    let w = h + 2;
    for ch in 0..c {
        let plane = &x[ch * s * s..(ch + 1) * s * s];
        let dst = &mut out[ch * w * w..(ch + 1) * w * w];
        dst[..w].fill(0.0);
        dst[(w - 1) * w..].fill(0.0);
        for y in 0..h {
            let (r0, r1) = (&plane[2 * y * s..][..s], &plane[(2 * y + 1) * s..][..s]);
            let row = &mut dst[(y + 1) * w..(y + 2) * w];
            row[0] = 0.0;
            row[w - 1] = 0.0;
            let mut done = 0;
            if h.is_multiple_of(16) {
                // SAFETY: AVX-512F (`forward` checked it); 32 inputs of
                // each row and 16 outputs at a time, inside the slices.
                unsafe { max_pool_row(r0, r1, &mut row[1..=h]) };
                done = h;
            }
            for (xx, d) in row[1..=h].iter_mut().enumerate().skip(done) {
                let m0 = r0[2 * xx].max(r0[2 * xx + 1]);
                let m1 = r1[2 * xx].max(r1[2 * xx + 1]);
                *d = m0.max(m1);
            }
        }
    }
}

/// `d[i] = max(r0[2i], r0[2i + 1], r1[2i], r1[2i + 1])`, 16 outputs at a
/// time (`d.len()` a multiple of 16, the rows twice as long).
#[target_feature(enable = "avx512f")]
unsafe fn max_pool_row(r0: &[f32], r1: &[f32], d: &mut [f32]) {
    use std::arch::x86_64::*;
    assert!(d.len().is_multiple_of(16) && r0.len() >= 2 * d.len() && r1.len() >= 2 * d.len());
    let even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
    let odd = _mm512_set_epi32(31, 29, 27, 25, 23, 21, 19, 17, 15, 13, 11, 9, 7, 5, 3, 1);
    for i in (0..d.len()).step_by(16) {
        let (p0, p1) = (r0.as_ptr().add(2 * i), r1.as_ptr().add(2 * i));
        let lo = _mm512_max_ps(_mm512_loadu_ps(p0), _mm512_loadu_ps(p1));
        let hi = _mm512_max_ps(_mm512_loadu_ps(p0.add(16)), _mm512_loadu_ps(p1.add(16)));
        let m = _mm512_max_ps(
            _mm512_permutex2var_ps(lo, even, hi),
            _mm512_permutex2var_ps(lo, odd, hi),
        );
        _mm512_storeu_ps(d.as_mut_ptr().add(i), m);
    }
}
