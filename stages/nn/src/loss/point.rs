//! Steps 2 and 4: depth weights from the teacher and the scale-aligned, weighted L1 point loss.

use burn::tensor::{Bool, Tensor};

use super::{as_float, count, expect_dims, point_dims, tree_sum};

/// Per-pixel weights of the point loss and the per-view depth floors they use.
#[derive(Debug, Clone)]
pub struct DepthWeights {
    /// `[B, N, H, W]` `w`, defined at every pixel (only valid ones are used).
    pub weights: Tensor<4>,
    /// `[B, N]` `floor_(b,n)`.
    pub floor: Tensor<2>,
}

/// Depth weights from the normalized, sanitized teacher points `target` (z = last coordinate):
///
/// `floor_(b,n) = 0.1 · [Σ_hw z·m / (H·W)] / [Σ_hw m / (H·W) + 1e-7]` per view (m = mask as
/// 0/1; the 1e-7 is added to the mean of the mask, not to the count), then
/// `w = 1 / (max(z, floor_(b,n)) + 1e-6)` at every pixel. No gradient is intended (teacher).
///
/// # Panics
/// If `target` is not `[B, N, H, W, 3]` or `mask` not `[B, N, H, W]`.
pub fn depth_weights(target: &Tensor<5>, mask: &Tensor<4, Bool>) -> DepthWeights {
    let [b, n, h, w] = point_dims("target", target);
    expect_dims("mask", mask.dims(), [b, n, h, w]);
    let z = target.clone().narrow(4, 2, 1).reshape([b, n, h, w]);
    let m = as_float(mask, z.dtype());
    let hw = (h * w) as f64;
    let mean_z = (z.clone() * m.clone())
        .sum_dim(3)
        .sum_dim(2)
        .reshape([b, n])
        .div_scalar(hw);
    let mean_m = m.sum_dim(3).sum_dim(2).reshape([b, n]).div_scalar(hw);
    let floor = mean_z.mul_scalar(0.1) / mean_m.add_scalar(1e-7);
    let weights = z
        .max_pair(floor.clone().reshape([b, n, 1, 1]).expand([b, n, h, w]))
        .add_scalar(1e-6)
        .recip();
    DepthWeights { weights, floor }
}

/// The point loss and what it is made of.
#[derive(Debug, Clone)]
pub struct PointLoss {
    /// `[1]` `local_pts_loss`.
    pub loss: Tensor<1>,
    /// `[B, N, H, W, 3]` `s*_b · pred` at every pixel (reused by the normal and confidence
    /// losses).
    pub aligned: Tensor<5>,
    /// `[B, N, H, W, 3]` the per-element terms `e`, 0 at invalid pixels.
    pub loss_map: Tensor<5>,
}

/// Scale-aligned weighted L1 between the normalized student `pred` and the normalized teacher
/// `target`:
///
/// `aligned = s*_b · pred` (all pixels; `scale` = s* `[B]` is used as a constant, no gradient),
/// `e = |aligned − target| · w` element-wise over the three coordinates at valid pixels, and
/// `local_pts_loss = Σ e / (3 · |valid|)`, one mean over the whole batch (not per sample).
/// Where `aligned − target` is exactly 0 the L1 subgradient is 0 (as in torch).
///
/// # Panics
/// If the shapes disagree: `pred`, `target` `[B, N, H, W, 3]`, `weights`, `mask` `[B, N, H, W]`,
/// `scale` `[B]`.
pub fn point_loss(
    pred: Tensor<5>,
    target: &Tensor<5>,
    weights: &Tensor<4>,
    scale: &Tensor<1>,
    mask: &Tensor<4, Bool>,
) -> PointLoss {
    let [b, n, h, w] = point_dims("pred", &pred);
    expect_dims("target", target.dims(), [b, n, h, w, 3]);
    expect_dims("weights", weights.dims(), [b, n, h, w]);
    expect_dims("mask", mask.dims(), [b, n, h, w]);
    expect_dims("scale", scale.dims(), [b]);
    let aligned = pred * scale.clone().detach().reshape([b, 1, 1, 1, 1]);
    let invalid = mask
        .clone()
        .bool_not()
        .reshape([b, n, h, w, 1])
        .expand([b, n, h, w, 3]);
    let loss_map = ((aligned.clone() - target.clone()).abs()
        * weights.clone().reshape([b, n, h, w, 1]))
    .mask_fill(invalid, 0.0);
    let loss = tree_sum(loss_map.clone()) / count(mask, loss_map.dtype()).mul_scalar(3.0);
    PointLoss {
        loss,
        aligned,
        loss_map,
    }
}
