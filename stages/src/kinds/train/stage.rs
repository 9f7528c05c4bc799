//! The `train` stage: a student distilled from a training cache.
//!
//! Every optimizer step draws `batch_size x accumulation` training samples and, per sample,
//! `views` of its views in a random order (so pose cannot be read from the view index), all
//! from (recipe seed, step) only. The student sees the source images resized to the cache's
//! map size (PIL-exact LANCZOS) and is supervised by the decoded cache (points, confidence,
//! mask, poses) through the OTT3R losses (`ott3r_nn::loss`). AdamW, linear warmup then
//! cosine to `min_lr`, global-norm clipping (`ott3r_nn::train`).
//!
//! Checkpoints (weights, optimizer state, step) go to `<stage>/_work/checkpoints/<fingerprint>/`
//! every `checkpoint_every` steps; a killed run resumes from the newest one of the same
//! fingerprint, and because the data order depends only on (seed, step) the resumed loss
//! curve continues the interrupted one. `run --force` removes them and starts from step 0. Outputs: `log` (one row per step: lr, every loss
//! term, gradient norm, samples/s, and validation terms every `val_every` steps) and the
//! artifacts `student.safetensors` + `student.json` (the model config).

use pipeline::stage::Context as _;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use crate::placement::Precision;
use arrow::array::{ArrayRef, Float64Array, RecordBatch, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use ott3r_nn::loss::{CameraLossOptions, ConfidenceMode, LossWeights, TranslationNorm};
use ott3r_nn::train::{lr_at, Batch, Placement, TrainConfig, Trainer};
use ott3r_nn::Pi3Config;
use pipeline::dataset::Table;
use pipeline::stage::{
    Columns, InputSlot, OutputDecl, OutputSlot, ParamError, PartOutput, Stage, StageContext,
    StageError, StageResult, TableDoc, TypedStage,
};
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::io::image::decode_rgb;
use crate::io::preprocess::{resize_lanczos_u8, to_chw_f32};
use crate::rng::{derive_seed, Rng};
use crate::tables::cache::{CacheReader, CachedSample};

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
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_views: Option<usize>,
    /// Training samples: this split. Default `train`.
    pub split: String,
    /// Validation samples: this split. Default `test`.
    pub val_split: String,
    /// Early stopping: score the student on this split's samples at every validation too and
    /// output the weights of the best one (`select_by`) instead of the last step's. Use a split
    /// that is neither trained on nor tested on (`sample`'s `holdout_tail` makes one).
    /// Default: none (the last step's weights, the paper).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub select_split: Option<String>,
    /// Selection samples: the first ones of `select_split`. Default: `val_samples`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub select_samples: Option<usize>,
    /// What the selection minimises: the sum of these validation metrics, each relative to its
    /// value at the first validation (loss terms such as `total` or `rot_loss`, or the held-out
    /// `abs_rel`, `rot_err_median`, `trans_err_median`). Default `[total]`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub select_by: Vec<String>,
    /// Probability that a training sample is mirrored left-right with its labels (images,
    /// points, confidences, masks, poses: `augment::mirror_sample`), drawn per sample and step.
    /// Not in the paper. Default 0: no augmentation.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub flip_augment: f64,
    /// Extra SQL predicate on the cache's metadata selecting training samples (a sample is
    /// kept when one of its views matches), e.g. `valid_fraction > 0.5`.
    #[serde(default, rename = "where", skip_serializing_if = "Option::is_none")]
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
    #[serde(default)]
    pub conf_mode: ConfMode,
    /// Weight alpha of the translation term inside the camera loss
    /// (`alpha · translation + rotation`). Default 100 (the reference).
    pub translation_weight: f64,
    /// Unit of the translation term: `points` (the reference: the sample's normalised point
    /// units, where a 30 Hz video's baselines are a few hundredths and their directions cost
    /// almost nothing) or `baseline` (each sample's translation differences divided by its mean
    /// teacher baseline, so a direction costs the same on short and wide baselines;
    /// docs/results/2026-12-18-7scenes.md, "Translation"). Default `points`.
    #[serde(default)]
    pub translation_norm: TransNorm,
    /// Encoder initialisation: a DINOv2-layout safetensors file (`dinov2_vits14` or `_reg`,
    /// for the ViT-S/14 students) whose tensors become the encoder's; decoder and heads start
    /// fresh. Relative to the recipe; its content is fingerprinted. Default: from scratch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoder_init: Option<String>,
    /// Key prefix of the encoder tensors in `encoder_init` (DINOv2's hub files: none; a
    /// checkpoint that nests the ViT, such as DUNE's, e.g. `encoder.` or `module.backbone.`).
    #[serde(default)]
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
    #[serde(default, skip_serializing_if = "Precision::is_f32")]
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

fn is_cpu_only(d: &[String]) -> bool {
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

pub struct Train {
    p: TrainParams,
    model: Pi3Config,
    /// Decoded, resized source images by path (the demo revisits them every epoch).
    images: Mutex<HashMap<String, Arc<Vec<f32>>>>,
}

impl TypedStage for Train {
    const KIND: &'static str = "train";
    // 2: per-group gradient norms, per-term gradient probes and held-out scores in the log.
    const VERSION: u32 = 2;
    const DOC: &'static str = "Distils a student (tiny / ott3r_small / ott3r_base) from a training cache with the OTT3R losses: AdamW, warmup + cosine, clipping, accumulation, resumable checkpoints, a per-step log and held-out validation.";
    const INPUTS: &'static [InputSlot] = &[InputSlot {
        name: "cache",
        required: true,
        doc: "a training cache (`quantize`)",
    }];
    const USES_SEED: bool = true;
    const OUTPUTS: &'static [OutputSlot] = &[
        OutputSlot {
            name: "log",
            doc: "one row per optimizer step: lr, loss terms, gradient norms, samples/s, validation terms",
            columns: Columns::Open(LOG_TABLE, LOG_MORE),
        },
    ];
    type Params = TrainParams;
    fn new(p: TrainParams) -> Result<Self, ParamError> {
        let bad = |k: &str, m: String| {
            Err(ParamError {
                path: vec![k.into()],
                msg: m,
            })
        };
        let Some(model) = Pi3Config::preset(&p.model).filter(|_| p.model != "pi3") else {
            return bad(
                "model",
                format!(
                    "`{}`: expected `tiny`, `ott3r_small` or `ott3r_base`",
                    p.model
                ),
            );
        };
        for (k, v) in [
            ("steps", p.steps),
            ("batch_size", p.batch_size),
            ("accumulation", p.accumulation),
            ("views", p.views),
            ("checkpoint_every", p.checkpoint_every),
            ("val_every", p.val_every),
        ] {
            if v == 0 {
                return bad(k, "must be at least 1".into());
            }
        }
        if let Some(m) = p
            .select_by
            .iter()
            .find(|m| super::select::HIGHER_IS_BETTER.contains(&m.as_str()))
        {
            return bad(
                "select_by",
                format!("`{m}` is higher-is-better; the selection minimises (use `abs_rel`, `rot_err_median`, `trans_err_median` or a loss term)"),
            );
        }
        if p.select_split.as_deref() == Some(p.split.as_str()) {
            return bad(
                "select_split",
                "must not be the training split (the selection would reward memorising)".into(),
            );
        }
        if !(0.0..=1.0).contains(&p.flip_augment) {
            return bad("flip_augment", "must be a probability in [0, 1]".into());
        }
        if p.select_samples == Some(0) {
            return bad("select_samples", "must be at least 1".into());
        }
        if p.val_views.is_some_and(|v| v < 2) {
            return bad(
                "val_views",
                "must be at least 2 (the camera loss compares view pairs)".into(),
            );
        }
        if p.views < 2 {
            return bad(
                "views",
                "must be at least 2 (the camera loss compares view pairs)".into(),
            );
        }
        if !(p.lr > 0.0 && p.lr.is_finite()) {
            return bad("lr", "must be a positive number".into());
        }
        if !(p.min_lr >= 0.0 && p.min_lr <= p.lr) {
            return bad("min_lr", "must be in [0, lr]".into());
        }
        if !(p.grad_clip > 0.0) {
            return bad("grad_clip", "must be positive".into());
        }
        for (k, w) in [
            ("normal_weight", p.normal_weight),
            ("camera_weight", p.camera_weight),
            ("conf_weight", p.conf_weight),
            ("translation_weight", p.translation_weight),
        ] {
            if !(w >= 0.0 && w.is_finite()) {
                return bad(k, format!("must be a finite number >= 0, got {w}"));
            }
        }
        if p.warmup_steps > p.steps {
            return bad(
                "warmup_steps",
                format!("{} is more than `steps` ({})", p.warmup_steps, p.steps),
            );
        }
        if p.devices.is_empty() {
            return bad("devices", "needs at least one device (e.g. `[cpu]`)".into());
        }
        for (i, d) in p.devices.iter().enumerate() {
            if let Err(m) = crate::placement::check_device_name(d) {
                return Err(ParamError {
                    path: vec!["devices".into(), i.to_string()],
                    msg: m.to_string(),
                });
            }
        }
        Ok(Train {
            p,
            model,
            images: Mutex::new(HashMap::new()),
        })
    }
}

