//! Step 3: the optimal scale s* ("ROE"): exact weighted-L1 fit on a 4096-point subsample.
//!
//! It is a no-gradient step with a sort in it, so it runs on the host: only the mask and the
//! 4096 subsampled points per sample are read back from the device.

use burn::tensor::{Bool, Int, Tensor, TensorData};

use super::{expect_dims, point_dims};

/// Number of points the scale is fitted on, per sample.
pub const ROE_POINTS: usize = 4096;

/// Which of `m` list entries each of `n_out` subsampled points takes: torch's legacy
/// `nearest` interpolation, `src(j) = min(floor(f32(j) · f32(m / n_out)), m − 1)`, with the
/// ratio formed as `f32(m) / n_out` and the product rounded to float32 before the floor.
///
/// This is not the integer rule `floor(j·m / n_out)`: the float32 product can round up to the
/// next integer (at `m = 2 320 640`, 165 of 4096 indices differ), and the reference uses the
/// float32 one. `m = 0` gives an empty list.
pub fn roe_subsample_index(m: usize, n_out: usize) -> Vec<usize> {
    if m == 0 {
        return Vec::new();
    }
    let ratio = m as f32 / n_out as f32;
    (0..n_out)
        .map(|j| (((j as f32) * ratio).floor() as usize).min(m - 1))
        .collect()
}

/// Solution of `min_a Σ_i w_i |a x_i − y_i|` found by [`align_scale`].
#[derive(Debug, Clone, PartialEq)]
pub struct ScaleFit {
    /// The minimizer `a` (a weighted median of the ratios `y_i / x_i`).
    pub a: f32,
    /// Index `i` (into `x`) of the element whose ratio is `a`.
    pub pivot: usize,
    /// Position `k` of the pivot in ratio order.
    pub search_position: usize,
    /// The objective at `a`, `Σ_i w_i |a |x_i| − y_i sign(x_i)|` (elements with `x_i = 0` drop
    /// out), summed in f64, rounded to f32.
    pub objective: f32,
    /// The ratios `r` in ascending order.
    pub ratio_sorted: Vec<f32>,
    /// `D_k = 2 (c_0 + … + c_k) − (c_0 + … + c_last)` in ratio order, float32 (running sum
    /// accumulated in f64, as torch's CPU `cumsum` does for float32).
    pub derivative: Vec<f32>,
}

/// Exact weighted-L1 scale (pi3's `align(x, y, w)`, no truncation):
///
/// with `s_i = sign(x_i)` (`sign(0) = 0`), `x'_i = |x_i|`, `y'_i = y_i s_i`,
/// `r_i = y'_i / max(x'_i, 1e-7)` (float32), sort ascending by `r`; with `c_i = w_i x'_i` in that
/// order, `D_k = 2 Σ_{l≤k} c_l − Σ_l c_l`; the answer is `a = r` at the first `k` with
/// `D_k >= 0` (the last position if none). Tied ratios are equal values, so their order does
/// not change `a` (the sort is stable: ties keep their input order; NaN ratios sort last).
///
/// # Panics
/// If `x`, `y`, `w` differ in length or are empty.
pub fn align_scale(x: &[f32], y: &[f32], w: &[f32]) -> ScaleFit {
    assert!(
        x.len() == y.len() && x.len() == w.len() && !x.is_empty(),
        "align_scale needs three non-empty slices of one length, got x {}, y {}, w {}",
        x.len(),
        y.len(),
        w.len()
    );
    let sign = |v: f32| {
        if v > 0.0 {
            1.0f32
        } else if v < 0.0 {
            -1.0
        } else {
            0.0
        }
    };
    let xa: Vec<f32> = x.iter().map(|v| v.abs()).collect();
    let ys: Vec<f32> = x.iter().zip(y).map(|(&xv, &yv)| yv * sign(xv)).collect();
    let ratio: Vec<f32> = ys
        .iter()
        .zip(&xa)
        .map(|(&yv, &xv)| yv / xv.max(1e-7))
        .collect();
    let mut order: Vec<usize> = (0..x.len()).collect();
    order.sort_by(|&i, &j| ratio[i].total_cmp(&ratio[j]));

    let mut running = 0.0f64;
    let cum: Vec<f64> = order
        .iter()
        .map(|&i| {
            running += f64::from(w[i] * xa[i]);
            running
        })
        .collect();
    let total = running as f32;
    let derivative: Vec<f32> = cum.iter().map(|&c| 2.0 * (c as f32) - total).collect();
    let k = derivative
        .iter()
        .position(|&d| d >= 0.0)
        .unwrap_or(x.len() - 1);
    let pivot = order[k];
    let a = ratio[pivot];
    let objective = (0..x.len())
        .map(|i| f64::from(w[i] * (a * xa[i] - ys[i]).abs()))
        .sum::<f64>() as f32;
    ScaleFit {
        a,
        pivot,
        search_position: k,
        objective,
        ratio_sorted: order.iter().map(|&i| ratio[i]).collect(),
        derivative,
    }
}

/// What the scale fit did for one sample (for tests and diagnostics).
#[derive(Debug, Clone, PartialEq)]
pub struct RoeSample {
    /// `M`, the number of valid pixels of the sample.
    pub valid: usize,
    /// `[4096]` list entries taken ([`roe_subsample_index`] of `M`).
    pub src_index: Vec<usize>,
    /// `[4096]` the same as pixel indices over `N·H·W` (row-major view, row, column).
    pub pixel_index: Vec<usize>,
    /// The fit on the `3 · 4096` flattened coordinates (point-major, coordinate-minor);
    /// `None` for a sample without valid pixels.
    pub fit: Option<ScaleFit>,
    /// Pixel (over `N·H·W`) and coordinate (0-2) of the pivot element.
    pub pivot_pixel: Option<usize>,
    pub pivot_coord: Option<usize>,
    /// `a` before `s* = max(|a|, 1e-6)` (1 for a sample without valid pixels).
    pub scale_raw: f32,
    /// `s*`.
    pub scale: f32,
}

