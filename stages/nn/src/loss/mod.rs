//! OTT3R distillation losses: the student's point map, confidences and poses against the cached
//! teacher (pi3's scale-invariant point / normal / camera losses plus OTT3R's confidence loss).
//!
//! The definitions, constants and evaluation order are those of
//! `tests/golden/losses/README.md` (OTT3R `ott3r/student/loss.py`, pi3 training branch), where
//! OTT3R and pi3 differ, OTT3R's. The order a training step evaluates them in is
//! [`ott3r_loss`]; every stage is public so it can be tested and reused on its own:
//!
//! 1. [`normalize_prediction`] / [`normalize_target`]: divide each sample by its mean point norm.
//! 2. [`depth_weights`]: `w = 1 / (max(z, 0.1 · mean view depth) + 1e-6)` from the teacher.
//! 3. [`roe_scale`]: the optimal scale `s*` per sample (weighted median on 4096 subsampled
//!    points, on the host, no gradient).
//! 4. [`point_loss`], 5. [`normal_loss`], 6. [`camera_loss`], 7. [`confidence_loss`].
//!
//! # Conventions
//! - Points `[B, N, H, W, 3]` in the camera frame (z forward), poses `[B, N, 4, 4]`
//!   camera-to-world `[[R, t], [0, 0, 0, 1]]`, confidences `[B, N, H, W, 1]` (student: logits,
//!   teacher: probabilities).
//! - The validity mask is a bool tensor `Tensor<4, Bool>` `[B, N, H, W]`, `true` = valid pixel
//!   (a float 0/1 mask converts with `mask.greater_elem(0.5)`).
//! - Every scalar loss is a `Tensor<1>` of shape `[1]`, on the inputs' device, so it can be
//!   `backward()`-ed on an autodiff device (`Device::flex().autodiff()`).
//! - Shape mismatches are programming errors: the functions panic with a message naming the
//!   tensors and shapes (see each function's `# Panics`).

mod camera;
mod confidence;
mod normal;
mod normalize;
mod point;
mod scale;
mod total;

pub use camera::{
    camera_loss, camera_loss_with, camera_pairs, CameraLoss, CameraLossOptions, TranslationNorm,
    HUBER_DELTA, MIN_BASELINE, TRANSLATION_WEIGHT,
};
pub use confidence::{
    confidence_labels, confidence_loss, ConfidenceLabels, ConfidenceLoss, ConfidenceMode,
    LABEL_THRESHOLD,
};
pub use normal::{depth_edges, normal_loss, NormalLoss, EDGE_RTOL};
pub use normalize::{normalize_prediction, normalize_target, sanitize_target, Normalized};
pub use point::{depth_weights, point_loss, DepthWeights, PointLoss};
pub use scale::{
    align_scale, roe_scale, roe_subsample_index, RoeSample, RoeScale, ScaleFit, ROE_POINTS,
};
pub use total::{ott3r_loss, LossTerms, LossWeights, StudentPrediction, TeacherTarget};

use burn::tensor::{Bool, DType, Tensor};

/// Euclidean norm over the last axis, kept as a size-1 axis, with a zero gradient at the zero
/// vector (torch's convention): burn's `sqrt` backward would give `0 · ∞ = NaN` there, which
/// would poison every gradient summed with it, even through a later mask.
pub(crate) fn norm_last<const D: usize>(v: Tensor<D>) -> Tensor<D> {
    let sq = v.square().sum_dim(D - 1);
    let zero = sq.clone().equal_elem(0.0);
    sq.mask_fill(zero.clone(), 1.0).sqrt().mask_fill(zero, 0.0)
}

/// Sum of all elements as a `[1]` tensor, reduced one axis at a time (last first). A flat
/// sequential float32 sum over a whole point map drifts by ~1e-6 relative (about 900 terms per
/// sample here, millions at training size); axis by axis, each partial sum has only as many
/// terms as one axis is long, which keeps the result within a few ulp of the reference's
/// (pairwise) reduction.
pub(crate) fn tree_sum<const D: usize>(t: Tensor<D>) -> Tensor<1> {
    let mut t = t;
    for d in (0..D).rev() {
        t = t.sum_dim(d);
    }
    t.reshape([1])
}

/// [`tree_sum`] over every axis but the first: `[B, ...]` → `[B]`.
pub(crate) fn tree_sum_per_sample<const D: usize>(t: Tensor<D>) -> Tensor<1> {
    let b = t.dims()[0];
    let mut t = t;
    for d in (1..D).rev() {
        t = t.sum_dim(d);
    }
    t.reshape([b])
}

/// Mean of all elements ([`tree_sum`] / count).
pub(crate) fn tree_mean<const D: usize>(t: Tensor<D>) -> Tensor<1> {
    let n: usize = t.dims().iter().product();
    tree_sum(t).div_scalar(n as f64)
}

/// Number of `true` entries of `mask` as a float `[1]` tensor of `dtype` (the reference divides
/// by such a float count, so its `+ 1e-8` vanishes for any count >= 1 in float32).
pub(crate) fn count<const D: usize>(mask: &Tensor<D, Bool>, dtype: DType) -> Tensor<1> {
    tree_sum(mask.clone().float().cast(dtype))
}

/// `mask` as 0/1 floats of `dtype`.
pub(crate) fn as_float<const D: usize>(mask: &Tensor<D, Bool>, dtype: DType) -> Tensor<D> {
    mask.clone().float().cast(dtype)
}

/// Panics unless `got == want`, naming the tensor: the losses are only defined for matching
/// shapes, and a silent broadcast would compute something else.
pub(crate) fn expect_dims<const D: usize>(what: &str, got: [usize; D], want: [usize; D]) {
    assert!(
        got == want,
        "loss input `{what}` has shape {got:?}, expected {want:?}"
    );
}

/// The `[B, N, H, W]` of a point map, checking its last axis is 3.
pub(crate) fn point_dims(what: &str, points: &Tensor<5>) -> [usize; 4] {
    let [b, n, h, w, c] = points.dims();
    assert!(
        c == 3,
        "loss input `{what}` must be [B, N, H, W, 3] points, got shape {:?}",
        points.dims()
    );
    [b, n, h, w]
}