impl Train {
    fn config(&self) -> TrainConfig {
        TrainConfig {
            lr: self.p.lr,
            min_lr: self.p.min_lr,
            warmup_steps: self.p.warmup_steps,
            total_steps: self.p.steps,
            weight_decay: self.p.weight_decay,
            betas: (0.9, 0.95),
            eps: 1e-8,
            grad_clip: self.p.grad_clip,
            accumulation: self.p.accumulation,
            loss: LossWeights {
                normal: self.p.normal_weight,
                camera: self.p.camera_weight,
                confidence: self.p.conf_weight,
                confidence_mode: match self.p.conf_mode {
                    ConfMode::Hybrid => ConfidenceMode::Hybrid,
                    ConfMode::L1 => ConfidenceMode::L1,
                    ConfMode::Bce => ConfidenceMode::Bce,
                },
                camera_terms: CameraLossOptions {
                    translation_weight: self.p.translation_weight,
                    translation_norm: match self.p.translation_norm {
                        TransNorm::Points => TranslationNorm::Points,
                        TransNorm::Baseline => TranslationNorm::Baseline,
                    },
                },
            },
        }
    }

    /// The image at the cache's map size, [3, H, W] in [0, 1].
    fn image(&self, path: &str, w: usize, h: usize) -> StageResult<Arc<Vec<f32>>> {
        let poisoned = |_| StageError::new("image cache poisoned");
        let key = format!("{path}@{w}x{h}");
        if let Some(v) = self.images.lock().map_err(poisoned)?.get(&key) {
            return Ok(v.clone());
        }
        let img = decode_rgb(path)?;
        let px = if (img.width as usize, img.height as usize) == (w, h) {
            img.data
        } else {
            resize_lanczos_u8(&img.data, img.width, img.height, 3, w as u32, h as u32)
        };
        let v = Arc::new(to_chw_f32(&px, w as u32, h as u32));
        self.images.lock().map_err(poisoned)?.insert(key, v.clone());
        Ok(v)
    }

    /// A micro-batch from samples with the given view choices.
    fn batch(&self, samples: &[(CachedSample, Vec<usize>)]) -> StageResult<Batch> {
        let (w, h) = (
            samples[0].0.views[0].maps.width,
            samples[0].0.views[0].maps.height,
        );
        let n = samples[0].1.len();
        let mut b = Batch {
            b: samples.len(),
            n,
            h,
            w,
            imgs: Vec::new(),
            local_points: Vec::new(),
            conf: Vec::new(),
            mask: Vec::new(),
            poses: Vec::new(),
        };
        for (s, views) in samples {
            for &k in views {
                let v = &s.views[k];
                if (v.maps.width, v.maps.height) != (w, h) {
                    return Err(StageError::new(format!("sample `{}` view {k} is {}x{}, the batch is {w}x{h} (batch_size > 1 needs one size)", s.sample_id, v.maps.width, v.maps.height)));
                }
                b.imgs.extend_from_slice(&self.image(&v.meta.image, w, h)?);
                b.local_points.extend(v.maps.local_points.iter().flatten());
                b.conf.extend_from_slice(&v.maps.conf);
                b.mask.extend_from_slice(&v.maps.mask);
                b.poses
                    .extend(v.meta.pose.to_row().iter().map(|&x| x as f32));
                b.poses.extend_from_slice(&[0.0, 0.0, 0.0, 1.0]);
            }
        }
        Ok(b)
    }
}

