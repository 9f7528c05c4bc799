//! Step 1: per-sample normalization by the mean point norm over valid pixels.

use burn::tensor::{Bool, Tensor, TensorData};

use super::{as_float, expect_dims, norm_last, point_dims, tree_sum_per_sample};

/// A point map and its poses divided by the sample's normalization factor.
#[derive(Debug, Clone)]
pub struct Normalized {
    /// `[B, N, H, W, 3]`, every pixel (valid or not) divided by `norm_factor[b]`.
    pub points: Tensor<5>,
    /// `[B, N, 4, 4]`, translations (rows 0-2, column 3) divided by `norm_factor[b]`.
    pub poses: Tensor<4>,
    /// `[B]` the factors `nf_b` (1 for a sample without valid pixels).
    pub norm_factor: Tensor<1>,
}

/// Replace every non-finite coordinate (NaN, ±inf) by 0: the teacher cache stores NaN at
/// invalid pixels, and one NaN would otherwise reach every sum it takes part in (a masked
/// product `NaN · 0` is still NaN).
pub fn sanitize_target(points: Tensor<5>) -> Tensor<5> {
    let bad = points.clone().is_finite().bool_not();
    points.mask_fill(bad, 0.0)
}

/// Normalize the student's prediction, per sample `b`:
///
/// `nf_b = max( Σ_{valid} ‖p‖₂ / (|V_b| + 1e-8), 1e-6 )` (`|V_b|` = valid pixels of the sample,
/// counted as a float), then `points / nf_b` at all pixels and `t / nf_b` for the translations of
/// the sample's poses; rotations and the bottom row are untouched. A sample without valid
/// pixels is left as is (`nf_b = 1`). Gradients flow through `nf_b` (the norm has a zero
/// gradient at a zero point, as in torch).
///
/// # Panics
/// If `points` is not `[B, N, H, W, 3]`, `poses` not `[B, N, 4, 4]` or `mask` not `[B, N, H, W]`.
pub fn normalize_prediction(
    points: Tensor<5>,
    poses: Tensor<4>,
    mask: &Tensor<4, Bool>,
) -> Normalized {
    let [b, n, h, w] = point_dims("points", &points);
    expect_dims("poses", poses.dims(), [b, n, 4, 4]);
    expect_dims("mask", mask.dims(), [b, n, h, w]);
    let dtype = points.dtype();
    let valid = as_float(mask, dtype);
    let norms = norm_last(points.clone())
        .reshape([b, n, h, w])
        .mask_fill(mask.clone().bool_not(), 0.0);
    let total = tree_sum_per_sample(norms);
    let counted = tree_sum_per_sample(valid);
    let empty = counted.clone().equal_elem(0.0);
    let nf = (total / counted.add_scalar(1e-8))
        .clamp_min(1e-6)
        .mask_fill(empty, 1.0);

    let points = points / nf.clone().reshape([b, 1, 1, 1, 1]);
    // Divide by `nf·E + (1 − E)`, E = 1 on the translation entries: exactly `t / nf` there and
    // `x / 1` elsewhere, so the values equal an in-place `t /= nf`.
    let mut e = vec![0.0f32; 16];
    for r in 0..3 {
        e[r * 4 + 3] = 1.0;
    }
    let e = Tensor::<4>::from_data(TensorData::new(e, [1, 1, 4, 4]), (&poses.device(), dtype));
    let divisor = nf.clone().reshape([b, 1, 1, 1]) * e.clone() - e.sub_scalar(1.0);
    let poses = poses / divisor;
    Normalized {
        points,
        poses,
        norm_factor: nf,
    }
}

/// Normalize the teacher's target: [`sanitize_target`] first (non-finite → 0), then the same
/// normalization as [`normalize_prediction`] with the teacher's own factor
/// `nf_b = max(Σ_{valid} ‖p‖₂ / (|V_b| + 1e-8), 1e-6)`.
///
/// # Panics
/// As [`normalize_prediction`].
pub fn normalize_target(points: Tensor<5>, poses: Tensor<4>, mask: &Tensor<4, Bool>) -> Normalized {
    normalize_prediction(sanitize_target(points), poses, mask)
}
