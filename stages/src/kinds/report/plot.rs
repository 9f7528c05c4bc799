//! PNG figures for reports, drawn with plotters into an RGB buffer and encoded with our PNG
//! writer. Text uses DejaVu Sans, compiled into the binary (`stages/assets/`, its licence
//! beside it), so figures look the same on every machine and need no system fonts.

use plotters::prelude::*;
use plotters::style::{register_font, FontStyle};

use super::model_rows::ModelRows;
use crate::io::image::{encode_png, PngError, PngPixels};

static FONT: &[u8] = include_bytes!("../../../assets/DejaVuSans.ttf");
const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];
const W: u32 = 900;
const H: u32 = 480;

fn font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The bytes are a valid TTF compiled in; failure here is a build defect.
        register_font("sans-serif", FontStyle::Normal, FONT)
            .unwrap_or_else(|_| panic!("the bundled DejaVu Sans does not load"));
    });
}

fn color(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

/// What plotters reports when a figure cannot be drawn.
type DrawError = DrawingAreaErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>;

/// Why a figure was not made.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error(transparent)]
    Draw(#[from] DrawError),
    #[error("{0}")]
    Png(#[from] PngError),
    #[error("no learning-curve panel")]
    NoPanel,
    #[error("no frames")]
    NoFrames,
    #[error("frame {frame}: maps are not {width}x{height}")]
    FrameSize {
        frame: usize,
        width: usize,
        height: usize,
    },
}

type DrawResult = Result<(), PlotError>;

/// Draws into a fresh W x H white canvas and encodes it.
fn canvas(
    draw: impl FnOnce(&DrawingArea<BitMapBackend, plotters::coord::Shift>) -> DrawResult,
) -> Result<Vec<u8>, PlotError> {
    canvas_sized((W, H), draw)
}

fn canvas_sized(
    (w, h): (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend, plotters::coord::Shift>) -> DrawResult,
) -> Result<Vec<u8>, PlotError> {
    font();
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        draw(&root)?;
        root.present()?;
    }
    Ok(encode_png(w, h, PngPixels::Rgb8(&buf))?)
}

fn finite(v: &[f64]) -> Vec<f64> {
    v.iter().copied().filter(|x| x.is_finite()).collect()
}

fn mean(v: &[f64]) -> f64 {
    let f = finite(v);
    if f.is_empty() {
        0.0
    } else {
        f.iter().sum::<f64>() / f.len() as f64
    }
}

/// Grouped bars: for each metric (already in %), one bar per model.
pub fn grouped_bars(
    title: &str,
    metrics: &[(&str, Vec<f64>)],
    models: &[&str],
) -> Result<Vec<u8>, PlotError> {
    canvas(|root| {
        let n = models.len().max(1) as f64;
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(52)
            .build_cartesian_2d(0f64..metrics.len() as f64, 0f64..105f64)?;
        let names: Vec<String> = metrics.iter().map(|(m, _)| m.to_string()).collect();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(metrics.len() * 2 + 1)
            .x_label_formatter(&|x| {
                let i = x.floor() as usize;
                if (x - i as f64 - 0.5).abs() < 0.26 && i < names.len() {
                    names[i].clone()
                } else {
                    String::new()
                }
            })
            .y_desc("%")
            .label_style(("sans-serif", 14))
            .draw()?;
        for (k, label) in models.iter().enumerate() {
            let bars: Vec<Rectangle<(f64, f64)>> = metrics
                .iter()
                .enumerate()
                .map(|(i, (_, v))| {
                    let x0 = i as f64 + 0.1 + 0.8 * k as f64 / n;
                    Rectangle::new(
                        [(x0, 0.0), (x0 + 0.8 / n * 0.92, v[k].clamp(0.0, 105.0))],
                        color(k).filled(),
                    )
                })
                .collect();
            chart
                .draw_series(bars)?
                .label(*label)
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 12, y + 5)], color(k).filled())
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()?;
        Ok(())
    })
}

