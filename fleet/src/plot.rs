//! Plots as PNG through `plotters`: the training curves of a run directory
//! (a line chart per column, with title, axis labels and units, legend) and
//! the evaluation bar chart (a panel per metric, a bar per method with its
//! 95 % interval as an error bar).
//!
//! Text is drawn with a TrueType font read once from the system (DejaVu
//! Sans, Debian's `fonts-dejavu-core`, which `make setup` installs) or from
//! the file `SAFEPICKING_FONT` names; without one, plotting fails with that
//! advice rather than drawing a chart without words.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::eval::EvalPoint;
use crate::runlog::{self, MetricsRow};

const SIZE: (u32, u32) = (800, 500);

/// Where the font is looked for (after `SAFEPICKING_FONT`).
pub const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Plotting failures.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error(
        "no font for the plots' text: install Debian's fonts-dejavu-core (`make setup` does) or set SAFEPICKING_FONT to a .ttf file (looked in {0})"
    )]
    NoFont(String),
    #[error("drawing {}: {msg}", path.display())]
    Draw { path: PathBuf, msg: String },
    #[error(transparent)]
    Log(#[from] Box<crate::FleetError>),
}

/// Bar colours, one per method in order.
pub const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// Registers the font as "sans-serif" (once per process).
fn font() -> Result<(), PlotError> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let mut tried: Vec<String> = std::env::var("SAFEPICKING_FONT").into_iter().collect();
        tried.extend(FONT_PATHS.iter().map(|p| p.to_string()));
        for p in &tried {
            if let Ok(bytes) = std::fs::read(p) {
                // Registered fonts live as long as the process.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return Ok(());
                }
            }
        }
        Err(tried.join(", "))
    })
    .clone()
    .map_err(PlotError::NoFont)
}

fn draw_error(path: &Path) -> impl Fn(String) -> PlotError + '_ {
    move |msg| PlotError::Draw {
        path: path.to_path_buf(),
        msg,
    }
}

/// Draws `series` (each a name and its (x, y) points) as lines into
/// `path`, with `title` and axis labels `x_label` / `y_label` (units in the
/// label, e.g. "translation (m)"). Axes span the finite data.
pub fn line_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(&str, Vec<(f64, f64)>)],
) -> Result<(), PlotError> {
    font()?;
    let e = draw_error(path);
    let finite: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|(_, p)| p.iter().copied())
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    let span = |v: &mut dyn Iterator<Item = f64>| {
        let (lo, hi) = v.fold((f64::MAX, f64::MIN), |(a, b), x| (a.min(x), b.max(x)));
        match (lo <= hi, hi - lo < 1e-12) {
            (false, _) => (0.0, 1.0),
            (true, true) => (lo - 0.5, hi + 0.5),
            (true, false) => (lo, hi + (hi - lo) * 0.02),
        }
    };
    let (x0, x1) = span(&mut finite.iter().map(|p| p.0));
    let (y0, y1) = span(&mut finite.iter().map(|p| p.1));
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(72)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|x| e(x.to_string()))?;
    chart
        .configure_mesh()
        .max_light_lines(2)
        .x_label_formatter(&|v| format!("{v:.0}"))
        .x_desc(x_label)
        .y_desc(y_label)
        .label_style(("sans-serif", 14))
        .axis_desc_style(("sans-serif", 16))
        .draw()
        .map_err(|x| e(x.to_string()))?;
    for (i, (name, pts)) in series.iter().enumerate() {
        let colour = PALETTE[i % PALETTE.len()];
        let pts: Vec<(f64, f64)> = pts
            .iter()
            .copied()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), colour.stroke_width(2)))
            .map_err(|x| e(x.to_string()))?
            .label(*name)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2)));
        // Markers where points are few (one evaluation is one point).
        if pts.len() <= 30 {
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 3, colour.filled())))
                .map_err(|x| e(x.to_string()))?;
        }
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(|x| e(x.to_string()))?;
    root.present().map_err(|x| e(x.to_string()))
}

/// One panel of [`bar_chart`]: a metric over the methods.
pub struct Panel<'a> {
    /// The metric with its unit, e.g. "translation (m)".
    pub metric: &'a str,
    /// (mean, half-width of its 95 % interval) per method, in `methods` order.
    pub bars: Vec<(f64, f64)>,
}

