//! Monocular depth metrics (pi3 `utils/depth.py depth_evaluation`, `monodepth/eval.py`):
//! scale alignment (median ratio or IRLS L1 fit), AbsRel, SqRel, RMSE, LogRMSE, delta shares.
//!
//! Depths are camera-frame z values in metres (any unit works as long as prediction and GT
//! share it after alignment); maps are row-major per frame, the prediction already resized to
//! the GT's size.
use crate::error::GeomError;

/// Upper bounds of the delta shares: max(p/g, g/p) < 1, 1.25, 1.25^2, 1.25^3.
pub const DELTA_THRESHOLDS: [f64; 4] = [1.0, 1.25, 1.5625, 1.953125];

/// Number of IRLS re-weighting steps (pi3 uses 10).
pub const IRLS_STEPS: usize = 10;

/// How the prediction's unknown scale is fitted to the GT.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScaleAlign {
    /// s = median(g) / median(p), torch medians (lower middle value for even counts).
    /// pi3's `invariant: scale`; what the OTT3R paper describes.
    Median,
    /// 10-step IRLS L1 fit (pi3's `invariant: median-scale`, `align_with_scale = True`).
    Irls,
}

/// Per-evaluation settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthOptions {
    /// Scale fit.
    pub align: ScaleAlign,
    /// GT at or above this depth (metres) is excluded (pi3: sintel / bonn 70, kitti / nyu none).
    pub max_depth: Option<f64>,
    /// Scaled predictions are clipped to this (metres) before the metrics (not the error map).
    pub post_clip_max: Option<f64>,
}

/// Metrics of one frame. Error terms are over valid pixels only.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameDepthMetrics {
    /// Pixels with g > 0 (and g < max_depth).
    pub valid_pixels: usize,
    /// Fitted scale s (unitless).
    pub scale: f64,
    /// IRLS iterates s_0 .. s_10 before the final clamp (empty for median alignment).
    pub irls_scale_trajectory: Vec<f64>,
    /// mean |p' - g| / g (unitless).
    pub abs_rel: f64,
    /// mean (p' - g)^2 / g (metres).
    pub sq_rel: f64,
    /// sqrt(mean (p' - g)^2) (metres).
    pub rmse: f64,
    /// sqrt(mean (log max(p', 1e-5) - log g)^2) (natural log).
    pub log_rmse: f64,
    /// Shares of max(p'/g, g/p') below [`DELTA_THRESHOLDS`], rounded to float32 like the
    /// reference's float means.
    pub delta: [f64; 4],
    /// |s p - g| / g at valid pixels, 0 elsewhere (no post clip).
    pub error_map: Vec<f64>,
    /// s p at every pixel (metres).
    pub scaled_pred: Vec<f64>,
}

/// Per-frame metrics and their valid-pixel-weighted means.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMetrics {
    /// One entry per frame.
    pub frames: Vec<FrameDepthMetrics>,
    /// Means over frames weighted by `valid_pixels` (monodepth/eval.py's sequence average).
    pub mean_abs_rel: f64,
    /// Weighted mean SqRel (metres).
    pub mean_sq_rel: f64,
    /// Weighted mean of the per-frame RMSE (metres).
    pub mean_rmse: f64,
    /// Weighted mean of the per-frame LogRMSE.
    pub mean_log_rmse: f64,
    /// Weighted mean delta shares.
    pub mean_delta: [f64; 4],
}

/// torch `median`: the lower of the two middle values for an even count, so the result is
/// always an element of the input.
fn median_lower(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    v[(v.len() - 1) / 2]
}

/// Neumaier-compensated sum. The IRLS weights reach 1e8, so plain left-to-right summation
/// drifts from the reference's pairwise sums by ~1e-10 relative in s; the compensated sum is
/// within ~1e-11 of it regardless of order.
#[derive(Default)]
struct CompensatedSum {
    sum: f64,
    comp: f64,
}