/// Checkpoint folders of one configuration to try, newest first: the one `LATEST` names, then
/// every `step-N` by step. Folders of interrupted writes (`step-N.tmp`) are removed; a
/// `step-N.old` is left for the checkpoint loader (the only copy between its two renames).
fn checkpoint_candidates(root: &std::path::Path, stage: &str) -> Vec<String> {
    let mut steps: Vec<(u64, String)> = Vec::new();
    for e in std::fs::read_dir(root).into_iter().flatten().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.ends_with(".tmp") && e.path().is_dir() {
            match std::fs::remove_dir_all(e.path()) {
                Ok(()) => tracing::info!(
                    "train `{stage}`: removed `{}`, left by an interrupted checkpoint write",
                    e.path().display()
                ),
                Err(err) => tracing::warn!(
                    "train `{stage}`: cannot remove `{}`: {err}",
                    e.path().display()
                ),
            }
            continue;
        }
        if let Some(n) = name
            .strip_prefix("step-")
            .and_then(|n| n.parse::<u64>().ok())
        {
            steps.push((n, name));
        }
    }
    steps.sort();
    let mut out: Vec<String> = std::fs::read_to_string(root.join("LATEST"))
        .ok()
        .map(|s| s.trim().to_string())
        .into_iter()
        .collect();
    for (_, name) in steps.into_iter().rev() {
        if !out.contains(&name) {
            out.push(name);
        }
    }
    out
}

/// `views` distinct view indices of a sample with `total` views, in random order.
fn pick_views(rng: &mut Rng, total: usize, views: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..total).collect();
    for i in (1..idx.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        idx.swap(i, j);
    }
    idx.truncate(views);
    idx
}

impl Stage for Train {
    fn external_files(&self) -> Vec<pipeline::stage::ExternalFile> {
        self.p
            .encoder_init
            .iter()
            .map(|p| pipeline::stage::ExternalFile {
                label: "encoder_init".into(),
                path: p.clone(),
                optional: false,
            })
            .collect()
    }
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }
    fn plan(&self, _ctx: &StageContext) -> StageResult<usize> {
        Ok(1)
    }
    fn resume_note(
        &self,
        store: &pipeline::store::Store,
        stage: &str,
        fingerprint: &str,
    ) -> Option<String> {
        let root = store.local_path(&format!(
            "{stage}/_work/checkpoints/{}",
            &fingerprint[..16.min(fingerprint.len())]
        ))?;
        let latest = std::fs::read_to_string(root.join("LATEST")).ok()?;
        let step: u64 = latest.trim().strip_prefix("step-")?.parse().ok()?;
        Some(format!(
            "resumes at step {step} of {} (checkpoint `{}`)",
            self.p.steps,
            root.join(latest.trim()).display()
        ))
    }
    /// The images it decodes are named by the cache: their content is an input too.
    fn part_inputs(
        &self,
        ctx: &StageContext,
        _n: usize,
    ) -> StageResult<Option<Vec<pipeline::stage::PartInput>>> {
        let images = crate::filedeps::image_column(ctx, "cache", "image")?;
        crate::filedeps::one_part(ctx, &["cache"], "image", images.iter().map(String::as_str))
    }
    fn run_part(&self, ctx: &StageContext, _part: usize, _n: usize) -> StageResult<PartOutput> {
        let cache = CacheReader::from_dataset(ctx.dataset("cache")?)?;
        let (train_ids, val_ids, sel_ids) = self.select_samples(&cache)?;
        self.check_sizes(&cache, &train_ids)?;
        let cfg = self.config();
        let seed = ctx.seed.unwrap_or(0);
        let local_root = checkpoint_root(ctx)?;
        let (latest, trainer) = match self.resume(ctx, &cfg, &local_root) {
            Some((name, t)) => (Some(name), t),
            None => (None, self.fresh_trainer(ctx, &cfg, seed)?),
        };
        let mut trainer = self.place(ctx, trainer)?;
        let mut log = resumed_log(&local_root, latest.as_deref())?;
        let val = self.val_samples(&cache, &val_ids)?;
        let sel = self.val_samples(&cache, &sel_ids)?;
        let run = Run {
            ctx,
            cache: &cache,
            train_ids: &train_ids,
            val: &val,
            sel: &sel,
            local_root: &local_root,
            seed,
        };
        self.train_loop(&run, &mut trainer, &mut log)?;
        self.output(&run, &trainer, &log, &cfg)
    }
}

/// What every step of one run reads.
struct Run<'a> {
    ctx: &'a StageContext<'a>,
    cache: &'a CacheReader,
    train_ids: &'a [String],
    /// Validation samples with their fixed views.
    val: &'a [(CachedSample, Vec<usize>)],
    /// Selection samples (`select_split`) with their fixed views; empty without selection.
    sel: &'a [(CachedSample, Vec<usize>)],
    local_root: &'a std::path::Path,
    seed: u64,
}

impl Train {
    /// The training sample ids (`split` and `where`), the validation ones (the first
    /// `val_samples` of `val_split`) and the selection ones (`select_split`).
    #[allow(clippy::type_complexity)]
    fn select_samples(
        &self,
        cache: &CacheReader,
    ) -> StageResult<(Vec<String>, Vec<String>, Vec<String>)> {
        let err = StageError::new;
        let mut pred = format!("split = '{}'", self.p.split.replace('\'', "''"));
        if let Some(w) = &self.p.where_ {
            pred = format!("({pred}) AND ({w})");
        }
        let train_ids = cache.select(&pred)?;
        if train_ids.is_empty() {
            return Err(err(format!(
                "no training samples in the cache match `{pred}`"
            )));
        }
        let val_ids: Vec<String> = cache
            .select(&format!(
                "split = '{}'",
                self.p.val_split.replace('\'', "''")
            ))?
            .into_iter()
            .take(self.p.val_samples)
            .collect();
        let sel_ids = match &self.p.select_split {
            None => Vec::new(),
            Some(split) => {
                let ids: Vec<String> = cache
                    .select(&format!("split = '{}'", split.replace('\'', "''")))?
                    .into_iter()
                    .take(self.p.select_samples.unwrap_or(self.p.val_samples))
                    .collect();
                if ids.is_empty() {
                    return Err(err(format!(
                        "`select_split: {split}`: the cache has no samples of that split (`sample`'s `holdout_tail` makes one)"
                    )));
                }
                ids
            }
        };
        Ok((train_ids, val_ids, sel_ids))
    }

