//! Params of `train`: every field with its meaning and default, the defaults stated once
//! ([`Default`]); the serialized form (what the fingerprint hashes) leaves out the params
//! added later at their defaults, so older recipes keep their fingerprints.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::placement::Precision;

/// Params of `train`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct TrainParams {
    /// Student preset: `tiny`, `ott3r_small` (55M), `ott3r_base` (102M). Default `tiny`.
    pub model: String,
    /// Optimizer steps. Default 200.
    pub steps: usize,
    /// Peak learning rate. Default 1e-4.
    pub lr: f64,
    /// Cosine floor. Default 1e-5.
    pub min_lr: f64,
    /// Linear warmup steps. Default 20.
    pub warmup_steps: usize,
    /// AdamW weight decay (betas 0.9 / 0.95). Default 0.01.
    pub weight_decay: f64,
    /// Global gradient-norm clip. Default 1.0.
    pub grad_clip: f64,
    /// Samples per micro-batch. Default 1.
    pub batch_size: usize,
    /// Micro-batches per optimizer step. Default 1.
    pub accumulation: usize,
    /// Views per sample the student sees (a random subset, randomly ordered; at most the
    /// cache's views). Default 8.
    pub views: usize,
    /// Checkpoint every K steps. Default 50.
    pub checkpoint_every: usize,
    /// Held-out validation loss every K steps (and at the last step). Default 50.
    pub val_every: usize,
    /// Validation samples (first ones of `val_split`, fixed views). Default 4.
    pub val_samples: usize,
    /// Views of each validation sample: its first `val_views` (at most its own count), so
    /// held-out scores can use whole 8-view samples while training sees fewer. Default: `views`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub val_views: Option<usize>,
    /// Training samples: this split. Default `train`.
    pub split: String,
    /// Validation samples: this split. Default `test`.
    pub val_split: String,
    /// Early stopping: score the student on this split's samples at every validation too and
    /// output the weights of the best one (`select_by`) instead of the last step's. Use a split
    /// that is neither trained on nor tested on (`sample`'s `holdout_tail` makes one).
    /// Default: none (the last step's weights, the paper).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub select_split: Option<String>,
    /// Selection samples: the first ones of `select_split`. Default: `val_samples`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub select_samples: Option<usize>,
    /// What the selection minimises: the sum of these validation metrics, each relative to its
    /// value at the first validation (loss terms such as `total` or `rot_loss`, or the held-out
    /// `abs_rel`, `rot_err_median`, `trans_err_median`). Default `[total]`.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub select_by: Vec<String>,
    /// Probability that a training sample is mirrored left-right with its labels (images,
    /// points, confidences, masks, poses: `augment::mirror_sample`), drawn per sample and step.
    /// Not in the paper. Default 0: no augmentation.
    #[serde(skip_serializing_if = "is_zero")]
    pub flip_augment: f64,
    /// Extra SQL predicate on the cache's metadata selecting training samples (a sample is
    /// kept when one of its views matches), e.g. `valid_fraction > 0.5`.
    #[serde(rename = "where", skip_serializing_if = "Option::is_none")]
    pub where_: Option<String>,
    /// Weight of the normal loss (the point loss has weight 1). Default 1.0 (the paper).
    pub normal_weight: f64,
    /// Weight of the camera loss, lambda_cam. Default 0.1 (the paper; the reference's base
    /// config uses 0.2, `recipes/7scenes-gt.yaml` 1.0: docs/results/2026-12-18-7scenes.md,
    /// "Pose").
    pub camera_weight: f64,
    /// Weight of the confidence loss. Default 0.05 (the paper).
    pub conf_weight: f64,
    /// Which confidence loss enters the total: `hybrid` (the paper's), `l1` or `bce`. Default
    /// `hybrid`.
    pub conf_mode: ConfMode,
    /// Weight alpha of the translation term inside the camera loss
    /// (`alpha · translation + rotation`). Default 100 (the reference).
    pub translation_weight: f64,
    /// Unit of the translation term: `points` (the reference: the sample's normalised point
    /// units, where a 30 Hz video's baselines are a few hundredths and their directions cost
    /// almost nothing) or `baseline` (each sample's translation differences divided by its mean
    /// teacher baseline, so a direction costs the same on short and wide baselines;
    /// docs/results/2026-12-18-7scenes.md, "Translation"). Default `points`.
    pub translation_norm: TransNorm,
    /// Encoder initialisation: a DINOv2-layout safetensors file (`dinov2_vits14` or `_reg`,
    /// for the ViT-S/14 students) whose tensors become the encoder's; decoder and heads start
    /// fresh. Relative to the recipe; its content is fingerprinted. Default: from scratch.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub encoder_init: Option<String>,
    /// Key prefix of the encoder tensors in `encoder_init` (DINOv2's hub files: none; a
    /// checkpoint that nests the ViT, such as DUNE's, e.g. `encoder.` or `module.backbone.`).
    pub encoder_prefix: String,
    /// Devices, one model replica each: data parallel, `accumulation` micro-batches per device
    /// and step (micro-batch i on device i mod D), gradients averaged on the host. `cpu`, or in
    /// a `--features wgpu` build `wgpu`, `wgpu:0`, `wgpu:1`, ..., in a `--features cuda` build
    /// `cuda`, `cuda:0`, `cuda:1`, ... (see `ott3r_nn::device`). Default `[cpu]`.
    #[serde(skip_serializing_if = "is_cpu_only")]
    pub devices: Vec<String>,
    /// Precision of forward and backward passes: `f32`, `bf16` or `f16`. Master weights,
    /// optimizer state, checkpoints and the student file stay f32; the loss is computed in
    /// f32. A device that cannot compute in it is an error. Default `f32` (bf16 on a CPU works
    /// but is slower than f32).
    #[serde(skip_serializing_if = "Precision::is_f32")]
    pub precision: Precision,
}

/// Every default of `train` in one place (the doc comment of each field says it too; an
/// e2e test checks that the two agree).
impl Default for TrainParams {
    fn default() -> Self {
        TrainParams {
            model: "tiny".into(),
            steps: 200,
            lr: 1e-4,
            min_lr: 1e-5,
            warmup_steps: 20,
            weight_decay: 0.01,
            grad_clip: 1.0,
            batch_size: 1,
            accumulation: 1,
            views: 8,
            checkpoint_every: 50,
            val_every: 50,
            val_samples: 4,
            val_views: None,
            split: "train".into(),
            val_split: "test".into(),
            select_split: None,
            select_samples: None,
            select_by: Vec::new(),
            flip_augment: 0.0,
            where_: None,
            normal_weight: 1.0,
            camera_weight: 0.1,
            conf_weight: 0.05,
            conf_mode: ConfMode::default(),
            translation_weight: ott3r_nn::loss::TRANSLATION_WEIGHT,
            translation_norm: TransNorm::default(),
            encoder_init: None,
            encoder_prefix: String::new(),
            devices: crate::placement::cpu_list(),
            precision: Precision::default(),
        }
    }
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

pub(super) fn is_cpu_only(d: &[String]) -> bool {
    d.len() == 1 && d[0] == "cpu"
}

/// The confidence loss.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum ConfMode {
    #[default]
    Hybrid,
    L1,
    Bce,
}

/// The translation term's unit (`ott3r_nn::loss::TranslationNorm`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum TransNorm {
    #[default]
    Points,
    Baseline,
}
