//! Step 6: relative-pose loss over all ordered view pairs.

use burn::tensor::{Int, Tensor, TensorData};

use super::{expect_dims, tree_mean};

/// Huber threshold of the translation term (torch `huber_loss` delta).
pub const HUBER_DELTA: f64 = 0.1;
/// Weight of the translation term inside the camera loss (`alpha`).
pub const TRANSLATION_WEIGHT: f64 = 100.0;

/// The camera loss and its parts.
#[derive(Debug, Clone)]
pub struct CameraLoss {
    /// `[1]` `100 · trans_loss + rot_loss`.
    pub loss: Tensor<1>,
    /// `[1]` mean Huber over all `B · N(N−1) · 3` translation coordinates.
    pub trans_loss: Tensor<1>,
    /// `[1]` mean geodesic rotation error (radians) over all `B · N(N−1)` pairs.
    pub rot_loss: Tensor<1>,
    /// `[B, N, 4, 4]` student poses with translations multiplied by s*.
    pub pred_scaled: Tensor<4>,
    /// `[B, N, N, 4, 4]` `inverse(P_i) @ P_j` for every (i, j), diagonal included.
    pub rel_pred: Tensor<5>,
    pub rel_target: Tensor<5>,
    /// `[B, P, 3]` relative translations of the pairs of [`camera_pairs`].
    pub t_pred: Tensor<3>,
    pub t_target: Tensor<3>,
    /// `[B, P]` clamped cosines and rotation errors (radians) of the pairs.
    pub rot_cos: Tensor<2>,
    pub rot_err: Tensor<2>,
}

/// The unit of the translation term's differences.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TranslationNorm {
    /// The reference's: translations in the sample's normalised point units (mean point
    /// distance 1). A 30 Hz video's baselines are then 0.004-0.04, deep in the Huber's
    /// quadratic zone, and a reversed direction costs almost nothing.
    #[default]
    Points,
    /// Each sample's differences divided by its mean teacher baseline (mean `|t|` over the
    /// pairs, a constant): a translation's direction costs the same on a short baseline as
    /// on a wide one, its length stays supervised (departs from the paper;
    /// docs/results/2026-12-18-7scenes.md, "Translation").
    Baseline,
}

/// How the camera loss weighs and scales its translation term.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct CameraLossOptions {
    /// `alpha` in `alpha · trans_loss + rot_loss` (the reference: [`TRANSLATION_WEIGHT`]).
    pub translation_weight: f64,
    pub translation_norm: TranslationNorm,
}

impl Default for CameraLossOptions {
    /// The reference's: alpha 100, point units.
    fn default() -> Self {
        Self {
            translation_weight: TRANSLATION_WEIGHT,
            translation_norm: TranslationNorm::Points,
        }
    }
}

/// Smallest mean baseline [`TranslationNorm::Baseline`] divides by, in normalised point units
/// (a sample of one repeated frame would otherwise divide by zero).
pub const MIN_BASELINE: f64 = 1e-4;

/// The ordered pairs `(i, j)`, `i ≠ j`, in row-major order: `N(N−1)` of them.
pub fn camera_pairs(n: usize) -> Vec<(usize, usize)> {
    (0..n)
        .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
        .collect()
}

/// Camera loss between normalized student poses `pred` and normalized teacher poses `target`
/// (`[B, N, 4, 4]` camera-to-world), with the student translations multiplied by `scale` = s*
/// `[B]` (a constant):
///
/// for every ordered pair `(i, j)`, `i ≠ j` ([`camera_pairs`]), `rel_ij = inverse(P_i) @ P_j`
/// with the rigid inverse `[[Rᵀ, −Rᵀt], [0, 0, 0, 1]]` and a full 4×4 product (so `P_j`'s bottom
/// row takes part, and gets a gradient); the same for the teacher.
/// - `trans_loss` = mean over all `B · N(N−1) · 3` coordinates of `Huber(d)`,
///   `d = t_student − t_teacher` of rel, `Huber(d) = 0.5 d²` if `|d| < 0.1` else
///   `0.1 (|d| − 0.05)`;
/// - `rot_loss` = mean over the pairs of `acos(clamp((tr(R_sᵀ R_t) − 1) / 2, −1 + 1e-6, 1 − 1e-6))`;
/// - `camera_loss = 100 · trans_loss + rot_loss`.
///
/// With `N = 1` there is no pair and the means are NaN.
///
/// # Panics
/// If `pred`, `target` are not both `[B, N, 4, 4]` or `scale` is not `[B]`.
pub fn camera_loss(pred: Tensor<4>, target: Tensor<4>, scale: &Tensor<1>) -> CameraLoss {
    camera_loss_with(pred, target, scale, &CameraLossOptions::default())
}