    /// Enough views in every training sample, and maps the student can tile.
    fn check_sizes(&self, cache: &CacheReader, train_ids: &[String]) -> StageResult<()> {
        let err = StageError::new;
        let min_views = train_ids
            .iter()
            .filter_map(|id| cache.entry(id))
            .map(|e| e.views as usize)
            .min()
            .unwrap_or(0);
        if self.p.views > min_views {
            return Err(StageError::new(format!(
                "`views: {}` but the smallest training sample has {min_views} views",
                self.p.views
            )));
        }
        // A cache at a size the student cannot tile (a ground-truth teacher at the depth maps'
        // own 640x480) fails here with the way out, not at the first step.
        if let Some(first) = train_ids.first() {
            let s = cache.read_sample(first)?;
            let (w, h) = (s.views[0].maps.width, s.views[0].maps.height);
            let p = self.model.patch_size;
            if w % p != 0 || h % p != 0 {
                return Err(err(format!(
                    "the cache's maps are {w}x{h} (sample `{first}`), not a multiple of the student's {p}-pixel patch: give the teacher a `resolution` (e.g. `resolution: 224x168`; `ground_truth` resamples its depth to it)"
                )));
            }
        }
        Ok(())
    }

    /// Resume from the newest checkpoint of this exact configuration that loads: a
    /// truncated or corrupt one (a full disk, a bad sector) is skipped with a warning, and
    /// leftovers of failed writes are removed. Returns its folder name and the trainer.
    fn resume(
        &self,
        ctx: &StageContext,
        cfg: &TrainConfig,
        local_root: &std::path::Path,
    ) -> Option<(String, Trainer)> {
        for name in checkpoint_candidates(local_root, ctx.stage) {
            let dir = local_root.join(&name);
            let loaded = Trainer::load_checkpoint(&self.model, cfg.clone(), &dir)
                .map_err(|e| e.to_string())
                .and_then(|t| {
                    std::fs::read(dir.join("log.json"))
                        .map_err(|e| format!("no log: {e}"))
                        .map(|_| t)
                });
            match loaded {
                Ok(t) => {
                    tracing::info!(
                        "train `{}`: resuming at step {} from `{}`",
                        ctx.stage,
                        t.steps_done(),
                        dir.display()
                    );
                    return Some((name, t));
                }
                Err(e) => tracing::warn!(
                    "train `{}`: checkpoint `{}` is unusable ({e}); trying the one before it",
                    ctx.stage,
                    dir.display()
                ),
            }
        }
        None
    }

    /// A trainer at step 0: fresh weights, or the encoder's from `encoder_init`.
    fn fresh_trainer(
        &self,
        ctx: &StageContext,
        cfg: &TrainConfig,
        seed: u64,
    ) -> StageResult<Trainer> {
        let err = StageError::new;
        Ok(match &self.p.encoder_init {
            None => Trainer::new(&self.model, cfg.clone(), derive_seed(seed, "train-init", 0)),
            Some(f) => {
                let path = ctx.resolve(f);
                let (t, init) = Trainer::with_encoder_init(
                    &self.model,
                    cfg.clone(),
                    derive_seed(seed, "train-init", 0),
                    &path,
                    &self.p.encoder_prefix,
                )
                .map_err(|e| err(format!("encoder_init `{}`: {e}", path.display())))?;
                tracing::info!(
                    "train `{}`: encoder initialised from `{}` ({} tensors; unused: {:?})",
                    ctx.stage,
                    path.display(),
                    init.loaded,
                    init.ignored
                );
                t
            }
        })
    }

    /// Placement: not part of a checkpoint, so a run may resume on other devices.
    fn place(&self, ctx: &StageContext, trainer: Trainer) -> StageResult<Trainer> {
        let err = StageError::new;
        if is_cpu_only(&self.p.devices) && self.p.precision.is_f32() {
            return Ok(trainer);
        }
        let devices = self
            .p
            .devices
            .iter()
            .map(|d| crate::placement::open(d, self.p.precision).context("devices"))
            .collect::<Result<Vec<_>, _>>()?;
        let trainer = trainer
            .place(&Placement {
                devices,
                dtype: self.p.precision.dtype(),
            })
            .map_err(|e| err(e.to_string()))?;
        tracing::info!(
            "train `{}`: {} replica(s) on {:?}, {:?}",
            ctx.stage,
            self.p.devices.len(),
            self.p.devices,
            self.p.precision
        );
        Ok(trainer)
    }

    /// Validation samples: fixed views 0..views.
    fn val_samples(
        &self,
        cache: &CacheReader,
        val_ids: &[String],
    ) -> StageResult<Vec<(CachedSample, Vec<usize>)>> {
        val_ids
            .iter()
            .map(|id| {
                cache.read_sample(id).map(|s| {
                    let k = self.p.val_views.unwrap_or(self.p.views).min(s.views.len());
                    (s, (0..k).collect())
                })
            })
            .collect::<Result<_, _>>()
            .map_err(StageError::from)
    }