/// Draws `panels` side by side into `path` under `title`: in each one bar
/// per method (colour `PALETTE[i]`) of height `mean` with an error bar of
/// +-`ci` and the mean written above it; the method names in each panel's
/// legend and the metric as its axis label.
pub fn bar_chart(
    path: &Path,
    title: &str,
    methods: &[String],
    panels: &[Panel],
) -> Result<(), PlotError> {
    font()?;
    let e = draw_error(path);
    let root = BitMapBackend::new(path, (SIZE.0.max(420 * panels.len() as u32), SIZE.1))
        .into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    let root = root
        .titled(title, ("sans-serif", 24))
        .map_err(|x| e(x.to_string()))?;
    let n = methods.len().max(1);
    for (area, panel) in root
        .split_evenly((1, panels.len().max(1)))
        .iter()
        .zip(panels)
    {
        let top = panel
            .bars
            .iter()
            .map(|(m, ci)| m + ci)
            .filter(|v| v.is_finite())
            .fold(1e-9f64, f64::max)
            // Room for the value labels and the legend.
            * (1.25 + 0.08 * n as f64);
        let mut chart = ChartBuilder::on(area)
            .margin(12)
            .x_label_area_size(10)
            .y_label_area_size(64)
            .build_cartesian_2d(0.0..n as f64, 0.0..top)
            .map_err(|x| e(x.to_string()))?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .disable_x_axis()
            .y_max_light_lines(1)
            .y_desc(panel.metric)
            .label_style(("sans-serif", 13))
            .axis_desc_style(("sans-serif", 16))
            .draw()
            .map_err(|x| e(x.to_string()))?;
        for (i, &(m, ci)) in panel.bars.iter().enumerate() {
            if !m.is_finite() {
                continue;
            }
            let colour = PALETTE[i % PALETTE.len()];
            let x = i as f64;
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x + 0.12, 0.0), (x + 0.88, m)],
                    colour.filled(),
                )))
                .map_err(|x| e(x.to_string()))?
                .label(methods.get(i).cloned().unwrap_or_default())
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 6), (x + 16, y + 6)], colour.filled())
                });
            let mid = x + 0.5;
            let ci = if ci.is_finite() { ci.max(0.0) } else { 0.0 };
            if ci > 0.0 {
                let (lo, hi) = ((m - ci).max(0.0), m + ci);
                let whisker = [
                    vec![(mid, lo), (mid, hi)],
                    vec![(mid - 0.08, hi), (mid + 0.08, hi)],
                    vec![(mid - 0.08, lo), (mid + 0.08, lo)],
                ];
                chart
                    .draw_series(
                        whisker
                            .into_iter()
                            .map(|p| PathElement::new(p, BLACK.stroke_width(2))),
                    )
                    .map_err(|x| e(x.to_string()))?;
            }
            let style = ("sans-serif", 13)
                .into_font()
                .color(&BLACK)
                .pos(Pos::new(HPos::Center, VPos::Bottom));
            chart
                .draw_series(std::iter::once(Text::new(
                    format!("{m:.3}"),
                    (mid, m + ci + top * 0.01),
                    style,
                )))
                .map_err(|x| e(x.to_string()))?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK)
            .label_font(("sans-serif", 13))
            .draw()
            .map_err(|x| e(x.to_string()))?;
    }
    root.present().map_err(|x| e(x.to_string()))
}

/// The curves of `metrics.csv`: (column, title, y label with unit).
const RUN_CURVES: [(&str, &str, &str); 6] = [
    ("loss", "Learner loss", "Huber loss of the TD error"),
    ("q_mean", "Mean Q of the taken actions", "Q"),
    (
        "mean_return",
        "Actors' mean return (last 100 episodes)",
        "return",
    ),
    (
        "mean_translation",
        "Actors' mean translation of the other objects",
        "translation (m)",
    ),
    ("updates_per_s", "Learner speed", "updates/s"),
    ("env_steps_per_s", "Actors' speed", "environment steps/s"),
];