/// [`camera_loss`] with its translation weight and unit chosen ([`CameraLossOptions`]); the
/// defaults give the reference's loss bit for bit.
pub fn camera_loss_with(
    pred: Tensor<4>,
    target: Tensor<4>,
    scale: &Tensor<1>,
    opts: &CameraLossOptions,
) -> CameraLoss {
    let [b, n, r, c] = pred.dims();
    assert!(
        r == 4 && c == 4,
        "loss input `pred` poses must be [B, N, 4, 4], got {:?}",
        pred.dims()
    );
    expect_dims("target", target.dims(), [b, n, 4, 4]);
    expect_dims("scale", scale.dims(), [b]);
    let device = pred.device();
    let dtype = pred.dtype();

    // Multiply by `s·E + (1 − E)` (E = 1 on the translation entries): `t · s` there, `x · 1`
    // elsewhere, bit for bit what an in-place `t *= s` gives.
    let mut e = vec![0.0f32; 16];
    for row in 0..3 {
        e[row * 4 + 3] = 1.0;
    }
    let e = Tensor::<4>::from_data(TensorData::new(e, [1, 1, 4, 4]), (&device, dtype));
    let factor = scale.clone().detach().reshape([b, 1, 1, 1]) * e.clone() - e.sub_scalar(1.0);
    let pred_scaled = pred * factor;

    let rel_pred = relative_poses(pred_scaled.clone());
    let rel_target = relative_poses(target);

    let pairs = camera_pairs(n);
    let p = pairs.len();
    let flat: Vec<i64> = pairs.iter().map(|&(i, j)| (i * n + j) as i64).collect();
    let idx = Tensor::<1, Int>::from_data(TensorData::new(flat, [p]), &device);
    let pick = |rel: &Tensor<5>| rel.clone().reshape([b, n * n, 4, 4]).select(1, idx.clone());
    let (sp, st) = (pick(&rel_pred), pick(&rel_target));

    let t_pred = sp
        .clone()
        .slice([0..b, 0..p, 0..3, 3..4])
        .reshape([b, p, 3]);
    let t_target = st
        .clone()
        .slice([0..b, 0..p, 0..3, 3..4])
        .reshape([b, p, 3]);
    let mut d = t_pred.clone() - t_target.clone();
    if opts.translation_norm == TranslationNorm::Baseline {
        // Mean teacher baseline per sample, [B, 1, 1]; the teacher is a constant.
        let baseline = t_target
            .clone()
            .detach()
            .square()
            .sum_dim(2)
            .sqrt()
            .mean_dim(1)
            .clamp_min(MIN_BASELINE);
        d = d / baseline;
    }
    let ad = d.clone().abs();
    let quadratic = d.square().mul_scalar(0.5);
    let linear = ad
        .clone()
        .sub_scalar(0.5 * HUBER_DELTA)
        .mul_scalar(HUBER_DELTA);
    let trans_loss = linear.mask_where(ad.lower_elem(HUBER_DELTA), quadratic);
    let trans_loss = tree_mean(trans_loss);

    let rs = sp.slice([0..b, 0..p, 0..3, 0..3]);
    let rt = st.slice([0..b, 0..p, 0..3, 0..3]);
    // tr(R_sᵀ R_t) = Σ_kl R_s[k,l] R_t[k,l].
    let trace = (rs * rt).reshape([b, p, 9]).sum_dim(2).reshape([b, p]);
    let rot_cos = trace
        .sub_scalar(1.0)
        .div_scalar(2.0)
        .clamp(-1.0 + 1e-6, 1.0 - 1e-6);
    let rot_err = rot_cos.clone().acos();
    let rot_loss = tree_mean(rot_err.clone());

    let loss = trans_loss.clone().mul_scalar(opts.translation_weight) + rot_loss.clone();
    CameraLoss {
        loss,
        trans_loss,
        rot_loss,
        pred_scaled,
        rel_pred,
        rel_target,
        t_pred,
        t_target,
        rot_cos,
        rot_err,
    }
}

/// `[B, N, N, 4, 4]` with entry (i, j) = `inverse(P_i) @ P_j` (rigid inverse, full product).
fn relative_poses(poses: Tensor<4>) -> Tensor<5> {
    let [b, n, _, _] = poses.dims();
    let device = poses.device();
    let dtype = poses.dtype();
    let rot = poses.clone().slice([0..b, 0..n, 0..3, 0..3]);
    let t = poses.clone().slice([0..b, 0..n, 0..3, 3..4]);
    let rot_t = rot.swap_dims(2, 3);
    let t_inv = rot_t.clone().matmul(t).neg();
    let bottom = Tensor::<4>::from_data(
        TensorData::new(vec![0.0f32, 0.0, 0.0, 1.0], [1, 1, 1, 4]),
        (&device, dtype),
    )
    .expand([b, n, 1, 4]);
    let inv = Tensor::cat(vec![Tensor::cat(vec![rot_t, t_inv], 3), bottom], 2);
    let left = inv
        .reshape([b, n, 1, 4, 4])
        .expand([b, n, n, 4, 4])
        .reshape([b * n * n, 4, 4]);
    let right = poses
        .reshape([b, 1, n, 4, 4])
        .expand([b, n, n, 4, 4])
        .reshape([b * n * n, 4, 4]);
    left.matmul(right).reshape([b, n, n, 4, 4])
}
