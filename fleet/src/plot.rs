//! Training-curve plots as PNG, without a plotting library: a line chart
//! on a white canvas with axes, min/max tick labels (a built-in 3x5 digit
//! font, scaled) and the data as a polyline. PNG written with stored
//! (uncompressed) deflate blocks, CRC-32 and Adler-32.

use std::path::Path;

const W: usize = 640;
const H: usize = 400;
const LEFT: usize = 70;
const RIGHT: usize = 20;
const TOP: usize = 20;
const BOTTOM: usize = 40;

/// Glyphs 3 wide, 5 high, row-major bits (MSB first within each row of 3).
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [0b111, 0b101, 0b101, 0b101, 0b111],
        '1' => [0b010, 0b110, 0b010, 0b010, 0b111],
        '2' => [0b111, 0b001, 0b111, 0b100, 0b111],
        '3' => [0b111, 0b001, 0b111, 0b001, 0b111],
        '4' => [0b101, 0b101, 0b111, 0b001, 0b001],
        '5' => [0b111, 0b100, 0b111, 0b001, 0b111],
        '6' => [0b111, 0b100, 0b111, 0b101, 0b111],
        '7' => [0b111, 0b001, 0b010, 0b010, 0b010],
        '8' => [0b111, 0b101, 0b111, 0b101, 0b111],
        '9' => [0b111, 0b101, 0b111, 0b001, 0b111],
        '.' => [0b000, 0b000, 0b000, 0b000, 0b010],
        '-' => [0b000, 0b000, 0b111, 0b000, 0b000],
        _ => return None,
    })
}

struct Canvas {
    px: Vec<[u8; 3]>,
}

impl Canvas {
    fn new() -> Self {
        Self {
            px: vec![[255, 255, 255]; W * H],
        }
    }

    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if (0..W as i64).contains(&x) && (0..H as i64).contains(&y) {
            self.px[y as usize * W + x as usize] = c;
        }
    }

    fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: [u8; 3]) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.set(x, y, c);
            self.set(x, y + 1, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Digits, '.', '-' at (x, y) (top left), scale 2.
    fn text(&mut self, x: i64, y: i64, s: &str) {
        let mut cx = x;
        for ch in s.chars() {
            if let Some(g) = glyph(ch) {
                for (r, bits) in g.iter().enumerate() {
                    for col in 0..3 {
                        if bits & (0b100 >> col) != 0 {
                            for (ox, oy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                                self.set(cx + 2 * col + ox, y + 2 * r as i64 + oy, [0, 0, 0]);
                            }
                        }
                    }
                }
            }
            cx += 8;
        }
    }
}

fn label(v: f64) -> String {
    if v.abs() >= 1000.0 || v == v.trunc() {
        format!("{v:.0}")
    } else {
        format!("{v:.3}")
    }
}

/// Draws `points` (x, y) as a line chart into `path` (PNG). Axes span the
/// data; the corners carry the min and max of each axis.
pub fn line_chart(path: &Path, points: &[(f64, f64)]) -> std::io::Result<()> {
    let mut c = Canvas::new();
    let (x0, y0) = (LEFT as i64, (H - BOTTOM) as i64);
    let (x1, y1) = ((W - RIGHT) as i64, TOP as i64);
    c.line((x0, y0), (x1, y0), [0, 0, 0]);
    c.line((x0, y0), (x0, y1), [0, 0, 0]);
    let pts: Vec<(f64, f64)> = points
        .iter()
        .copied()
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    if !pts.is_empty() {
        let (mut xmin, mut xmax) = (f64::MAX, f64::MIN);
        let (mut ymin, mut ymax) = (f64::MAX, f64::MIN);
        for (x, y) in &pts {
            xmin = xmin.min(*x);
            xmax = xmax.max(*x);
            ymin = ymin.min(*y);
            ymax = ymax.max(*y);
        }
        if xmax - xmin < 1e-12 {
            xmax = xmin + 1.0;
        }
        if ymax - ymin < 1e-12 {
            ymax = ymin + 1.0;
        }
        let map = |(x, y): (f64, f64)| {
            (
                x0 + ((x - xmin) / (xmax - xmin) * (x1 - x0) as f64).round() as i64,
                y0 - ((y - ymin) / (ymax - ymin) * (y0 - y1) as f64).round() as i64,
            )
        };
        for w in pts.windows(2) {
            c.line(map(w[0]), map(w[1]), [31, 119, 180]);
        }
        if pts.len() == 1 {
            let (x, y) = map(pts[0]);
            c.line((x - 2, y), (x + 2, y), [31, 119, 180]);
        }
        c.text(4, y0 - 10, &label(ymin));
        c.text(4, y1, &label(ymax));
        c.text(x0, y0 + 10, &label(xmin));
        c.text(x1 - 8 * label(xmax).len() as i64, y0 + 10, &label(xmax));
    }
    std::fs::write(path, encode_png(&c.px))
}

/// Bar colours, one per method in order (the legend is the caller's list).
pub const PALETTE: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
];