impl CompensatedSum {
    fn add(&mut self, x: f64) {
        let t = self.sum + x;
        self.comp += if self.sum.abs() >= x.abs() {
            (self.sum - t) + x
        } else {
            (x - t) + self.sum
        };
        self.sum = t;
    }

    fn value(&self) -> f64 {
        self.sum + self.comp
    }
}

/// IRLS L1 scale: s0 = mean(g) / mean(p); then 10 times r = s p - g, w = 1 / (|r| + 1e-8),
/// s = sum(w p g) / sum(w p^2). Returns s_0..s_10 (the caller clamps to >= 1e-3). The 1e-8
/// keeps the weight of an exact fit finite (it makes the iteration very sensitive to rounding:
/// weights reach 1e8).
fn irls_trajectory(p: &[f64], g: &[f64]) -> Vec<f64> {
    let n = p.len() as f64;
    let mut s = (g.iter().sum::<f64>() / n) / (p.iter().sum::<f64>() / n);
    let mut traj = Vec::with_capacity(IRLS_STEPS + 1);
    traj.push(s);
    for _ in 0..IRLS_STEPS {
        let (mut num, mut den) = (CompensatedSum::default(), CompensatedSum::default());
        for (&pi, &gi) in p.iter().zip(g) {
            let w = 1.0 / ((s * pi - gi).abs() + 1e-8);
            num.add(w * pi * gi);
            // w * (p^2), grouped as the reference's `weights * predicted_depth ** 2`.
            den.add(w * (pi * pi));
        }
        s = num.value() / den.value();
        traj.push(s);
    }
    traj
}

/// Depth metrics of one frame (`pred`, `gt`: same length, metres).
///
/// valid = g > 0 (and g < max_depth); s from [`ScaleAlign`] on valid pixels (IRLS result
/// clamped to >= 1e-3); p' = s p, then p' = min(p', post_clip_max) if set; over valid pixels
/// AbsRel = mean |p' - g| / g, SqRel = mean (p' - g)^2 / g, RMSE = sqrt(mean (p' - g)^2),
/// LogRMSE = sqrt(mean (ln max(p', 1e-5) - ln g)^2), delta_t = share of
/// max(p'/g, g/p') < t with p' floored at 1e-5 as for the log.
///
/// Errors: length mismatch, no valid pixel, or a non-finite / non-positive scale.
pub fn frame_depth_metrics(
    pred: &[f64],
    gt: &[f64],
    opts: &DepthOptions,
) -> Result<FrameDepthMetrics, GeomError> {
    if pred.len() != gt.len() {
        return Err(GeomError::shape(format!(
            "depth: prediction has {} pixels, GT {}",
            pred.len(),
            gt.len()
        )));
    }
    let is_valid = |g: f64| g > 0.0 && opts.max_depth.is_none_or(|m| g < m);
    let (p, g): (Vec<f64>, Vec<f64>) = pred
        .iter()
        .zip(gt)
        .filter(|(_, &g)| is_valid(g))
        .map(|(&p, &g)| (p, g))
        .unzip();
    let n = p.len();
    if n == 0 {
        return Err(GeomError::degenerate("depth: no valid GT pixel"));
    }
    let (scale, irls_scale_trajectory) = match opts.align {
        ScaleAlign::Median => (median_lower(&g) / median_lower(&p), Vec::new()),
        ScaleAlign::Irls => {
            let traj = irls_trajectory(&p, &g);
            let last = traj[traj.len() - 1];
            // NaN must not be turned into 1e-3 by the clamp.
            (if last < 1e-3 { 1e-3 } else { last }, traj)
        }
    };
    if !(scale.is_finite() && scale > 0.0) {
        return Err(GeomError::degenerate(format!(
            "depth: scale fit gave {scale}"
        )));
    }
    let nf = n as f64;
    let (mut abs_rel, mut sq_rel, mut sq, mut log_sq) = (0.0, 0.0, 0.0, 0.0);
    let mut below = [0usize; 4];
    for (&pi, &gi) in p.iter().zip(&g) {
        let mut q = scale * pi;
        if let Some(c) = opts.post_clip_max {
            q = q.min(c);
        }
        let d = q - gi;
        abs_rel += d.abs() / gi;
        sq_rel += d * d / gi;
        sq += d * d;
        let ql = q.max(1e-5);
        log_sq += (ql.ln() - gi.ln()).powi(2);
        let ratio = (ql / gi).max(gi / ql);
        for (b, t) in below.iter_mut().zip(DELTA_THRESHOLDS) {
            *b += usize::from(ratio < t);
        }
    }
    let error_map = pred
        .iter()
        .zip(gt)
        .map(|(&p, &g)| {
            if is_valid(g) {
                (scale * p - g).abs() / g
            } else {
                0.0
            }
        })
        .collect();
    Ok(FrameDepthMetrics {
        valid_pixels: n,
        scale,
        irls_scale_trajectory,
        abs_rel: abs_rel / nf,
        sq_rel: sq_rel / nf,
        rmse: (sq / nf).sqrt(),
        log_rmse: (log_sq / nf).sqrt(),
        // The reference takes float32 means of boolean masks; matching that rounding keeps
        // the shares bit-identical.
        delta: below.map(|b| f64::from((b as f64 / nf) as f32)),
        error_map,
        scaled_pred: pred.iter().map(|&p| scale * p).collect(),
    })
}