    /// Steps until `steps`, each with its log row, probe and validation where due, and a
    /// checkpoint every `checkpoint_every`.
    fn train_loop(
        &self,
        run: &Run,
        trainer: &mut Trainer,
        log: &mut Vec<LogRow>,
    ) -> StageResult<()> {
        let bar = run.ctx.bar(self.p.steps as u64, "steps");
        bar.set_position(trainer.steps_done() as u64);
        let per_step = self.p.batch_size * self.p.accumulation * self.p.devices.len();
        while trainer.steps_done() < self.p.steps {
            let (mut row, micro) = self.train_step(run, trainer, per_step)?;
            let done = trainer.steps_done();
            if done.is_multiple_of(self.p.val_every) || done == self.p.steps {
                row.probe = Some(gradient_probe(trainer, &micro[0], done)?);
            }
            if !run.val.is_empty()
                && (done.is_multiple_of(self.p.val_every) || done == self.p.steps)
            {
                row.val = Some(self.validate(trainer, run.val, done)?);
            }
            if !run.sel.is_empty()
                && (done.is_multiple_of(self.p.val_every) || done == self.p.steps)
            {
                row.sel = Some(self.validate(trainer, run.sel, done)?);
                self.keep_if_best(run, trainer, log, &row, done)?;
            }
            bar.set_message(format!(
                "loss {:.4}",
                row.terms
                    .iter()
                    .find(|(k, _)| k == "total")
                    .map_or(f64::NAN, |t| t.1)
            ));
            bar.inc(1);
            log.push(row);
            if done.is_multiple_of(self.p.checkpoint_every) && done < self.p.steps {
                save_checkpoint(trainer, log, run.local_root, done)?;
            }
            // SIGTERM (a scheduler ending the job): checkpoint this step and stop, so the
            // requeued run resumes here instead of at the last `checkpoint_every`.
            if pipeline::signals::stop_requested() && done < self.p.steps {
                if !done.is_multiple_of(self.p.checkpoint_every) {
                    save_checkpoint(trainer, log, run.local_root, done)?;
                }
                return Err(StageError::new(format!(
                    "stopped by SIGTERM after step {done} of {}; checkpoint written, a rerun resumes from it",
                    self.p.steps
                )));
            }
        }
        bar.finish_and_clear();
        Ok(())
    }

    /// One optimizer step on samples drawn from (seed, step) only; its log row without probe
    /// or validation, and its micro-batches.
    fn train_step(
        &self,
        run: &Run,
        trainer: &mut Trainer,
        per_step: usize,
    ) -> StageResult<(LogRow, Vec<Batch>)> {
        let err = StageError::new;
        let (cache, train_ids) = (run.cache, run.train_ids);
        let step = trainer.steps_done();
        let t0 = std::time::Instant::now();
        let mut rng = Rng::new(derive_seed(run.seed, "train-step", step as u64));
        let picks: Vec<(String, Vec<usize>)> = (0..per_step)
            .map(|_| {
                let id = &train_ids[(rng.next_u64() % train_ids.len() as u64) as usize];
                let total = cache.entry(id).map_or(0, |e| e.views as usize);
                (id.clone(), pick_views(&mut rng, total, self.p.views))
            })
            .collect();
        let samples: Vec<(CachedSample, Vec<usize>)> = picks
            .par_iter()
            .map(|(id, v)| cache.read_sample(id).map(|s| (s, v.clone())))
            .collect::<Result<_, _>>()?;
        let mut micro: Vec<Batch> = samples
            .chunks(self.p.batch_size)
            .map(|c| self.batch(c))
            .collect::<StageResult<_>>()?;
        if self.p.flip_augment > 0.0 {
            // Its own stream, so the sample and view choices are those of a run without it.
            let mut flips = Rng::new(derive_seed(run.seed, "train-flip", step as u64));
            for b in &mut micro {
                for s in 0..b.b {
                    if flips.f64() < self.p.flip_augment {
                        super::augment::mirror_sample(b, s);
                    }
                }
            }
        }
        let stats = trainer
            .step(&micro)
            .map_err(|e| err(format!("step {step}: {e}")))?;
        let secs = t0.elapsed().as_secs_f64();
        let row = LogRow {
            step: stats.step as u64,
            lr: stats.lr,
            grad_norm: stats.grad_norm,
            samples_per_s: per_step as f64 / secs,
            terms: stats
                .terms
                .iter()
                .map(|(k, v)| (k.to_string(), *v))
                .collect(),
            val: None,
            sel: None,
            groups: stats
                .group_norms
                .iter()
                .map(|(k, v)| (k.to_string(), *v))
                .collect(),
            probe: None,
        };
        Ok((row, micro))
    }

    /// `select_by`, or `total` when not given.
    fn select_by(&self) -> Vec<String> {
        if self.p.select_by.is_empty() {
            vec!["total".into()]
        } else {
            self.p.select_by.clone()
        }
    }

    /// Each selection validation's score in `log` (then `row`'s): step and score.
    fn selection_scores(&self, rows: &[&LogRow]) -> StageResult<Vec<(u64, f64)>> {
        let by = self.select_by();
        let mut sel = rows
            .iter()
            .filter_map(|r| r.sel.as_ref().map(|s| (r.step, s)));
        let Some((_, first)) = sel.clone().next() else {
            return Ok(Vec::new());
        };
        sel.try_fold(Vec::new(), |mut out, (step, s)| {
            out.push((
                step,
                super::select::score(s, first, &by).map_err(StageError::from_source)?,
            ));
            Ok(out)
        })
    }

    /// Keeps this step's weights as the best when its selection score is the lowest so far.
    fn keep_if_best(
        &self,
        run: &Run,
        trainer: &Trainer,
        log: &[LogRow],
        row: &LogRow,
        done: usize,
    ) -> StageResult<()> {
        let rows: Vec<&LogRow> = log.iter().chain(std::iter::once(row)).collect();
        let scores = self.selection_scores(&rows)?;
        let only: Vec<f64> = scores.iter().map(|s| s.1).collect();
        if super::select::best_index(&only) != Some(only.len() - 1) {
            return Ok(());
        }
        let tmp = run.local_root.join("best.safetensors.tmp");
        std::fs::create_dir_all(run.local_root)
            .map_err(|e| StageError::new(format!("`{}`: {e}", run.local_root.display())))?;
        trainer
            .save_weights(&tmp)
            .map_err(|e| StageError::new(format!("best weights at step {done}: {e}")))?;
        // The log's step (0-based), not `done`: the selection is read back from the log.
        super::select::keep_best(run.local_root, &tmp, row.step as usize)
            .map_err(StageError::from_source)
    }