/// Overlaid histograms (outlined bars) of one value per sample, per model.
pub fn histograms(
    title: &str,
    x_desc: &str,
    series: &[(&str, Vec<f64>)],
    bins: usize,
) -> Result<Vec<u8>, PlotError> {
    let all: Vec<f64> = series.iter().flat_map(|(_, v)| finite(v)).collect();
    let (lo, hi) = if all.is_empty() {
        (0.0, 1.0)
    } else {
        (
            all.iter().cloned().fold(f64::INFINITY, f64::min).min(0.0),
            all.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
        )
    };
    let hi = if hi > lo { hi * 1.02 } else { lo + 1.0 };
    let bw = (hi - lo) / bins as f64;
    let counts: Vec<Vec<usize>> = series
        .iter()
        .map(|(_, v)| {
            let mut c = vec![0usize; bins];
            for x in finite(v) {
                c[(((x - lo) / bw) as usize).min(bins - 1)] += 1;
            }
            c
        })
        .collect();
    let ymax = counts.iter().flatten().copied().max().unwrap_or(1).max(1) as f64 * 1.1;
    canvas(|root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(44)
            .y_label_area_size(52)
            .build_cartesian_2d(lo..hi, 0f64..ymax)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc("samples")
            .label_style(("sans-serif", 14))
            .draw()?;
        for (k, (label, _)) in series.iter().enumerate() {
            let c = color(k);
            let bars: Vec<Rectangle<(f64, f64)>> = counts[k]
                .iter()
                .enumerate()
                .filter(|(_, &n)| n > 0)
                .map(|(i, &n)| {
                    Rectangle::new(
                        [
                            (lo + i as f64 * bw, 0.0),
                            (lo + (i + 1) as f64 * bw, n as f64),
                        ],
                        c.mix(0.35).filled(),
                    )
                })
                .collect();
            chart
                .draw_series(bars)?
                .label(*label)
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 12, y + 5)], c.mix(0.6).filled())
                });
            let outline: Vec<Rectangle<(f64, f64)>> = counts[k]
                .iter()
                .enumerate()
                .filter(|(_, &n)| n > 0)
                .map(|(i, &n)| {
                    Rectangle::new(
                        [
                            (lo + i as f64 * bw, 0.0),
                            (lo + (i + 1) as f64 * bw, n as f64),
                        ],
                        c.stroke_width(2),
                    )
                })
                .collect();
            chart.draw_series(outline)?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()?;
        Ok(())
    })
}

/// One point per sample per model.
pub fn scatter(
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[(&str, Vec<(f64, f64)>)],
) -> Result<Vec<u8>, PlotError> {
    let pts: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|(_, v)| v.iter().copied())
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    let xmax = pts.iter().map(|p| p.0).fold(0.0f64, f64::max).max(1e-6) * 1.1;
    let ymax = pts.iter().map(|p| p.1).fold(0.0f64, f64::max).max(1e-6) * 1.1;
    canvas(|root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(44)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..xmax, 0f64..ymax)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .label_style(("sans-serif", 14))
            .draw()?;
        for (k, (label, v)) in series.iter().enumerate() {
            let c = color(k);
            chart
                .draw_series(
                    v.iter()
                        .filter(|(x, y)| x.is_finite() && y.is_finite())
                        .map(|&(x, y)| Circle::new((x, y), 5, c.filled())),
                )?
                .label(*label)
                .legend(move |(x, y)| Circle::new((x + 6, y), 5, c.filled()));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()?;
        Ok(())
    })
}

/// The report's figures: (file name, caption, PNG).
pub fn report_figures(models: &[ModelRows]) -> Result<Vec<(String, String, Vec<u8>)>, PlotError> {
    let labels: Vec<&str> = models.iter().map(|m| m.label.as_str()).collect();
    let pct = |name: &str, scale: f64| -> Vec<f64> {
        models
            .iter()
            .map(|m| mean(m.metric(name)) * scale)
            .collect()
    };
    let bars = vec![
        ("δ<1.25 (median)", pct("delta1_median", 100.0)),
        ("δ<1.25 (IRLS)", pct("delta1_irls", 100.0)),
        ("RRA@30", pct("rra30", 1.0)),
        ("RTA@30", pct("rta30", 1.0)),
        ("AUC@30", pct("auc30", 1.0)),
        ("NC", pct("nc", 100.0)),
    ];
    let per = |name: &str| -> Vec<(&str, Vec<f64>)> {
        models
            .iter()
            .map(|m| (m.label.as_str(), m.metric(name).to_vec()))
            .collect()
    };
    let acc_comp: Vec<(&str, Vec<(f64, f64)>)> = models
        .iter()
        .map(|m| {
            (
                m.label.as_str(),
                m.metric("acc")
                    .iter()
                    .copied()
                    .zip(m.metric("comp").iter().copied())
                    .collect(),
            )
        })
        .collect();
    Ok(vec![
        (
            "metrics.png".into(),
            "Mean metrics per model (higher is better)".into(),
            grouped_bars("Mean metrics per model (higher is better)", &bars, &labels)?,
        ),
        (
            "abs_rel.png".into(),
            "Depth AbsRel per sample (median scaling; lower is better)".into(),
            histograms(
                "Depth AbsRel per sample (median scaling)",
                "AbsRel",
                &per("abs_rel_median"),
                24,
            )?,
        ),
        (
            "rotation_error.png".into(),
            "Median relative-rotation error per sample (degrees; lower is better)".into(),
            histograms(
                "Median relative-rotation error per sample",
                "degrees",
                &per("rot_err_median_deg"),
                24,
            )?,
        ),
        (
            "acc_comp.png".into(),
            "Reconstruction accuracy vs completion per sample (lower is better)".into(),
            scatter(
                "Accuracy vs completion per sample",
                "accuracy (mean NN distance)",
                "completion (mean NN distance)",
                &acc_comp,
            )?,
        ),
    ])
}

