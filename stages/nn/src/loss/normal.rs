//! Step 5: surface-normal loss, four normals per 2×2 cell, angle to the teacher's.

use burn::tensor::{Bool, Tensor};

use super::{expect_dims, norm_last, point_dims, tree_mean};

/// Relative depth jump over a 3×3 window that makes a teacher pixel a depth edge.
pub const EDGE_RTOL: f64 = 0.03;

const DEG: f64 = std::f64::consts::PI / 180.0;

/// The normal loss and what it is made of.
#[derive(Debug, Clone)]
pub struct NormalLoss {
    /// `[1]` `normal_loss`.
    pub loss: Tensor<1>,
    /// `[B, N, H−1, W−1]` sum over the cell's four normals of `valid · f(angle)`.
    pub cell_loss: Tensor<4>,
    /// `[B, N, H−1, W−1, 4]` raw (unclamped) angle in radians where `cell_mask`, 0 elsewhere.
    pub angle: Tensor<5>,
    /// `[B, N, H−1, W−1, 4]` whether each normal's three corners are in `normal_mask`.
    pub cell_mask: Tensor<5, Bool>,
    /// `[B, N, H, W]` `mask AND NOT edge`.
    pub normal_mask: Tensor<4, Bool>,
    /// `[B, N, H, W]` `NOT edge` (teacher depth edges, no mask used).
    pub not_edge: Tensor<4, Bool>,
    /// `[B, N, H−1, W−1, 4, 3]` unnormalized normals of the student and the teacher.
    pub normals_pred: Tensor<6>,
    pub normals_target: Tensor<6>,
}

/// Teacher depth edges from `z` `[B, N, H, W]`: over each pixel's 3×3 window, clipped at the
/// image border, `diff = max z − min z` and `r = diff / z` (NaN → 0, +inf counts as the largest
/// float); `edge = r > rtol`. No mask is used, so the zeros at invalid pixels make their
/// neighbours edges. No gradient is intended (teacher).
pub fn depth_edges(z: &Tensor<4>, rtol: f64) -> Tensor<4, Bool> {
    let [b, n, h, w] = z.dims();
    // A window clipped at the border has the same max and min as one over a border-replicated
    // image.
    let zp = Tensor::cat(
        vec![
            z.clone().narrow(2, 0, 1),
            z.clone(),
            z.clone().narrow(2, h - 1, 1),
        ],
        2,
    );
    let zp = Tensor::cat(
        vec![
            zp.clone().narrow(3, 0, 1),
            zp.clone(),
            zp.narrow(3, w - 1, 1),
        ],
        3,
    );
    let mut hi = zp.clone().narrow(2, 0, h).narrow(3, 0, w);
    let mut lo = hi.clone();
    for di in 0..3 {
        for dj in 0..3 {
            let s = zp.clone().narrow(2, di, h).narrow(3, dj, w);
            hi = hi.max_pair(s.clone());
            lo = lo.min_pair(s);
        }
    }
    let r = (hi - lo) / z.clone();
    let nan = r.clone().is_nan();
    let edge = r.mask_fill(nan, 0.0).greater_elem(rtol);
    debug_assert_eq!(edge.dims(), [b, n, h, w]);
    edge
}