/// Metrics of a stack of frames (`pred`, `gt`: row-major (frames, pixels_per_frame), metres):
/// [`frame_depth_metrics`] per frame, then mean_x = sum_f n_f x_f / sum_f n_f with n_f the
/// frame's valid pixel count. Errors: bad lengths or any frame without valid pixels.
pub fn depth_metrics(
    pred: &[f64],
    gt: &[f64],
    pixels_per_frame: usize,
    opts: &DepthOptions,
) -> Result<DepthMetrics, GeomError> {
    if pixels_per_frame == 0
        || pred.len() != gt.len()
        || !pred.len().is_multiple_of(pixels_per_frame)
    {
        return Err(GeomError::shape(format!(
            "depth: {} predicted and {} GT values do not form frames of {pixels_per_frame}",
            pred.len(),
            gt.len()
        )));
    }
    let frames = pred
        .chunks_exact(pixels_per_frame)
        .zip(gt.chunks_exact(pixels_per_frame))
        .enumerate()
        .map(|(f, (p, g))| {
            frame_depth_metrics(p, g, opts)
                .map_err(|e| GeomError::with_context(format!("frame {f}"), e))
        })
        .collect::<Result<Vec<_>, _>>()?;
    if frames.is_empty() {
        return Err(GeomError::degenerate("depth: no frames"));
    }
    let total: f64 = frames.iter().map(|f| f.valid_pixels as f64).sum();
    let wmean = |x: &dyn Fn(&FrameDepthMetrics) -> f64| {
        frames
            .iter()
            .map(|f| x(f) * f.valid_pixels as f64)
            .sum::<f64>()
            / total
    };
    Ok(DepthMetrics {
        mean_abs_rel: wmean(&|f| f.abs_rel),
        mean_sq_rel: wmean(&|f| f.sq_rel),
        mean_rmse: wmean(&|f| f.rmse),
        mean_log_rmse: wmean(&|f| f.log_rmse),
        mean_delta: [0, 1, 2, 3].map(|k| wmean(&|f| f.delta[k])),
        frames,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::golden::golden_file;
    use crate::golden::SafeTensors;

    /// Settings encoded in a case name such as `outdoor_irls_md70_clip70`: the file stores no
    /// settings tensor, and the README defines the cases by these names.
    fn case_options(case: &str) -> (String, DepthOptions) {
        let parts: Vec<&str> = case.split('_').collect();
        let align = if parts.contains(&"irls") {
            ScaleAlign::Irls
        } else {
            assert!(parts.contains(&"median"), "{case}");
            ScaleAlign::Median
        };
        let num = |prefix: &str| {
            parts
                .iter()
                .find_map(|p| p.strip_prefix(prefix).and_then(|v| v.parse::<f64>().ok()))
        };
        (
            parts[0].to_string(),
            DepthOptions {
                align,
                max_depth: num("md"),
                post_clip_max: num("clip"),
            },
        )
    }

    struct Cmp {
        worst: Vec<(String, f64)>,
    }

    impl Cmp {
        /// |a - b| <= atol + rtol |b| elementwise; records the largest |a - b|.
        fn check(&mut self, name: &str, ours: &[f64], want: &[f64], rtol: f64, atol: f64) {
            assert_eq!(ours.len(), want.len(), "{name}");
            let mut worst = 0.0f64;
            for (k, (a, b)) in ours.iter().zip(want).enumerate() {
                let d = (a - b).abs();
                assert!(
                    d <= atol + rtol * b.abs(),
                    "{name}[{k}]: {a} vs {b} (diff {d:e})"
                );
                worst = worst.max(d);
            }
            self.worst.push((name.to_string(), worst));
        }
    }

    #[test]
    fn golden_depth_metrics() {
        let st = SafeTensors::open(golden_file("eval/depth_metrics.safetensors")).unwrap();
        let cases: Vec<String> = st
            .names()
            .iter()
            .filter_map(|n| {
                n.strip_prefix("output.")?
                    .strip_suffix(".scale")
                    .map(str::to_owned)
            })
            .collect();
        assert_eq!(cases.len(), 5, "{cases:?}");
        let mut cmp = Cmp { worst: Vec::new() };
        for case in &cases {
            let (input, opts) = case_options(case);
            let shape = st.shape(&format!("input.{input}_gt")).unwrap();
            let ppf: usize = shape[1..].iter().product();
            let pred = st.f64s(&format!("input.{input}_pred")).unwrap();
            let gt = st.f64s(&format!("input.{input}_gt")).unwrap();
            let m = depth_metrics(&pred, &gt, ppf, &opts).unwrap();
            assert_eq!(m.frames.len(), shape[0]);

            let vp: Vec<i64> = m.frames.iter().map(|f| f.valid_pixels as i64).collect();
            assert_eq!(
                vp,
                st.i64s(&format!("output.{case}.valid_pixels")).unwrap(),
                "{case}"
            );

            let per_frame = |f: &dyn Fn(&FrameDepthMetrics) -> f64| -> Vec<f64> {
                m.frames.iter().map(f).collect()
            };
            let mut ours: Vec<(&str, Vec<f64>)> = vec![
                ("scale", per_frame(&|f| f.scale)),
                ("abs_rel", per_frame(&|f| f.abs_rel)),
                ("sq_rel", per_frame(&|f| f.sq_rel)),
                ("rmse", per_frame(&|f| f.rmse)),
                ("log_rmse", per_frame(&|f| f.log_rmse)),
                ("mean_abs_rel", vec![m.mean_abs_rel]),
                ("mean_sq_rel", vec![m.mean_sq_rel]),
                ("mean_rmse", vec![m.mean_rmse]),
                ("mean_log_rmse", vec![m.mean_log_rmse]),
                (
                    "error_map",
                    m.frames.iter().flat_map(|f| f.error_map.clone()).collect(),
                ),
                (
                    "scaled_pred",
                    m.frames
                        .iter()
                        .flat_map(|f| f.scaled_pred.clone())
                        .collect(),
                ),
            ];
            if opts.align == ScaleAlign::Irls {
                ours.push((
                    "irls_scale_trajectory",
                    m.frames
                        .iter()
                        .flat_map(|f| f.irls_scale_trajectory.clone())
                        .collect(),
                ));
            }
            let deltas = ["delta_1", "delta_1.25", "delta_1.25^2", "delta_1.25^3"];
            for (prefix, fp64) in [("output_fp64", true), ("output", false)] {
                for (key, v) in &ours {
                    let name = format!("{prefix}.{case}.{key}");
                    let want = st.f64s(&name).unwrap();
                    let (rtol, atol) = match (opts.align, fp64, *key) {
                        // The error map |s p - g| / g cancels where s p ~ g, so its error is
                        // relative to s p / g (~1), not to the value: an absolute tolerance.
                        (ScaleAlign::Median, true, "error_map") => (0.0, 1e-12),
                        (ScaleAlign::Irls, true, "error_map") => (0.0, 1e-9),
                        // A float64 port against the float64 reference: README tolerances.
                        (ScaleAlign::Median, true, _) => (1e-12, 1e-15),
                        (ScaleAlign::Irls, true, _) => (1e-9, 1e-12),
                        // Against the float32 path; maps are stored in float32 (or float64
                        // computed from the float32 scale), so a float32 ulp is the floor.
                        (ScaleAlign::Median, false, "error_map") => (0.0, 1e-6),
                        (ScaleAlign::Median, false, _) => (1e-6, 1e-7),
                        // IRLS float32 vs float64 moves s by up to 0.003 absolute (about 1e-3
                        // relative here), which carries into everything proportional to s.
                        (ScaleAlign::Irls, false, "abs_rel" | "sq_rel" | "log_rmse")
                        | (ScaleAlign::Irls, false, "mean_abs_rel" | "mean_sq_rel")
                        | (ScaleAlign::Irls, false, "mean_log_rmse") => (0.0, 2e-4),
                        (ScaleAlign::Irls, false, "error_map") => (0.0, 1e-3),
                        (ScaleAlign::Irls, false, _) => (1e-3, 1e-6),
                    };
                    cmp.check(&name, v, &want, rtol, atol);
                }
                for (k, d) in deltas.iter().enumerate() {
                    let ours: Vec<f64> = m.frames.iter().map(|f| f.delta[k]).collect();
                    assert_eq!(
                        ours,
                        st.f64s(&format!("{prefix}.{case}.{d}")).unwrap(),
                        "{case} {d}"
                    );
                    // The weighted mean of exact shares: only summation order can differ.
                    cmp.check(
                        &format!("{prefix}.{case}.mean_{d}"),
                        &[m.mean_delta[k]],
                        &st.f64s(&format!("{prefix}.{case}.mean_{d}")).unwrap(),
                        1e-15,
                        0.0,
                    );
                }
            }
        }
        for (name, d) in &cmp.worst {
            eprintln!("depth {name}: max |diff| {d:e}");
        }
    }

    #[test]
    fn median_is_lower_middle_and_scale_invariant() {
        assert_eq!(median_lower(&[4.0, 1.0, 3.0, 2.0]), 2.0);
        assert_eq!(median_lower(&[3.0, 1.0, 2.0]), 2.0);
        let g = [1.0, 2.0, 4.0, 8.0, 0.0, -1.0];
        let p: Vec<f64> = g.iter().map(|x| x * 0.5).collect();
        for align in [ScaleAlign::Median, ScaleAlign::Irls] {
            let opts = DepthOptions {
                align,
                max_depth: Some(7.0),
                post_clip_max: None,
            };
            let m = frame_depth_metrics(&p, &g, &opts).unwrap();
            assert_eq!(m.valid_pixels, 3);
            assert!((m.scale - 2.0).abs() < 1e-6, "{align:?} {}", m.scale);
            assert!(m.abs_rel < 1e-6 && m.delta[1] == 1.0 && m.delta[0] == 0.0);
            assert_eq!(m.error_map[3], 0.0);
        }
        let none = DepthOptions {
            align: ScaleAlign::Median,
            max_depth: None,
            post_clip_max: None,
        };
        assert!(frame_depth_metrics(&[1.0], &[0.0], &none).is_err());
        assert!(frame_depth_metrics(&[1.0, 2.0], &[1.0], &none).is_err());
        assert!(depth_metrics(&[1.0; 3], &[1.0; 3], 2, &none).is_err());
    }
}