/// Latency and peak memory against the view count, one line per benchmarked model: two
/// panels side by side, N on a log2 axis.
pub fn latency_memory(series: &[(String, Vec<(usize, f64, f64)>)]) -> Result<Vec<u8>, PlotError> {
    let all: Vec<&(usize, f64, f64)> = series.iter().flat_map(|(_, v)| v.iter()).collect();
    let nmax = all.iter().map(|r| r.0).max().unwrap_or(2).max(2) as f64;
    let nmin = all.iter().map(|r| r.0).min().unwrap_or(1).max(1) as f64;
    let (x0, x1) = (nmin.log2() - 0.3, nmax.log2() + 0.3);
    let tmax = all.iter().map(|r| r.1).fold(0.0f64, f64::max).max(1e-6) * 1.15;
    let mmax = all.iter().map(|r| r.2).fold(0.0f64, f64::max).max(1.0) * 1.15;
    canvas(|root| {
        let panels = root.split_evenly((1, 2));
        for (p, (title, y_desc, ymax, pick)) in panels.iter().zip([
            ("Latency per forward pass", "seconds", tmax, 1usize),
            (
                "Peak memory (GPU: device pool; CPU: resident set)",
                "MiB",
                mmax,
                2usize,
            ),
        ]) {
            let mut chart = ChartBuilder::on(p)
                .caption(title, ("sans-serif", 20))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(58)
                .build_cartesian_2d(x0..x1, 0f64..ymax)?;
            chart
                .configure_mesh()
                .x_desc("views N")
                .y_desc(y_desc)
                .x_label_formatter(&|x| {
                    let n = 2f64.powf(*x);
                    if (n - n.round()).abs() < 1e-6 && n >= 1.0 {
                        format!("{}", n.round())
                    } else {
                        String::new()
                    }
                })
                .label_style(("sans-serif", 14))
                .draw()?;
            for (k, (label, rows)) in series.iter().enumerate() {
                let c = color(k);
                let pts: Vec<(f64, f64)> = rows
                    .iter()
                    .map(|r| ((r.0 as f64).log2(), if pick == 1 { r.1 } else { r.2 }))
                    .collect();
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        pts.clone(),
                        c.stroke_width(2),
                    )))?
                    .label(label.as_str())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 14, y)], c.stroke_width(2))
                    });
                chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, c.filled())))?;
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperLeft)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 13))
                .draw()?;
        }
        Ok(())
    })
}

/// One panel of [`learning_curves`]: a title, a y description, and named lines of
/// `(step, value)` points (NaN values are skipped); a line whose name ends in `(baseline)` is
/// drawn thin.
pub struct CurvePanel {
    pub title: String,
    pub y_desc: String,
    pub lines: Vec<(String, Vec<(f64, f64)>)>,
}

/// Panels side by side (up to four per row) of values against the training step.
pub fn learning_curves(panels: &[CurvePanel]) -> Result<Vec<u8>, PlotError> {
    if panels.is_empty() {
        return Err(PlotError::NoPanel);
    }
    let cols = panels.len().min(4);
    let rows = panels.len().div_ceil(cols);
    canvas_sized((400 * cols as u32, 340 * rows as u32), |root| {
        let areas = root.split_evenly((rows, cols));
        for (area, panel) in areas.iter().zip(panels) {
            let pts: Vec<(f64, f64)> = panel
                .lines
                .iter()
                .flat_map(|(_, v)| v.iter().copied())
                .filter(|p| p.0.is_finite() && p.1.is_finite())
                .collect();
            let xmax = pts.iter().map(|p| p.0).fold(1.0f64, f64::max);
            let ymax = pts.iter().map(|p| p.1).fold(0.0f64, f64::max);
            let ymax = if ymax > 0.0 { ymax * 1.1 } else { 1.0 };
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.title, ("sans-serif", 17))
                .margin(10)
                .x_label_area_size(36)
                .y_label_area_size(52)
                .build_cartesian_2d(0f64..xmax, 0f64..ymax)?;
            chart
                .configure_mesh()
                .x_desc("step")
                .y_desc(panel.y_desc.as_str())
                .label_style(("sans-serif", 12))
                .draw()?;
            for (k, (name, line)) in panel.lines.iter().enumerate() {
                let c = color(k);
                let width = if name.ends_with("(baseline)") { 1 } else { 2 };
                let v: Vec<(f64, f64)> = line
                    .iter()
                    .copied()
                    .filter(|p| p.0.is_finite() && p.1.is_finite())
                    .collect();
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        v.clone(),
                        c.stroke_width(width),
                    )))?
                    .label(name.as_str())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 14, y)], c.stroke_width(2))
                    });
                if v.len() <= 40 {
                    chart.draw_series(v.iter().map(|&p| Circle::new(p, 3, c.filled())))?;
                }
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 12))
                .draw()?;
        }
        Ok(())
    })
}