/// The curves of `eval.csv`.
const EVAL_CURVES: [(&str, &str, &str); 3] = [
    (
        "translation",
        "Greedy policy on the validation piles: translation",
        "translation (m)",
    ),
    (
        "velocity",
        "Greedy policy on the validation piles: velocity",
        "velocity (m/s)",
    ),
    (
        "target_out_rate",
        "Greedy policy on the validation piles: target extracted",
        "share of episodes",
    ),
];

fn field<T: serde::Serialize>(row: &T, name: &str) -> f64 {
    serde_json::to_value(row)
        .ok()
        .and_then(|v| v[name].as_f64())
        .unwrap_or(f64::NAN)
}

/// Writes the run's curves from `metrics.csv` and `eval.csv` as PNG files
/// (`plot-<column>.png`, `plot-eval-<column>.png`) against the learner
/// iteration; a file that is missing is skipped. Returns the files written.
pub fn plot_run(run_dir: &Path) -> Result<Vec<PathBuf>, PlotError> {
    let mut written =
        curves::<MetricsRow>(run_dir, "metrics.csv", "", &RUN_CURVES, |r| r.iteration)?;
    written.extend(curves::<EvalPoint>(
        run_dir,
        "eval.csv",
        "eval-",
        &EVAL_CURVES,
        |r| r.iteration,
    )?);
    Ok(written)
}

/// Draws one column of `eval.csv` (`translation`, `velocity` or
/// `target_out_rate`) of several runs into `out`, a line per run named by
/// its label: the learning curves of seeds or networks side by side. Each
/// path is a run directory (its `eval.csv`) or such a file itself. Errors
/// on an unknown column or a missing file.
pub fn compare_runs(out: &Path, column: &str, runs: &[(String, PathBuf)]) -> Result<(), PlotError> {
    let (_, _, y) = EVAL_CURVES
        .iter()
        .find(|(c, _, _)| *c == column)
        .ok_or_else(|| PlotError::Draw {
            path: out.to_path_buf(),
            msg: format!(
                "unknown eval.csv column {column:?} (expected one of {})",
                EVAL_CURVES.map(|c| c.0).join(", ")
            ),
        })?;
    let mut series = Vec::with_capacity(runs.len());
    for (label, dir) in runs {
        let file = if dir.is_file() {
            dir.clone()
        } else {
            dir.join("eval.csv")
        };
        let rows: Vec<EvalPoint> = runlog::read(&file).map_err(Box::new)?;
        let pts = rows
            .iter()
            .map(|r| (r.iteration as f64, field(r, column)))
            .collect();
        series.push((label.as_str(), pts));
    }
    // The runs' evaluation piles may differ (say which in the labels).
    let title = format!("The evaluation actor's greedy policy: {column}");
    line_chart(out, &title, "learner iteration", y, &series)
}

/// One chart per curve of `file` in `run_dir` (nothing when it is missing)
/// against the learner iteration: `plot-{prefix}{column}.png`.
fn curves<T: serde::de::DeserializeOwned + serde::Serialize>(
    run_dir: &Path,
    file: &str,
    prefix: &str,
    curves: &[(&str, &str, &str)],
    iteration: impl Fn(&T) -> u64,
) -> Result<Vec<PathBuf>, PlotError> {
    let path = run_dir.join(file);
    if !path.is_file() {
        return Ok(Vec::new());
    }
    let rows: Vec<T> = runlog::read(&path).map_err(Box::new)?;
    let mut written = Vec::new();
    for (col, title, y) in curves {
        let pts = rows
            .iter()
            .map(|r| (iteration(r) as f64, field(r, col)))
            .collect();
        let out = run_dir.join(format!("plot-{prefix}{col}.png"));
        line_chart(&out, title, "learner iteration", y, &[(*col, pts)])?;
        written.push(out);
    }
    Ok(written)
}

/// One image of [`heightmaps`]: a `size x size` heightmap (m, row-major,
/// rows along -y), coloured by owner where `owner` is given (an object
/// index per pixel, `PALETTE` colours, brighter higher up), grey by height
/// otherwise.
pub struct HeightmapPanel<'a> {
    pub title: &'a str,
    pub heights: &'a [f32],
    pub owner: Option<&'a [Option<usize>]>,
}

