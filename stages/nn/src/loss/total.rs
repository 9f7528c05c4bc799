//! Step 8: the whole OTT3R loss in the reference's order, every term returned for logging.

use burn::tensor::{Bool, Tensor};

use super::{
    camera_loss_with, confidence_loss, depth_weights, expect_dims, normal_loss,
    normalize_prediction, normalize_target, point_dims, point_loss, roe_scale, CameraLossOptions,
    ConfidenceMode,
};

/// Weights of the terms of the total (the point loss has weight 1).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct LossWeights {
    pub normal: f64,
    pub camera: f64,
    pub confidence: f64,
    /// Which confidence loss enters the total.
    pub confidence_mode: ConfidenceMode,
    /// Weight and unit of the translation term inside the camera loss (flattened:
    /// `translation_weight`, `translation_norm`).
    #[serde(flatten)]
    pub camera_terms: CameraLossOptions,
}

impl Default for LossWeights {
    /// The paper's weights: normal 1.0, camera 0.1, confidence 0.05 (hybrid), translation 100
    /// in point units.
    fn default() -> Self {
        Self {
            normal: 1.0,
            camera: 0.1,
            confidence: 0.05,
            confidence_mode: ConfidenceMode::Hybrid,
            camera_terms: CameraLossOptions::default(),
        }
    }
}

impl LossWeights {
    /// OTT3R's `configs/ott3r_base.yaml`: as the paper but camera 0.2.
    pub fn ott3r_base() -> Self {
        Self {
            camera: 0.2,
            ..Self::default()
        }
    }
}

/// The student's raw outputs.
#[derive(Debug, Clone)]
pub struct StudentPrediction {
    /// `[B, N, H, W, 3]` camera-frame points.
    pub local_points: Tensor<5>,
    /// `[B, N, H, W, 1]` confidence logits.
    pub conf: Tensor<5>,
    /// `[B, N, 4, 4]` camera-to-world poses.
    pub camera_poses: Tensor<4>,
}

/// The cached teacher outputs the student is distilled towards.
#[derive(Debug, Clone)]
pub struct TeacherTarget {
    /// `[B, N, H, W, 3]` camera-frame points, NaN (or any non-finite value) at invalid pixels.
    pub local_points: Tensor<5>,
    /// `[B, N, H, W, 1]` confidence probabilities.
    pub conf: Tensor<5>,
    /// `[B, N, 4, 4]` camera-to-world poses.
    pub camera_poses: Tensor<4>,
    /// `[B, N, H, W]` valid pixels.
    pub mask: Tensor<4, Bool>,
}

/// Every term of the loss, each a `[1]` tensor (the gradient-carrying ones are part of
/// `total`'s graph; statistics are detached).
#[derive(Debug, Clone)]
pub struct LossTerms {
    pub total: Tensor<1>,
    pub local_pts_loss: Tensor<1>,
    pub normal_loss: Tensor<1>,
    pub camera_loss: Tensor<1>,
    pub trans_loss: Tensor<1>,
    pub rot_loss: Tensor<1>,
    /// The confidence loss of the chosen mode, and all three modes.
    pub conf_loss: Tensor<1>,
    pub conf_loss_hybrid: Tensor<1>,
    pub conf_loss_bce: Tensor<1>,
    pub conf_loss_l1: Tensor<1>,
    pub conf_pos_ratio: Tensor<1>,
    pub conf_pred_mean: Tensor<1>,
    pub conf_bce_weight: Tensor<1>,
    /// `[B]` s* (detached).
    pub scale: Tensor<1>,
}

impl LossTerms {
    /// `(name, value)` of every scalar term, for logging (reads them back to the host).
    pub fn scalars(&self) -> Vec<(&'static str, f64)> {
        let v = |t: &Tensor<1>| t.clone().detach().into_scalar::<f64>();
        vec![
            ("total", v(&self.total)),
            ("local_pts_loss", v(&self.local_pts_loss)),
            ("normal_loss", v(&self.normal_loss)),
            ("camera_loss", v(&self.camera_loss)),
            ("trans_loss", v(&self.trans_loss)),
            ("rot_loss", v(&self.rot_loss)),
            ("conf_loss", v(&self.conf_loss)),
            ("conf_loss_hybrid", v(&self.conf_loss_hybrid)),
            ("conf_loss_bce", v(&self.conf_loss_bce)),
            ("conf_loss_l1", v(&self.conf_loss_l1)),
            ("conf_pos_ratio", v(&self.conf_pos_ratio)),
            ("conf_pred_mean", v(&self.conf_pred_mean)),
            ("conf_bce_weight", v(&self.conf_bce_weight)),
        ]
    }
}