/// Draws grouped bars into `path` (PNG): one panel per metric side by
/// side, in each one bar per method (colour `PALETTE[i]`, in order) of
/// height `mean` with a whisker of +-`ci`, and the mean written above it.
/// Each panel's axis starts at 0 and ends at its largest mean + ci.
pub fn bar_chart(path: &Path, panels: &[Vec<(f64, f64)>]) -> std::io::Result<()> {
    let mut c = Canvas::new();
    let n = panels.len().max(1) as i64;
    let (y0, y1) = ((H - BOTTOM) as i64, (TOP + 20) as i64);
    let span = (W - LEFT / 2 - RIGHT) as i64 / n;
    for (k, bars) in panels.iter().enumerate() {
        let x0 = (LEFT / 2) as i64 + k as i64 * span;
        let x1 = x0 + span - 20;
        c.line((x0, y0), (x1, y0), [0, 0, 0]);
        c.line((x0, y0), (x0, y1), [0, 0, 0]);
        let top = bars
            .iter()
            .map(|(m, ci)| m + ci)
            .filter(|v| v.is_finite())
            .fold(1e-9f64, f64::max);
        c.text(x0 + 4, y1 - 14, &label(top));
        let slot = (x1 - x0) / bars.len().max(1) as i64;
        let map = |v: f64| y0 - ((v / top).clamp(0.0, 1.0) * (y0 - y1) as f64).round() as i64;
        for (i, (m, ci)) in bars.iter().enumerate() {
            if !m.is_finite() {
                continue;
            }
            let colour = PALETTE[i % PALETTE.len()];
            let (bx0, bx1) = (x0 + i as i64 * slot + 6, x0 + (i as i64 + 1) * slot - 6);
            let yt = map(*m);
            for y in yt..y0 {
                c.line((bx0, y), (bx1, y), colour);
            }
            let mid = (bx0 + bx1) / 2;
            let (lo, hi) = (map(m - ci), map(m + ci));
            c.line((mid, lo), (mid, hi), [0, 0, 0]);
            c.line((mid - 4, hi), (mid + 4, hi), [0, 0, 0]);
            c.line((mid - 4, lo), (mid + 4, lo), [0, 0, 0]);
            let text = format!("{m:.3}");
            c.text(mid - 4 * text.len() as i64, y0 + 10, &text);
        }
    }
    std::fs::write(path, encode_png(&c.px))
}

fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let mut h = crc32fast::Hasher::new();
    h.update(kind);
    h.update(data);
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    out.extend_from_slice(&h.finalize().to_be_bytes());
}

fn encode_png(px: &[[u8; 3]]) -> Vec<u8> {
    let mut raw = Vec::with_capacity(H * (1 + 3 * W));
    for row in px.chunks(W) {
        raw.push(0); // filter: none
        for p in row {
            raw.extend_from_slice(p);
        }
    }
    // zlib: header, stored deflate blocks, Adler-32.
    let mut z = vec![0x78, 0x01];
    let blocks: Vec<&[u8]> = raw.chunks(65_535).collect();
    for (i, b) in blocks.iter().enumerate() {
        z.push(u8::from(i + 1 == blocks.len()));
        z.extend_from_slice(&(b.len() as u16).to_le_bytes());
        z.extend_from_slice(&(!(b.len() as u16)).to_le_bytes());
        z.extend_from_slice(b);
    }
    let (mut a, mut b) = (1u32, 0u32);
    for byte in &raw {
        a = (a + *byte as u32) % 65_521;
        b = (b + a) % 65_521;
    }
    z.extend_from_slice(&((b << 16) | a).to_be_bytes());
    let mut out = vec![0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&(W as u32).to_be_bytes());
    ihdr.extend_from_slice(&(H as u32).to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]); // 8-bit RGB
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(&mut out, b"IDAT", &z);
    chunk(&mut out, b"IEND", &[]);
    out
}

/// Writes the run's curves from `metrics.csv` and `eval.csv` as PNG files
/// (`plot-<column>.png`); returns the files written.
pub fn plot_run(run_dir: &Path) -> std::io::Result<Vec<std::path::PathBuf>> {
    let mut written = Vec::new();
    for (file, x, ys) in [
        (
            "metrics.csv",
            "iteration",
            &[
                "loss",
                "q_mean",
                "mean_return",
                "mean_translation",
                "updates_per_s",
                "env_steps_per_s",
            ][..],
        ),
        (
            "eval.csv",
            "iteration",
            &["translation", "velocity", "target_out_rate"][..],
        ),
    ] {
        let Ok(text) = std::fs::read_to_string(run_dir.join(file)) else {
            continue;
        };
        let mut lines = text.lines();
        let Some(header) = lines.next() else { continue };
        let cols: Vec<&str> = header.split(',').collect();
        let rows: Vec<Vec<f64>> = lines
            .map(|l| {
                l.split(',')
                    .map(|v| v.parse().unwrap_or(f64::NAN))
                    .collect()
            })
            .collect();
        let Some(xi) = cols.iter().position(|c| *c == x) else {
            continue;
        };
        for y in ys {
            let Some(yi) = cols.iter().position(|c| c == y) else {
                continue;
            };
            let pts: Vec<(f64, f64)> = rows
                .iter()
                .filter(|r| r.len() > xi.max(yi))
                .map(|r| (r[xi], r[yi]))
                .collect();
            let prefix = if file == "eval.csv" { "eval-" } else { "" };
            let path = run_dir.join(format!("plot-{prefix}{y}.png"));
            line_chart(&path, &pts)?;
            written.push(path);
        }
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chart_is_a_valid_png_with_the_line_drawn() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.png");
        let pts: Vec<(f64, f64)> = (0..50)
            .map(|i| (i as f64, (i as f64 / 5.0).sin()))
            .collect();
        line_chart(&p, &pts).unwrap();
        let b = std::fs::read(&p).unwrap();
        assert_eq!(&b[..8], &[0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a]);
        assert_eq!(&b[12..16], b"IHDR");
        assert_eq!(u32::from_be_bytes(b[16..20].try_into().unwrap()), W as u32);
        // The line's colour appears in the pixel data (stored blocks keep bytes as is).
        assert!(b.windows(3).any(|w| w == [31, 119, 180]));
        // IEND closes the file.
        assert_eq!(&b[b.len() - 8..b.len() - 4], b"IEND");
    }
}