/// Draws `panels` side by side into `path` (3 screen pixels per map
/// pixel, the height scale shared), each with its title. Panics if a
/// panel's lengths differ from `size * size`.
pub fn heightmaps(path: &Path, size: usize, panels: &[HeightmapPanel]) -> Result<(), PlotError> {
    font()?;
    let e = draw_error(path);
    let scale = 3u32;
    let side = size as u32 * scale;
    let (w, h) = (panels.len().max(1) as u32 * (side + 20) + 20, side + 60);
    let top = panels
        .iter()
        .flat_map(|p| p.heights.iter())
        .fold(0.0f32, |a, v| a.max(*v))
        .max(1e-3);
    let root = BitMapBackend::new(path, (w, h)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    for (k, p) in panels.iter().enumerate() {
        assert_eq!(p.heights.len(), size * size, "size x size heights");
        let x0 = 20 + k as i32 * (side as i32 + 20);
        let y0 = 40;
        root.draw(&Text::new(p.title, (x0, 12), ("sans-serif", 16)))
            .map_err(|x| e(x.to_string()))?;
        for (i, v) in p.heights.iter().enumerate() {
            let (r, c) = ((i / size) as i32, (i % size) as i32);
            let t = (v / top).clamp(0.0, 1.0) as f64;
            let colour = match p.owner.and_then(|o| o[i]) {
                Some(o) => {
                    let base = PALETTE[o % PALETTE.len()];
                    let f = 0.35 + 0.65 * t;
                    RGBColor(
                        (base.0 as f64 * f) as u8,
                        (base.1 as f64 * f) as u8,
                        (base.2 as f64 * f) as u8,
                    )
                }
                None => {
                    let g = (30.0 + 225.0 * t) as u8;
                    RGBColor(g, g, g)
                }
            };
            let (px, py) = (x0 + c * scale as i32, y0 + r * scale as i32);
            root.draw(&Rectangle::new(
                [(px, py), (px + scale as i32, py + scale as i32)],
                colour.filled(),
            ))
            .map_err(|x| e(x.to_string()))?;
        }
    }
    root.present().map_err(|x| e(x.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pixels that are not white in rows `rows` of the PNG at `p`, and its size.
    fn inked(p: &Path, rows: std::ops::Range<u32>) -> (usize, (u32, u32)) {
        let img = image::open(p).unwrap().to_rgb8();
        let n = img
            .enumerate_pixels()
            .filter(|(_, y, px)| rows.contains(y) && px.0 != [255, 255, 255])
            .count();
        (n, img.dimensions())
    }

    #[test]
    fn a_line_chart_decodes_and_carries_its_title_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let pts: Vec<(f64, f64)> = (0..50)
            .map(|i| (i as f64, (i as f64 / 5.0).sin()))
            .collect();
        let (with, without) = (dir.path().join("a.png"), dir.path().join("b.png"));
        line_chart(
            &with,
            "Learner loss",
            "iteration",
            "loss",
            &[("loss", pts.clone())],
        )
        .unwrap();
        line_chart(&without, "", "iteration", "loss", &[("loss", pts)]).unwrap();
        let (title_ink, size) = inked(&with, 0..30);
        assert_eq!(size, SIZE);
        assert!(title_ink > 100, "no title drawn: {title_ink} pixels");
        assert_eq!(inked(&without, 0..30).0, 0, "an empty title draws nothing");
        // The line's colour is in the picture.
        let img = image::open(&with).unwrap().to_rgb8();
        assert!(img.pixels().any(|p| p.0 == [31, 119, 180]));
    }

    #[test]
    fn a_bar_chart_decodes_with_a_bar_per_method() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bars.png");
        let methods = vec!["heuristic".to_string(), "learned".to_string()];
        bar_chart(
            &p,
            "Table I",
            &methods,
            &[
                Panel {
                    metric: "translation (m)",
                    bars: vec![(0.58, 0.03), (0.55, 0.02)],
                },
                Panel {
                    metric: "velocity (m/s)",
                    bars: vec![(1.79, 0.08), (1.70, f64::NAN)],
                },
            ],
        )
        .unwrap();
        let img = image::open(&p).unwrap().to_rgb8();
        for c in &PALETTE[..2] {
            assert!(img.pixels().any(|px| px.0 == [c.0, c.1, c.2]), "{c:?}");
        }
        assert!(inked(&p, 0..30).0 > 50, "no title");
    }
}