    /// The mean loss terms over the validation samples, then their held-out scores.
    fn validate(
        &self,
        trainer: &Trainer,
        val: &[(CachedSample, Vec<usize>)],
        done: usize,
    ) -> StageResult<Vec<(String, f64)>> {
        let err = StageError::new;
        let mut acc: Vec<(String, f64)> = Vec::new();
        let (mut outs, mut batches) = (Vec::new(), Vec::new());
        for s in val {
            let b = self.batch(std::slice::from_ref(s))?;
            let (terms, out) = trainer
                .evaluate(&b)
                .map_err(|e| err(format!("validation at step {done}: {e}")))?;
            for (k, v) in terms {
                match acc.iter_mut().find(|(n, _)| n == k) {
                    Some(slot) => slot.1 += v / val.len() as f64,
                    None => acc.push((k.to_string(), v / val.len() as f64)),
                }
            }
            outs.push(out);
            batches.push(b);
        }
        acc.extend(
            super::heldout::heldout_scores(&outs, &batches)
                .with_context(|| format!("validation at step {done}"))?,
        );
        Ok(acc)
    }

    /// The student's weights and config, the log, and the summary.
    fn output(
        &self,
        run: &Run,
        trainer: &Trainer,
        log: &[LogRow],
        cfg: &TrainConfig,
    ) -> StageResult<PartOutput> {
        let err = StageError::new;
        let (train_samples, val_samples) = (run.train_ids.len(), run.val.len());
        let scores = self.selection_scores(&log.iter().collect::<Vec<_>>())?;
        let only: Vec<f64> = scores.iter().map(|s| s.1).collect();
        let selected = super::select::best_index(&only).map(|i| scores[i]);
        let bytes = match selected {
            Some((step, _)) => super::select::best_weights(run.local_root, step as usize)
                .with_context(|| format!("train `{}`", run.ctx.stage))?,
            None => {
                let weights = std::env::temp_dir()
                    .join(format!("ott3r-student-{}.safetensors", std::process::id()));
                trainer
                    .save_weights(&weights)
                    .map_err(|e| err(e.to_string()))?;
                let bytes = std::fs::read(&weights).map_err(|e| err(e.to_string()))?;
                let _ = std::fs::remove_file(&weights);
                bytes
            }
        };
        if let Some((step, score)) = selected {
            tracing::info!(
                "train `{}`: output the weights of step {step} (selection score {score:.4} on {} `{}` samples; last step {})",
                run.ctx.stage,
                run.sel.len(),
                self.p.select_split.as_deref().unwrap_or(""),
                self.p.steps
            );
        }
        // The issue's convergence check: the mean loss of the last 100 steps against that of
        // the first 100 (single steps are noisy: the camera term jumps with the sampled views).
        let window = 100.min(log.len()).max(1);
        let mean_total = |rows: &[LogRow]| {
            rows.iter().filter_map(|r| r.total()).sum::<f64>() / rows.len().max(1) as f64
        };
        let first = mean_total(&log[..window.min(log.len())]);
        let last_mean = mean_total(&log[log.len().saturating_sub(window)..]);
        let last = log.last().and_then(|r| r.total()).unwrap_or(f64::NAN);
        let mut out = PartOutput::default();
        out.summary = json!({
            "model": self.p.model, "steps": self.p.steps, "train_samples": train_samples, "val_samples": val_samples,
            "first_mean_loss": first, "last_mean_loss": last_mean, "last_to_first": last_mean / first, "last_loss": last, "lr_end": lr_at(cfg, self.p.steps.saturating_sub(1)),
            "selected_step": selected.map(|s| s.0), "selection_score": selected.map(|s| s.1), "select_samples": run.sel.len(),
        });
        out.artifacts
            .push(("student.safetensors".into(), bytes::Bytes::from(bytes)));
        out.artifacts.push((
            "student.json".into(),
            bytes::Bytes::from(
                serde_json::to_vec_pretty(&self.model).map_err(|e| err(e.to_string()))?,
            ),
        ));
        out.tables.insert("log".into(), log_table(log)?);
        Ok(out)
    }
}

/// This configuration's checkpoint folder (a temp folder for a store with no local path),
/// emptied first under `--force`.
fn checkpoint_root(ctx: &StageContext) -> StageResult<PathBuf> {
    let err = StageError::new;
    let ckpt_root = format!(
        "{}/_work/checkpoints/{}",
        ctx.stage,
        &ctx.fingerprint[..16.min(ctx.fingerprint.len())]
    );
    let local_root: PathBuf = ctx.store.local_path(&ckpt_root).unwrap_or_else(|| {
        std::env::temp_dir()
            .join("ott3r-checkpoints")
            .join(&ckpt_root)
    });
    // `--force` means recompute: the checkpoints of this configuration may come from an
    // older binary (the fingerprint covers the recipe and inputs, not the code).
    if ctx.force && local_root.exists() {
        std::fs::remove_dir_all(&local_root).map_err(|e| {
            err(format!(
                "--force: removing the checkpoints `{}`: {e}",
                local_root.display()
            ))
        })?;
        tracing::info!(
            "train `{}`: forced, starting from step 0 (checkpoints removed)",
            ctx.stage
        );
    }
    Ok(local_root)
}

/// The log up to the resumed checkpoint (empty when starting at step 0).
fn resumed_log(local_root: &std::path::Path, latest: Option<&str>) -> StageResult<Vec<LogRow>> {
    let err = StageError::new;
    Ok(match latest {
        Some(name) => serde_json::from_slice(
            &std::fs::read(local_root.join(name).join("log.json"))
                .map_err(|e| err(format!("checkpoint `{name}` has no log: {e}")))?,
        )
        .map_err(|e| err(e.to_string()))?,
        None => Vec::new(),
    })
}

/// Which term drives which part of the network, measured after this update.
fn gradient_probe(
    trainer: &Trainer,
    micro: &Batch,
    done: usize,
) -> StageResult<Vec<(String, f64)>> {
    let probe = trainer
        .term_gradient_norms(micro)
        .map_err(|e| StageError::new(format!("gradient probe at step {done}: {e}")))?;
    Ok(probe
        .into_iter()
        .map(|(t, g, n)| (format!("{t}_{g}"), n))
        .collect())
}

/// Weights, optimizer state and the log so far to `step-<done>`, then `LATEST` names it.
fn save_checkpoint(
    trainer: &Trainer,
    log: &[LogRow],
    local_root: &std::path::Path,
    done: usize,
) -> StageResult<()> {
    let err = StageError::new;
    let name = format!("step-{done:08}");
    let dir = local_root.join(&name);
    trainer
        .save_checkpoint(&dir)
        .map_err(|e| err(format!("checkpoint at step {done}: {e}")))?;
    std::fs::write(
        dir.join("log.json"),
        serde_json::to_vec(&log).map_err(|e| err(e.to_string()))?,
    )
    .map_err(|e| err(e.to_string()))?;
    // LATEST is replaced atomically, after the checkpoint is complete.
    let tmp = local_root.join("LATEST.tmp");
    std::fs::write(&tmp, &name)
        .and_then(|_| std::fs::rename(&tmp, local_root.join("LATEST")))
        .map_err(|e| err(e.to_string()))
}