/// The per-sample scales and how they were found.
#[derive(Debug, Clone)]
pub struct RoeScale {
    /// `[B]` s*, detached (a constant for autodiff), on the inputs' device.
    pub scale: Tensor<1>,
    pub samples: Vec<RoeSample>,
}

/// The optimal scale `s*_b` aligning the normalized student `pred` to the normalized teacher
/// `target` under the depth weights `weights`, per sample, with no gradient:
///
/// 1. list the sample's valid pixels in row-major (view, row, column) order (`M` entries) and
///    take [`ROE_POINTS`] of them by [`roe_subsample_index`]`(M, 4096)`; the same entries pick
///    the student point, the teacher point and the weight;
/// 2. flatten the `4096 × 3` coordinates (point-major) into `x` (student), `y` (teacher) and
///    `w` (the pixel's weight, repeated for its three coordinates);
/// 3. `a` = [`align_scale`]`(x, y, w)`;
/// 4. `s* = max(|a|, 1e-6)` (OTT3R; pi3 negates non-positive values instead).
///
/// A sample without valid pixels gets `s* = 1` (the reference fits 4096 points equal to 1).
/// Reads the mask and `B × 4096` points back to the host.
///
/// # Panics
/// If the shapes disagree: `pred`, `target` `[B, N, H, W, 3]`, `weights`, `mask` `[B, N, H, W]`.
pub fn roe_scale(
    pred: &Tensor<5>,
    target: &Tensor<5>,
    weights: &Tensor<4>,
    mask: &Tensor<4, Bool>,
) -> RoeScale {
    let [b, n, h, w] = point_dims("pred", pred);
    expect_dims("target", target.dims(), [b, n, h, w, 3]);
    expect_dims("weights", weights.dims(), [b, n, h, w]);
    expect_dims("mask", mask.dims(), [b, n, h, w]);
    let device = pred.device();
    let dtype = pred.dtype();
    let pixels = n * h * w;
    let valid = host_mask(mask);

    // Gather the subsample on the device so that only B × 4096 points travel.
    let mut lists = Vec::with_capacity(b);
    let mut gather: Vec<i64> = Vec::with_capacity(b * ROE_POINTS);
    for s in 0..b {
        let list: Vec<usize> = (0..pixels).filter(|&p| valid[s * pixels + p]).collect();
        let src = roe_subsample_index(list.len(), ROE_POINTS);
        if src.is_empty() {
            gather.extend(std::iter::repeat_n((s * pixels) as i64, ROE_POINTS));
        } else {
            gather.extend(src.iter().map(|&i| (s * pixels + list[i]) as i64));
        }
        lists.push((list, src));
    }
    let idx = Tensor::<1, Int>::from_data(TensorData::new(gather, [b * ROE_POINTS]), &device);
    let pick3 = |t: &Tensor<5>| {
        host_f32(
            t.clone()
                .detach()
                .reshape([b * pixels, 3])
                .select(0, idx.clone()),
        )
    };
    let xs = pick3(pred);
    let ys = pick3(target);
    let ws = host_f32(
        weights
            .clone()
            .detach()
            .reshape([b * pixels])
            .select(0, idx.clone()),
    );

    let mut samples = Vec::with_capacity(b);
    for (s, (list, src)) in lists.into_iter().enumerate() {
        if src.is_empty() {
            samples.push(RoeSample {
                valid: 0,
                src_index: Vec::new(),
                pixel_index: Vec::new(),
                fit: None,
                pivot_pixel: None,
                pivot_coord: None,
                scale_raw: 1.0,
                scale: 1.0,
            });
            continue;
        }
        let span = s * ROE_POINTS * 3..(s + 1) * ROE_POINTS * 3;
        let wr: Vec<f32> = ws[s * ROE_POINTS..(s + 1) * ROE_POINTS]
            .iter()
            .flat_map(|&v| [v; 3])
            .collect();
        let fit = align_scale(&xs[span.clone()], &ys[span], &wr);
        let pixel_index: Vec<usize> = src.iter().map(|&i| list[i]).collect();
        samples.push(RoeSample {
            valid: list.len(),
            pivot_pixel: Some(pixel_index[fit.pivot / 3]),
            pivot_coord: Some(fit.pivot % 3),
            scale_raw: fit.a,
            scale: fit.a.abs().max(1e-6),
            src_index: src,
            pixel_index,
            fit: Some(fit),
        });
    }
    let values: Vec<f32> = samples.iter().map(|s| s.scale).collect();
    let scale = Tensor::<1>::from_data(TensorData::new(values, [b]), (&device, dtype));
    RoeScale { scale, samples }
}

/// The mask on the host, row-major.
pub(crate) fn host_mask<const D: usize>(mask: &Tensor<D, Bool>) -> Vec<bool> {
    host_f32(mask.clone().float())
        .into_iter()
        .map(|v| v != 0.0)
        .collect()
}

/// A float tensor's values on the host as f32, row-major.
pub(crate) fn host_f32<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .try_into_vec_as::<f32>()
        .unwrap_or_else(|e| panic!("reading a loss tensor back to the host failed: {e:?}"))
}
