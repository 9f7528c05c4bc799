//! Step 7: confidence loss (OTT3R): BCE against accuracy labels, L1 against the teacher's
//! confidence, or their confidence-weighted mix.

use burn::tensor::activation::{log_sigmoid, sigmoid};
use burn::tensor::{Bool, Tensor};

use super::{count, expect_dims, point_dims, tree_sum};

/// A pixel is labelled accurate (y = 1) when its mean relative error is strictly below this.
pub const LABEL_THRESHOLD: f64 = 0.02;

/// Which per-pixel confidence loss is averaged.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ConfidenceMode {
    /// `c · BCE + (1 − c) · L1` (ott3r_base).
    #[default]
    Hybrid,
    /// `|sigmoid(x) − c|` only.
    L1,
    /// `BCE(x, y)` only.
    Bce,
}

/// Accuracy labels of the student's points.
#[derive(Debug, Clone)]
pub struct ConfidenceLabels {
    /// `[B, N, H, W]` `e`, the mean over x, y, z of `|aligned − target| / (max(z_t, 1e-6) + 1e-6)`.
    pub point_error: Tensor<4>,
    /// `[B, N, H, W]` `y = 1` if `e < 0.02` else 0, as floats (no gradient).
    pub labels: Tensor<4>,
}

/// The confidence loss in all three modes, its per-pixel maps and statistics.
#[derive(Debug, Clone)]
pub struct ConfidenceLoss {
    /// `[1]` each mode's loss, `Σ_valid per-pixel value / (|valid| + 1e-8)`.
    pub hybrid: Tensor<1>,
    pub bce: Tensor<1>,
    pub l1: Tensor<1>,
    /// `[B, N, H, W]` per-pixel BCE, L1 and hybrid values at every pixel (valid or not).
    pub bce_map: Tensor<4>,
    pub l1_map: Tensor<4>,
    pub hybrid_map: Tensor<4>,
    pub labels: ConfidenceLabels,
    /// `[1]` statistics over valid pixels, no gradient: share with `y = 1`, mean `sigmoid(x)`,
    /// mean teacher confidence `c`.
    pub pos_ratio: Tensor<1>,
    pub pred_mean: Tensor<1>,
    pub bce_weight: Tensor<1>,
}

impl ConfidenceLoss {
    /// The loss of `mode`.
    pub fn get(&self, mode: ConfidenceMode) -> Tensor<1> {
        match mode {
            ConfidenceMode::Hybrid => self.hybrid.clone(),
            ConfidenceMode::L1 => self.l1.clone(),
            ConfidenceMode::Bce => self.bce.clone(),
        }
    }
}

/// Labels from the aligned student points and the normalized, sanitized teacher points:
/// `depth = max(z_t, 1e-6)`, `e = mean_{x,y,z} |aligned − target| / (depth + 1e-6)` (no depth
/// floor, unlike the point-loss weight), `y = [e < 0.02]`. Computed on detached inputs.
///
/// # Panics
/// If `aligned`, `target` are not both `[B, N, H, W, 3]`.
pub fn confidence_labels(aligned: &Tensor<5>, target: &Tensor<5>) -> ConfidenceLabels {
    let [b, n, h, w] = point_dims("aligned", aligned);
    expect_dims("target", target.dims(), [b, n, h, w, 3]);
    let target = target.clone().detach();
    let depth = target.clone().narrow(4, 2, 1).clamp_min(1e-6);
    let point_error = ((aligned.clone().detach() - target).abs() / depth.add_scalar(1e-6))
        .mean_dim(4)
        .reshape([b, n, h, w]);
    let labels = point_error
        .clone()
        .lower_elem(LABEL_THRESHOLD)
        .float()
        .cast(point_error.dtype());
    ConfidenceLabels {
        point_error,
        labels,
    }
}

/// Confidence loss of the student logits `pred_conf` `[B, N, H, W, 1]` against the teacher
/// probabilities `target_conf` `[B, N, H, W, 1]`, with labels from [`confidence_labels`]:
///
/// - `BCE(x, y) = max(x, 0) − x y + log(1 + exp(−|x|))` per pixel (BCE with logits, evaluated
///   as the equal `x (1 − y) − log σ(x)`, whose gradient `σ(x) − y` is exact at `x = 0` too);
/// - `L1 = |σ(x) − c|`;
/// - `hybrid = c · BCE + (1 − c) · L1`, `c` a constant weight;
/// - each mode's loss = `Σ_valid value / (|valid| + 1e-8)`, `|valid|` over the whole batch.
///
/// Gradients flow into `pred_conf` only (labels, `c` and the points are constants).
/// NaN if the batch has no valid pixel.
///
/// # Panics
/// If the shapes disagree (`mask` `[B, N, H, W]`).
pub fn confidence_loss(
    pred_conf: Tensor<5>,
    target_conf: &Tensor<5>,
    aligned: &Tensor<5>,
    target: &Tensor<5>,
    mask: &Tensor<4, Bool>,
) -> ConfidenceLoss {
    let [b, n, h, w] = point_dims("aligned", aligned);
    expect_dims("pred_conf", pred_conf.dims(), [b, n, h, w, 1]);
    expect_dims("target_conf", target_conf.dims(), [b, n, h, w, 1]);
    expect_dims("mask", mask.dims(), [b, n, h, w]);
    let labels = confidence_labels(aligned, target);
    let x = pred_conf.reshape([b, n, h, w]);
    let c = target_conf.clone().detach().reshape([b, n, h, w]);
    let y = labels.labels.clone();

    let bce_map = x.clone() * y.clone().neg().add_scalar(1.0) - log_sigmoid(x.clone());
    let prob = sigmoid(x);
    let l1_map = (prob.clone() - c.clone()).abs();
    let hybrid_map = c.clone() * bce_map.clone() + c.clone().neg().add_scalar(1.0) * l1_map.clone();

    let invalid = mask.clone().bool_not();
    let valid = count(mask, bce_map.dtype()).add_scalar(1e-8);
    let mean_valid =
        |t: &Tensor<4>| tree_sum(t.clone().mask_fill(invalid.clone(), 0.0)) / valid.clone();
    ConfidenceLoss {
        hybrid: mean_valid(&hybrid_map),
        bce: mean_valid(&bce_map),
        l1: mean_valid(&l1_map),
        pos_ratio: mean_valid(&y).detach(),
        pred_mean: mean_valid(&prob).detach(),
        bce_weight: mean_valid(&c).detach(),
        bce_map,
        l1_map,
        hybrid_map,
        labels,
    }
}