/// One row of the training log. Kept with each checkpoint as JSON with every float as its
/// bit pattern (`f64::to_bits`), so a resumed run's log is bit-identical to an uninterrupted
/// one (decimal JSON floats do not always parse back to the same bits).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct LogRow {
    step: u64,
    #[serde(with = "f64_bits")]
    lr: f64,
    #[serde(with = "f64_bits")]
    grad_norm: f64,
    #[serde(with = "f64_bits")]
    samples_per_s: f64,
    #[serde(with = "terms_bits")]
    terms: Vec<(String, f64)>,
    #[serde(with = "opt_terms_bits")]
    val: Option<Vec<(String, f64)>>,
    /// Gradient norm per parameter group (`grad_norm_<group>` columns).
    #[serde(default, with = "terms_bits")]
    groups: Vec<(String, f64)>,
    /// At validation steps: each loss term's own gradient norm per group, on this step's
    /// first micro-batch (`gterm_<term>_<group>` columns).
    #[serde(default, with = "opt_terms_bits")]
    probe: Option<Vec<(String, f64)>>,
    /// At validation steps with `select_split`: the selection samples' terms and scores
    /// (`sel_<name>` columns).
    #[serde(default, with = "opt_terms_bits")]
    sel: Option<Vec<(String, f64)>>,
}

mod f64_bits {
    use serde::{Deserialize, Deserializer, Serializer};
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u64(v.to_bits())
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        u64::deserialize(d).map(f64::from_bits)
    }
}

mod terms_bits {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};
    pub fn serialize<S: Serializer>(v: &[(String, f64)], s: S) -> Result<S::Ok, S::Error> {
        v.iter()
            .map(|(k, x)| (k.clone(), x.to_bits()))
            .collect::<Vec<_>>()
            .serialize(s)
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<(String, f64)>, D::Error> {
        Ok(Vec::<(String, u64)>::deserialize(d)?
            .into_iter()
            .map(|(k, b)| (k, f64::from_bits(b)))
            .collect())
    }
}

mod opt_terms_bits {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};
    pub fn serialize<S: Serializer>(
        v: &Option<Vec<(String, f64)>>,
        s: S,
    ) -> Result<S::Ok, S::Error> {
        v.as_ref()
            .map(|v| {
                v.iter()
                    .map(|(k, x)| (k.clone(), x.to_bits()))
                    .collect::<Vec<_>>()
            })
            .serialize(s)
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(
        d: D,
    ) -> Result<Option<Vec<(String, f64)>>, D::Error> {
        Ok(Option::<Vec<(String, u64)>>::deserialize(d)?
            .map(|v| v.into_iter().map(|(k, b)| (k, f64::from_bits(b))).collect()))
    }
}

impl LogRow {
    fn total(&self) -> Option<f64> {
        self.terms.iter().find(|(k, _)| k == "total").map(|t| t.1)
    }
}

/// The columns every training log has, in their order in it: the step's own four, then (after
/// the columns [`LOG_MORE`] describes) one gradient norm per parameter group.
fn log_schema() -> SchemaRef {
    let mut fields = vec![
        Field::new("step", DataType::UInt64, false),
        Field::new("lr", DataType::Float64, false),
        Field::new("grad_norm", DataType::Float64, false),
        Field::new("samples_per_s", DataType::Float64, false),
    ];
    fields.extend(
        ott3r_nn::train::PARAM_GROUPS
            .iter()
            .map(|g| Field::new(format!("grad_norm_{g}"), DataType::Float64, true)),
    );
    Arc::new(Schema::new(fields))
}

const LOG_TABLE: TableDoc = TableDoc {
    schema: log_schema,
    columns: &[&[
        (&["step"], "the optimizer step (0-based: steps done before it)"),
        (&["lr"], "its learning rate (linear warmup, then cosine to `min_lr`)"),
        (&["grad_norm"], "global L2 norm of the step's averaged gradient, before clipping"),
        (&["samples_per_s"], "training samples per second over the step"),
        (
            &[
                "grad_norm_encoder",
                "grad_norm_decoder",
                "grad_norm_point",
                "grad_norm_conf",
                "grad_norm_camera",
            ],
            "the same norm over one parameter group: the encoder (with its projection), the shared decoder, each head",
        ),
    ]],
    notes: None,
};

/// The log's columns that depend on the params and the model's loss terms.
const LOG_MORE: &str = "all Float64 and nullable; after `samples_per_s`, one column per loss term of the step (`total`, `local_pts_loss`, `normal_loss`, `camera_loss`, `conf_loss`, ...), then at validation steps (every `val_every`) `val_<name>` for each loss term and held-out score on `val_split` (`val_abs_rel`, `val_delta1`, `val_rra5`, `val_rra15`, `val_rta15`, `val_auc30`, `val_rot_err_median`, `val_trans_err_median` and the one-pose baseline's `val_rra5_identity`, `val_rra15_identity`, `val_rot_err_median_identity`), and with `select_split` `sel_<name>` for the same on that split; after the `grad_norm_<group>` columns, at validation steps, `gterm_<term>_<group>`: each weighted loss term's own gradient norm per group; null where a row has no value";