/// Normal loss between the aligned student points `aligned` (`s* · pred`) and the normalized,
/// sanitized teacher points `target`:
///
/// - `normal_mask = mask AND NOT` [`depth_edges`]`(teacher z, 0.03)`;
/// - for each 2×2 cell with corners LU (i,j), RU (i,j+1), LD (i+1,j), RD (i+1,j+1), four
///   unnormalized normals, 0: `(RU−RD)×(LD−RD)`, 1: `(LU−RU)×(RD−RU)`, 2: `(LD−LU)×(RU−LU)`,
///   3: `(RD−LD)×(LU−LD)`, each valid if its three corners are in `normal_mask`; same for the
///   teacher;
/// - `angle = atan2(‖n_s × n_t‖ + 1e-12, n_s · n_t)`, clamped to [1°, 90°];
///   `f(a) = 0.5 a² / β` if `a < β` else `a − 0.5 β`, `β = 3°` (radians throughout);
/// - `cell_loss = Σ_4 valid · f(angle)`;
///   `normal_loss = mean of cell_loss over all B·N·(H−1)·(W−1) cells / (4 · max(H, W))`
///   (cells without valid normals count as 0 in the mean).
///
/// Invalid normals get exactly zero gradient (their atan2 arguments are replaced before the
/// call, so a zero teacher normal cannot produce NaN).
///
/// # Panics
/// If `aligned`, `target` are not both `[B, N, H, W, 3]`, `mask` not `[B, N, H, W]`, or
/// `H < 2` or `W < 2` (no cell).
pub fn normal_loss(aligned: Tensor<5>, target: &Tensor<5>, mask: &Tensor<4, Bool>) -> NormalLoss {
    let [b, n, h, w] = point_dims("aligned", &aligned);
    expect_dims("target", target.dims(), [b, n, h, w, 3]);
    expect_dims("mask", mask.dims(), [b, n, h, w]);
    assert!(h >= 2 && w >= 2, "normal loss needs H, W >= 2, got {h}x{w}");

    let z = target.clone().narrow(4, 2, 1).reshape([b, n, h, w]);
    let not_edge = depth_edges(&z, EDGE_RTOL).bool_not();
    let normal_mask = mask.clone().bool_and(not_edge.clone());

    let normals_pred = cell_normals(aligned);
    let normals_target = cell_normals(target.clone());
    let cell_mask = cell_validity(&normal_mask);

    let (hc, wc) = (h - 1, w - 1);
    let invalid = cell_mask.clone().bool_not();
    let cross = normals_pred.clone().cross(normals_target.clone(), 5);
    let sin_part = norm_last(cross)
        .reshape([b, n, hc, wc, 4])
        .add_scalar(1e-12);
    let cos_part = (normals_pred.clone() * normals_target.clone())
        .sum_dim(5)
        .reshape([b, n, hc, wc, 4]);
    let sin_part = sin_part.mask_fill(invalid.clone(), 1.0);
    let cos_part = cos_part.mask_fill(invalid.clone(), 1.0);
    let raw = sin_part.atan2(cos_part);

    let beta = 3.0 * DEG;
    let a = raw.clone().clamp(DEG, 90.0 * DEG);
    let quadratic = a.clone().square().mul_scalar(0.5 / beta);
    let linear = a.clone().sub_scalar(0.5 * beta);
    let f = linear
        .mask_where(a.lower_elem(beta), quadratic)
        .mask_fill(invalid.clone(), 0.0);
    let cell_loss = f.sum_dim(4).reshape([b, n, hc, wc]);
    let loss = tree_mean(cell_loss.clone()).div_scalar((4 * h.max(w)) as f64);
    NormalLoss {
        loss,
        cell_loss,
        angle: raw.mask_fill(invalid, 0.0),
        cell_mask,
        normal_mask,
        not_edge,
        normals_pred,
        normals_target,
    }
}

/// `[B, N, H−1, W−1, 4, 3]` the four corner normals of every 2×2 cell.
fn cell_normals(p: Tensor<5>) -> Tensor<6> {
    let [_, _, h, w, _] = p.dims();
    let corner = |i: usize, j: usize| p.clone().narrow(2, i, h - 1).narrow(3, j, w - 1);
    let (lu, ru, ld, rd) = (corner(0, 0), corner(0, 1), corner(1, 0), corner(1, 1));
    let normal = |a: &Tensor<5>, o: &Tensor<5>, c: &Tensor<5>| {
        (a.clone() - o.clone()).cross(c.clone() - o.clone(), 4)
    };
    Tensor::stack(
        vec![
            normal(&ru, &rd, &ld),
            normal(&lu, &ru, &rd),
            normal(&ld, &lu, &ru),
            normal(&rd, &ld, &lu),
        ],
        4,
    )
}

/// `[B, N, H−1, W−1, 4]` whether each corner normal's three pixels are valid.
fn cell_validity(m: &Tensor<4, Bool>) -> Tensor<5, Bool> {
    let [_, _, h, w] = m.dims();
    let corner = |i: usize, j: usize| m.clone().narrow(2, i, h - 1).narrow(3, j, w - 1);
    let (lu, ru, ld, rd) = (corner(0, 0), corner(0, 1), corner(1, 0), corner(1, 1));
    let all3 = |a: &Tensor<4, Bool>, b: &Tensor<4, Bool>, c: &Tensor<4, Bool>| {
        a.clone().bool_and(b.clone()).bool_and(c.clone())
    };
    Tensor::stack(
        vec![
            all3(&ru, &ld, &rd),
            all3(&lu, &rd, &ru),
            all3(&ld, &ru, &lu),
            all3(&rd, &lu, &ld),
        ],
        4,
    )
}