/// The OTT3R training loss:
///
/// `total = local_pts_loss + w.normal · normal_loss + w.camera · camera_loss
///          + w.confidence · conf_loss(w.confidence_mode)`,
///
/// evaluated as the reference does: [`normalize_prediction`] / [`normalize_target`] (each by its
/// own mean valid-point norm), [`depth_weights`] from the teacher, s* = [`roe_scale`]
/// (detached), [`point_loss`], [`normal_loss`] on the aligned points, [`camera_loss`] on the
/// normalized poses with s*, [`confidence_loss`] with the aligned points. Gradients reach the
/// student's points (also through the normalization factor, which the camera term sees via the
/// translations), logits and poses; s* and everything from the teacher are constants.
///
/// A batch without any valid pixel gives zero for every term (as OTT3R), still connected to the
/// student's outputs so that `backward` works (with zero gradients).
///
/// # Panics
/// If the shapes disagree (see [`StudentPrediction`], [`TeacherTarget`]).
pub fn ott3r_loss(
    student: &StudentPrediction,
    teacher: &TeacherTarget,
    weights: &LossWeights,
) -> LossTerms {
    let [b, n, h, w] = point_dims("student.local_points", &student.local_points);
    expect_dims(
        "teacher.local_points",
        teacher.local_points.dims(),
        [b, n, h, w, 3],
    );
    expect_dims("student.conf", student.conf.dims(), [b, n, h, w, 1]);
    expect_dims("teacher.conf", teacher.conf.dims(), [b, n, h, w, 1]);
    expect_dims(
        "student.camera_poses",
        student.camera_poses.dims(),
        [b, n, 4, 4],
    );
    expect_dims(
        "teacher.camera_poses",
        teacher.camera_poses.dims(),
        [b, n, 4, 4],
    );
    expect_dims("teacher.mask", teacher.mask.dims(), [b, n, h, w]);
    let mask = &teacher.mask;

    let pred = normalize_prediction(
        student.local_points.clone(),
        student.camera_poses.clone(),
        mask,
    );
    let target = normalize_target(
        teacher.local_points.clone().detach(),
        teacher.camera_poses.clone().detach(),
        mask,
    );
    let dw = depth_weights(&target.points, mask);
    let roe = roe_scale(&pred.points, &target.points, &dw.weights, mask);
    if roe.samples.iter().all(|s| s.valid == 0) {
        return zero_terms(student, b);
    }
    let scale = roe.scale;

    let point = point_loss(pred.points, &target.points, &dw.weights, &scale, mask);
    let normal = normal_loss(point.aligned.clone(), &target.points, mask);
    let camera = camera_loss_with(pred.poses, target.poses, &scale, &weights.camera_terms);
    let conf = confidence_loss(
        student.conf.clone(),
        &teacher.conf,
        &point.aligned,
        &target.points,
        mask,
    );
    let conf_loss = conf.get(weights.confidence_mode);

    let total = point.loss.clone()
        + normal.loss.clone().mul_scalar(weights.normal)
        + camera.loss.clone().mul_scalar(weights.camera)
        + conf_loss.clone().mul_scalar(weights.confidence);
    LossTerms {
        total,
        local_pts_loss: point.loss,
        normal_loss: normal.loss,
        camera_loss: camera.loss,
        trans_loss: camera.trans_loss,
        rot_loss: camera.rot_loss,
        conf_loss,
        conf_loss_hybrid: conf.hybrid,
        conf_loss_bce: conf.bce,
        conf_loss_l1: conf.l1,
        conf_pos_ratio: conf.pos_ratio,
        conf_pred_mean: conf.pred_mean,
        conf_bce_weight: conf.bce_weight,
        scale,
    }
}

/// Every term 0, as `0 · Σ outputs` so the graph still reaches the student's outputs.
fn zero_terms(student: &StudentPrediction, b: usize) -> LossTerms {
    let zero = (student.local_points.clone().sum()
        + student.conf.clone().sum()
        + student.camera_poses.clone().sum())
    .mul_scalar(0.0);
    let z = || zero.clone();
    let stat = || zero.clone().detach();
    LossTerms {
        total: z(),
        local_pts_loss: z(),
        normal_loss: z(),
        camera_loss: z(),
        trans_loss: z(),
        rot_loss: z(),
        conf_loss: z(),
        conf_loss_hybrid: z(),
        conf_loss_bce: z(),
        conf_loss_l1: z(),
        conf_pos_ratio: stat(),
        conf_pred_mean: stat(),
        conf_bce_weight: stat(),
        scale: zero.detach().reshape([1]).expand([b]).add_scalar(1.0),
    }
}