/// Seven control points of a perceptually ordered rainbow (dark blue -> cyan -> green ->
/// yellow -> red), interpolated linearly: near depth blue, far depth red.
const DEPTH_RAMP: [[f32; 3]; 7] = [
    [48.0, 18.0, 59.0],
    [70.0, 134.0, 251.0],
    [27.0, 229.0, 181.0],
    [164.0, 252.0, 60.0],
    [251.0, 185.0, 56.0],
    [222.0, 61.0, 9.0],
    [122.0, 4.0, 3.0],
];

fn ramp(t: f32) -> [u8; 3] {
    let x = t.clamp(0.0, 1.0) * (DEPTH_RAMP.len() - 1) as f32;
    let i = (x.floor() as usize).min(DEPTH_RAMP.len() - 2);
    let f = x - i as f32;
    std::array::from_fn(|c| (DEPTH_RAMP[i][c] * (1.0 - f) + DEPTH_RAMP[i + 1][c] * f).round() as u8)
}

/// One frame for [`views_grid`]: the source image at the maps' size, depth (0 = none) and
/// confidence in [0, 1].
pub struct ViewTiles {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
    pub conf: Vec<f32>,
    /// Relative depth error |s d - g| / g after per-frame median scaling, where there is ground
    /// truth (NaN elsewhere); None without ground truth.
    pub error: Option<Vec<f32>>,
}

/// Relative error shown at full red in the error column.
pub const ERROR_FULL_SCALE: f32 = 0.5;

/// Rows of `[image | depth | confidence (| error)]`: depth coloured between its 2nd and 98th
/// percentile per frame (black where there is none), confidence in grey, and, where given, the
/// relative depth error from 0 (blue) to [`ERROR_FULL_SCALE`] and above (red).
pub fn views_grid(frames: &[ViewTiles]) -> Result<Vec<u8>, PlotError> {
    let Some(f0) = frames.first() else {
        return Err(PlotError::NoFrames);
    };
    let (w, h) = (f0.width, f0.height);
    let gap = 4usize;
    let cols = if frames.iter().any(|f| f.error.is_some()) {
        4
    } else {
        3
    };
    let (cw, ch) = (
        cols * w + (cols - 1) * gap,
        frames.len() * h + (frames.len() - 1) * gap,
    );
    let mut img = vec![255u8; cw * ch * 3];
    for (k, f) in frames.iter().enumerate() {
        if (f.width, f.height) != (w, h)
            || f.rgb.len() != 3 * w * h
            || f.depth.len() != w * h
            || f.conf.len() != w * h
        {
            return Err(PlotError::FrameSize {
                frame: k,
                width: w,
                height: h,
            });
        }
        let mut z: Vec<f32> = f
            .depth
            .iter()
            .copied()
            .filter(|&d| d > 0.0 && d.is_finite())
            .collect();
        z.sort_by(f32::total_cmp);
        let (lo, hi) = if z.is_empty() {
            (0.0, 1.0)
        } else {
            (
                z[z.len() * 2 / 100],
                z[(z.len() * 98 / 100).min(z.len() - 1)],
            )
        };
        let span = (hi - lo).max(1e-6);
        for r in 0..h {
            for u in 0..w {
                let i = r * w + u;
                let y = k * (h + gap) + r;
                let put = |img: &mut Vec<u8>, col: usize, px: [u8; 3]| {
                    let o = 3 * (y * cw + col * (w + gap) + u);
                    img[o..o + 3].copy_from_slice(&px);
                };
                put(
                    &mut img,
                    0,
                    [f.rgb[3 * i], f.rgb[3 * i + 1], f.rgb[3 * i + 2]],
                );
                let d = f.depth[i];
                put(
                    &mut img,
                    1,
                    if d > 0.0 && d.is_finite() {
                        ramp((d - lo) / span)
                    } else {
                        [0, 0, 0]
                    },
                );
                let g = (f.conf[i].clamp(0.0, 1.0) * 255.0).round() as u8;
                put(&mut img, 2, [g, g, g]);
                if let Some(e) = &f.error {
                    let v = e.get(i).copied().unwrap_or(f32::NAN);
                    put(
                        &mut img,
                        3,
                        if v.is_finite() {
                            ramp(v / ERROR_FULL_SCALE)
                        } else {
                            [0, 0, 0]
                        },
                    );
                }
            }
        }
    }
    Ok(encode_png(cw as u32, ch as u32, PngPixels::Rgb8(&img))?)
}