fn log_table(rows: &[LogRow]) -> StageResult<Table> {
    let names: Vec<String> = rows
        .first()
        .map(|r| r.terms.iter().map(|(k, _)| k.clone()).collect())
        .unwrap_or_default();
    let mut fields = vec![
        Field::new("step", DataType::UInt64, false),
        Field::new("lr", DataType::Float64, false),
        Field::new("grad_norm", DataType::Float64, false),
        Field::new("samples_per_s", DataType::Float64, false),
    ];
    let mut cols: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.step))),
        Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.lr))),
        Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| r.grad_norm),
        )),
        Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| r.samples_per_s),
        )),
    ];
    for (j, n) in names.iter().enumerate() {
        fields.push(Field::new(n, DataType::Float64, true));
        cols.push(Arc::new(Float64Array::from_iter(
            rows.iter().map(|r| r.terms.get(j).map(|t| t.1)),
        )));
    }
    // Validation: the loss terms, then the held-out scores (`heldout`), in first-seen order.
    let mut val_names = names.clone();
    let mut sel_names: Vec<String> = Vec::new();
    let mut probe_names: Vec<String> = Vec::new();
    for r in rows {
        for (k, _) in r.val.iter().flatten() {
            if !val_names.contains(k) {
                val_names.push(k.clone());
            }
        }
        for (k, _) in r.sel.iter().flatten() {
            if !sel_names.contains(k) {
                sel_names.push(k.clone());
            }
        }
        for (k, _) in r.probe.iter().flatten() {
            if !probe_names.contains(k) {
                probe_names.push(k.clone());
            }
        }
    }
    let find = |v: &Option<Vec<(String, f64)>>, n: &str| {
        v.as_ref()
            .and_then(|v| v.iter().find(|(k, _)| k == n).map(|t| t.1))
    };
    for n in &val_names {
        fields.push(Field::new(format!("val_{n}"), DataType::Float64, true));
        cols.push(Arc::new(Float64Array::from_iter(
            rows.iter().map(|r| find(&r.val, n)),
        )));
    }
    for n in &sel_names {
        fields.push(Field::new(format!("sel_{n}"), DataType::Float64, true));
        cols.push(Arc::new(Float64Array::from_iter(
            rows.iter().map(|r| find(&r.sel, n)),
        )));
    }
    for g in ott3r_nn::train::PARAM_GROUPS {
        fields.push(Field::new(
            format!("grad_norm_{g}"),
            DataType::Float64,
            true,
        ));
        cols.push(Arc::new(Float64Array::from_iter(
            rows.iter()
                .map(|r| r.groups.iter().find(|(k, _)| k == g).map(|t| t.1)),
        )));
    }
    for n in &probe_names {
        fields.push(Field::new(format!("gterm_{n}"), DataType::Float64, true));
        cols.push(Arc::new(Float64Array::from_iter(
            rows.iter().map(|r| find(&r.probe, n)),
        )));
    }
    let b = RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).context("train log")?;
    Ok(Table::from_batch(b))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(yaml: &str) -> TrainParams {
        serde_json::from_value(serde_json::Value::Object(
            yaml.split(';')
                .filter(|kv| !kv.trim().is_empty())
                .map(|kv| {
                    let (k, v) = kv.split_once('=').unwrap();
                    (
                        k.trim().to_string(),
                        serde_json::from_str(v.trim()).unwrap(),
                    )
                })
                .collect(),
        ))
        .unwrap()
    }

    fn rejects(p: &str, path: &[&str], msg: &str) {
        match Train::new(params(p)) {
            Ok(_) => panic!("`{p}` was accepted"),
            Err(e) => {
                assert_eq!(
                    e.path,
                    path.iter().map(|s| s.to_string()).collect::<Vec<_>>(),
                    "{p}: {}",
                    e.msg
                );
                assert!(e.msg.contains(msg), "{p}: {}", e.msg);
            }
        }
    }

    #[test]
    fn params_are_checked_up_front() {
        assert!(Train::new(params("")).is_ok());
        rejects(r#"model="pi3""#, &["model"], "expected `tiny`");
        rejects("batch_size=0", &["batch_size"], "at least 1");
        rejects("views=1", &["views"], "at least 2");
        rejects("lr=0", &["lr"], "positive");
        rejects("lr=1e-3; min_lr=1e-2", &["min_lr"], "[0, lr]");
        rejects(
            "steps=10; warmup_steps=20",
            &["warmup_steps"],
            "more than `steps`",
        );
        rejects("devices=[]", &["devices"], "at least one device");
        rejects(
            r#"devices=["cpu", "tpu"]"#,
            &["devices", "1"],
            "unknown device `tpu`",
        );
        // Precision is a closed set (serde rejects the rest when the recipe is read).
        assert!(
            serde_json::from_value::<TrainParams>(serde_json::json!({"precision": "fp8"})).is_err()
        );
        let p = params(r#"devices=["cpu", "cpu"]; precision="bf16""#);
        assert_eq!(p.precision.dtype(), ott3r_nn::train::DType::BF16);
        assert!(Train::new(p).is_ok());
    }

    #[test]
    fn default_placement_keeps_the_recorded_params() {
        // Recipes written before `devices` / `precision` existed keep their fingerprints: the
        // defaults are not serialised.
        let v = serde_json::to_value(params("")).unwrap();
        assert!(
            v.get("devices").is_none() && v.get("precision").is_none(),
            "{v}"
        );
        let v = serde_json::to_value(params(r#"precision="bf16""#)).unwrap();
        assert_eq!(v["precision"], "bf16");
    }

    /// The columns the log documents as fixed are in every log, with the documented type, and
    /// every other column is one of the kinds [`LOG_MORE`] names.
    #[test]
    fn the_log_has_its_documented_columns() {
        let terms = |names: &[&str]| Some(names.iter().map(|n| (n.to_string(), 0.5)).collect());
        let row = LogRow {
            step: 3,
            lr: 1e-4,
            grad_norm: 2.0,
            samples_per_s: 8.0,
            terms: terms(&["total", "camera_loss"]).unwrap(),
            val: terms(&["total", "abs_rel"]),
            groups: ott3r_nn::train::PARAM_GROUPS
                .iter()
                .map(|g| (g.to_string(), 1.0))
                .collect(),
            probe: terms(&["point_encoder"]),
            sel: terms(&["total"]),
        };
        for rows in [vec![], vec![row]] {
            let t = log_table(&rows).unwrap();
            for f in log_schema().fields() {
                let got = t.schema.field_with_name(f.name()).unwrap();
                assert_eq!(got, f.as_ref());
            }
            for f in t.schema.fields() {
                let n = f.name();
                let more = ["total", "camera_loss"].contains(&n.as_str())
                    || ["val_", "sel_", "gterm_"].iter().any(|p| n.starts_with(p));
                assert!(
                    log_schema().field_with_name(n).is_ok() || more,
                    "undocumented log column `{n}`"
                );
            }
        }
    }
}
