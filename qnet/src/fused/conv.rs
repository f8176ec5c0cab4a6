//! The heightmap encoder's forward pass without gradients (the target
//! network's max, action choice) on AVX-512: each 3x3 convolution is an
//! im2col copy and one feature-major matrix product (the token kernels'
//! [`super::columns`] product: output channels x 16-pixel vectors, bias and
//! ReLU as the block is stored), then 2x2 max pooling, or 4x4 average
//! pooling after the last. The same math as libtorch's `conv2d` (padding
//! 1, stride 1) to float rounding; images go to threads whole.

use std::cell::RefCell;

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

thread_local! {
    /// The calling thread's buffers, kept between calls (action choice
    /// encodes one image per call).
    static BUFFERS: RefCell<Buffers> = RefCell::new(Buffers::default());
}

#[derive(Default)]
struct Buffers {
    col: Vec<f32>,
    out: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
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
        let work = |xs: &[f32], os: &mut [f32], buf: &mut Buffers| {
            for (img, o) in xs.chunks(per_image).zip(os.chunks_mut(od)) {
                self.image(img, size, o, buf);
            }
        };
        if threads == 1 {
            BUFFERS.with(|b| work(x, &mut out, &mut b.borrow_mut()));
        } else {
            std::thread::scope(|sc| {
                let mut parts = x.chunks(per * per_image).zip(out.chunks_mut(per * od));
                let mine = parts.next();
                for (xs, os) in parts {
                    sc.spawn(move || work(xs, os, &mut Buffers::default()));
                }
                if let Some((xs, os)) = mine {
                    BUFFERS.with(|b| work(xs, os, &mut b.borrow_mut()));
                }
            });
        }
        out
    }

    /// One image through every layer into `o` (`out_dim`).
    fn image(&self, img: &[f32], size: usize, o: &mut [f32], buf: &mut Buffers) {
        let Buffers { col, out, a, b } = buf;
        a.clear();
        a.extend_from_slice(img);
        let mut s = size;
        let last = self.layers.len() - 1;
        for (li, l) in self.layers.iter().enumerate() {
            let p = s * s;
            let k = l.cin * 9;
            col.resize(k * p, 0.0);
            out.resize(l.cout * p, 0.0);
            im2col(a, l.cin, s, col);
            // SAFETY: `forward` checked AVX-512F; `col` holds `k` rows of
            // `p` (a multiple of 16, since `s` is at least 4), `out`
            // `cout` rows of `p`, and the layer's rows are in fours.
            unsafe { columns::gemm_relu(col.as_ptr(), p, p / 16, &l.dense, out.as_mut_ptr()) };
            if li < last {
                let h = s / 2;
                b.resize(l.cout * h * h, 0.0);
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

/// `col[(ci * 9 + dy * 3 + dx) * s * s + y * s + x] = x[ci][y + dy - 1][x + dx - 1]`,
/// zero outside the map.
fn im2col(x: &[f32], cin: usize, s: usize, col: &mut [f32]) {
    let p = s * s;
    for ci in 0..cin {
        let plane = &x[ci * p..(ci + 1) * p];
        for dy in 0..3 {
            for dx in 0..3 {
                let row = &mut col[(ci * 9 + dy * 3 + dx) * p..][..p];
                for y in 0..s {
                    let dst = &mut row[y * s..(y + 1) * s];
                    let sy = y + dy;
                    if sy == 0 || sy > s {
                        dst.fill(0.0);
                        continue;
                    }
                    let src = &plane[(sy - 1) * s..sy * s];
                    match dx {
                        0 => {
                            dst[0] = 0.0;
                            dst[1..].copy_from_slice(&src[..s - 1]);
                        }
                        1 => dst.copy_from_slice(src),
                        _ => {
                            dst[..s - 1].copy_from_slice(&src[1..]);
                            dst[s - 1] = 0.0;
                        }
                    }
                }
            }
        }
    }
}

/// 2x2 max pooling, stride 2, of `c` maps of `s x s` into `c` of `s/2`.
fn max_pool2(x: &[f32], c: usize, s: usize, out: &mut [f32]) {
    let h = s / 2;
    for ch in 0..c {
        let plane = &x[ch * s * s..(ch + 1) * s * s];
        let dst = &mut out[ch * h * h..(ch + 1) * h * h];
        for y in 0..h {
            let (r0, r1) = (&plane[2 * y * s..], &plane[(2 * y + 1) * s..]);
            for xx in 0..h {
                let m0 = r0[2 * xx].max(r0[2 * xx + 1]);
                let m1 = r1[2 * xx].max(r1[2 * xx + 1]);
                dst[y * h + xx] = m0.max(m1);
            }
        }
    }
}
