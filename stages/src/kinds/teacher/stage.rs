//! The `teacher` stage: dense per-view supervision for every sample of `sample`.
//!
//! Models:
//! - `pi3`: the pi3 network (`ott3r-nn`, burn) on the sample's images, with the user's
//!   released weights (`weights:`), at pi3's pixel budget or a fixed `resolution`.
//! - `ground_truth`: local points from the manifest's metric depth and intrinsics, poses from
//!   its camera-to-world column, confidence 1 where depth is valid. The demo's teacher, and
//!   the upper bound in evaluation (synthetic scenes, real datasets with sensor depth).
//!
//! Output `views` (columns in `crate::tables::views`, rendered in `docs/reference/`): parts of at most `samples_per_part`
//! samples of one scene each, so a killed run redoes at most one part, `--shard i/n` spreads
//! the work over machines, and a part whose samples, manifest rows and files are unchanged is
//! reused when scenes or datasets are added (each part declares what it reads).

use std::collections::HashMap;
use std::sync::{Arc, OnceLock};

use pipeline::stage::{
    Columns, Context as _, ExternalFile, InputSlot, OutputDecl, OutputSlot, ParamError, PartInput,
    PartOutput, Stage, StageContext, StageError, StageResult, TableDoc, TypedStage,
};
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::io::depth::read_depth;
use crate::models::refine::PoseRefine;
use crate::models::{checkpoint_json, load_student_network, Model};
use crate::placement::Precision;
use crate::tables::manifest_index::{ManifestIndex, RowsByImage};
use crate::tables::samples::{read_samples_where, SampleRow};
use crate::tables::views::{self, TeacherView};

/// Confidence logit written where the ground truth has depth (sigmoid = 1 in f32) and where it
/// has none (sigmoid ~ 1e-13). Finite, so every consumer can rely on finite teacher output.
pub const GT_LOGIT_VALID: f32 = 30.0;
pub const GT_LOGIT_INVALID: f32 = -30.0;

fn d_spp() -> usize {
    8
}

/// Params of `teacher`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TeacherParams {
    /// The model: `ground_truth`. Default `ground_truth`.
    #[serde(default)]
    pub model: Model,
    /// `fail` (default): a view whose image or depth map cannot be read fails the stage,
    /// naming the file. `skip`: its sample is left out and listed in the `rejected` output
    /// with the reason; the other samples are labelled.
    #[serde(default)]
    pub on_error: crate::tables::manifest::OnError,
    /// Samples per part (the unit of resume and sharding). Default 8.
    #[serde(default = "d_spp")]
    pub samples_per_part: usize,
    /// pi3: the model's `model.safetensors` (f32, f16 or bf16; the reference's key names).
    /// Required for `pi3`; its content is part of the fingerprint. Relative to the recipe.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<String>,
    /// pi3: a model config JSON (fields as in `tests/golden/pi3_tiny/config.json`; missing
    /// fields take the released values). Default: the released pi3.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config: Option<String>,
    /// pi3 and student: `budget` (pi3's 255,000-pixel rule, size from the first view),
    /// `budget:N`, or a fixed `WxH` in multiples of 14 (the OTT3R pipeline uses `518x224`).
    /// Default `budget`. ground_truth: the same choices; the depth maps and intrinsics are
    /// resampled onto the stretched image's pixels (edge-aware, `geometry::resample`), so a
    /// ground-truth cache lines up with a pi3 cache of the same samples. Default for
    /// ground_truth: the depth maps' own size (not trainable unless it is a multiple of 14).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resolution: Option<String>,
    /// pi3: samples per forward pass. Default 1.
    #[serde(default = "d_batch")]
    pub batch_size: usize,
    /// pi3 and student: the device the network runs on: `cpu` (burn's `flex` backend), or in
    /// a `--features wgpu` build `wgpu`, `wgpu:N`, `wgpu:integrated:N`, `wgpu:cpu`, in a
    /// `--features cuda` build `cuda`, `cuda:N` (see `ott3r_nn::device`). Default `cpu`.
    #[serde(default = "crate::placement::cpu")]
    pub device: String,
    /// pi3 and student: `f32`, `bf16` or `f16`, the dtype of the weights and activations on
    /// the device (outputs come back as f32). A device without arithmetic in that dtype is an
    /// error when the model loads. Default `f32` (on CPUs bf16 is slower than f32).
    #[serde(default)]
    pub precision: Precision,
    /// student without a `student` input: a `student.safetensors` file a `train` stage wrote
    /// (copied anywhere), with its `student.json` beside it or named by `config`. Relative to
    /// the recipe; its content is part of the fingerprint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint: Option<String>,
    /// student without a `student` input or `checkpoint`: the untrained preset (`tiny`, `ott3r_small`,
    /// `ott3r_base`), initialised from the recipe seed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<String>,
    /// pi3 and student: `none` (the camera head's poses, as the paper) or `photometric`: each
    /// sample's consecutive views aligned by direct photometric alignment of the predicted
    /// point maps (Gauss-Newton on SE(3), 3-level pyramid, Huber), from the head's relative
    /// motion and from none, the better fit kept; for views that overlap in order (a video,
    /// photos taken in order). A departure from the paper
    /// (docs/results/2026-12-24-7scenes-photometric-pose.md). Default `none`.
    #[serde(default, skip_serializing_if = "PoseRefine::is_none")]
    pub pose_refine: PoseRefine,
    /// Only the samples for which this SQL predicate over the samples table holds (e.g.
    /// `split = 'test'`: a student scored on the test split need not label the training
    /// samples). Default: every sample.
    #[serde(default, rename = "where", skip_serializing_if = "Option::is_none")]
    pub where_: Option<String>,
}

fn d_batch() -> usize {
    1
}

pub struct Teacher {
    p: TeacherParams,
    resolution: crate::io::preprocess::Resolution,
    /// The loaded network (pi3), once per process; a failure is kept too (shared: every part
    /// reports it, with its chain).
    pi3: OnceLock<Result<Arc<ott3r_nn::Pi3>, Arc<StageError>>>,
    /// The manifest by image path, read once per process (parts share it).
    by_image: OnceLock<Arc<ManifestIndex>>,
    /// The samples table, read once per process.
    samples: OnceLock<Arc<Vec<SampleRow>>>,
    /// The parts' samples ([`Teacher::group_samples`]), once per process: every `run_part`
    /// asks, and regrouping 33,000 samples for each of 32 parts cost 0.6 s.
    groups: OnceLock<Arc<Vec<(String, Vec<usize>)>>>,
}

impl TypedStage for Teacher {
    const KIND: &'static str = "teacher";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Dense labels per view of every sample: local points, confidence logits and camera-to-world poses, from pi3 (`model: pi3`, the user's weights) or from the manifest's depth, intrinsics and poses (`model: ground_truth`).";
    const INPUTS: &'static [InputSlot] = &[
        InputSlot {
            name: "samples",
            required: true,
            doc: "the samples table (`sample`)",
        },
        InputSlot {
            name: "manifest",
            required: false,
            doc: "the manifest the samples came from (required by `ground_truth`)",
        },
        InputSlot {
            name: "student",
            required: false,
            doc: "a `train` stage (model `student`): its `student.safetensors` and `student.json`",
        },
    ];
    const USES_SEED: bool = true;
    const OUTPUTS: &'static [OutputSlot] = &[
        OutputSlot {
            name: "views",
            doc: "one row per (sample, view): local points, confidence logits, pose",
            columns: Columns::Fixed(views::TABLE),
        },
        OutputSlot {
            name: "rejected",
            doc: "samples left out under `on_error: skip` (empty under `on_error: fail`)",
            columns: Columns::Fixed(REJECTED_TABLE),
        },
    ];
    type Params = TeacherParams;
    fn new(p: TeacherParams) -> Result<Self, ParamError> {
        let bad = |k: &str, m: String| {
            Err(ParamError {
                path: vec![k.into()],
                msg: m,
            })
        };
        if p.samples_per_part == 0 {
            return bad("samples_per_part", "must be at least 1".into());
        }
        if p.batch_size == 0 {
            return bad("batch_size", "must be at least 1".into());
        }
        let resolution = match &p.resolution {
            Some(r) => match crate::models::pi3::parse_resolution(r) {
                Ok(r) => r,
                Err(e) => return bad("resolution", e.to_string()),
            },
            None => crate::io::preprocess::Resolution::Budget {
                pixels: crate::io::preprocess::PI3_PIXEL_BUDGET,
            },
        };
        // Names only here; the adapter is opened when the model loads.
        if let Err(e) = crate::placement::check_device_name(&p.device) {
            return bad("device", e.to_string());
        }
        match p.model {
            Model::Pi3 => {
                if p.checkpoint.is_some() {
                    return bad(
                        "checkpoint",
                        "applies to `model: student`; pi3 takes `weights`".into(),
                    );
                }
                if p.weights.is_none() {
                    return bad("weights", "model `pi3` needs `weights:` (the released model.safetensors; nothing is downloaded)".into());
                }
                if p.preset.is_some() {
                    return bad(
                        "preset",
                        "applies to `model: student` (an untrained student preset)".into(),
                    );
                }
            }
            Model::Student => {
                if p.weights.is_some() {
                    return bad("weights", "model `student` takes its weights from the `student` input (a `train` stage) or `checkpoint`".into());
                }
                if p.config.is_some() && p.checkpoint.is_none() {
                    return bad(
                        "config",
                        "model `student`: `config` names the JSON of a `checkpoint`".into(),
                    );
                }
                if let Some(pr) = &p.preset {
                    if ott3r_nn::Pi3Config::preset(pr).is_none() || pr == "pi3" {
                        return bad(
                            "preset",
                            format!("`{pr}`: expected `tiny`, `ott3r_small` or `ott3r_base`"),
                        );
                    }
                }
            }
            Model::GroundTruth => {
                for (k, set) in [
                    ("weights", p.weights.is_some()),
                    ("config", p.config.is_some()),
                    ("checkpoint", p.checkpoint.is_some()),
                    ("preset", p.preset.is_some()),
                    ("pose_refine", !p.pose_refine.is_none()),
                ] {
                    if set {
                        return bad(k, "applies to `model: pi3` or `student` only".into());
                    }
                }
                for (k, set) in [
                    ("device", !crate::placement::is_cpu(&p.device)),
                    ("precision", !p.precision.is_f32()),
                ] {
                    if set {
                        return bad(k, "applies to the networks (`model: pi3` or `student`); ground truth runs no model".into());
                    }
                }
            }
        }
        Ok(Teacher {
            p,
            resolution,
            pi3: OnceLock::new(),
            by_image: OnceLock::new(),
            samples: OnceLock::new(),
            groups: OnceLock::new(),
        })
    }
}

impl Teacher {
    fn network(&self, ctx: &StageContext) -> StageResult<Arc<ott3r_nn::Pi3>> {
        if self.p.model == Model::Student {
            return self
                .pi3
                .get_or_init(|| self.load_student(ctx).map(Arc::new).map_err(Arc::new))
                .clone()
                .map_err(StageError::from_source);
        }
        let r = self.pi3.get_or_init(|| -> Result<_, Arc<StageError>> {
            let weights = ctx.resolve(self.p.weights.as_deref().unwrap_or_default());
            let config = self.p.config.as_deref().map(|c| ctx.resolve(c));
            let t = std::time::Instant::now();
            // `device`: the model loads there and runs there (`forward_host` follows the
            // parameters' device); outputs come back to host memory.
            let device = crate::placement::open(&self.p.device, self.p.precision)
                .with_context(|| format!("teacher `{}`", ctx.stage))
                .map_err(Arc::new)?;
            let m = crate::models::pi3::load(
                config.as_deref(),
                &weights,
                &device,
                self.p.precision.dtype(),
            )
            .map(Arc::new)
            .map_err(Arc::new)?;
            tracing::info!(
                "teacher `{}`: loaded pi3 ({} parameters) from `{}` on `{}` in {}, {:.1} s",
                ctx.stage,
                m.config.param_count(),
                weights.display(),
                self.p.device,
                self.p.precision.as_str(),
                t.elapsed().as_secs_f64()
            );
            Ok(m)
        });
        r.clone().map_err(StageError::from_source)
    }

    /// The trained student of the `student` input or `checkpoint`, or an untrained preset.
    fn load_student(&self, ctx: &StageContext) -> StageResult<ott3r_nn::Pi3> {
        let device = crate::placement::open(&self.p.device, self.p.precision)
            .with_context(|| format!("teacher `{}`", ctx.stage))?;
        load_student_network(
            ctx,
            self.p.checkpoint.as_deref(),
            self.p.config.as_deref(),
            self.p.preset.as_deref(),
            &device,
            self.p.precision,
        )
    }

    fn samples(&self, ctx: &StageContext) -> StageResult<Arc<Vec<SampleRow>>> {
        if let Some(s) = self.samples.get() {
            return Ok(s.clone());
        }
        let all = read_samples_where(ctx.dataset("samples")?, self.p.where_.as_deref())?;
        Ok(self.samples.get_or_init(|| Arc::new(all)).clone())
    }

    /// What one part's output depends on besides the params: its samples' rows, the manifest
    /// rows of their views (ground truth: depth path, pose, intrinsics) with the content of
    /// the depth maps, or (networks) the content of the images and of the student's weights.
    fn part_digest(
        &self,
        ctx: &StageContext,
        samples: &[SampleRow],
        group: &[usize],
        by_image: Option<&ManifestIndex>,
        student: Option<&str>,
    ) -> StageResult<String> {
        let mut d = pipeline::fingerprint::Digest::new();
        if let Some(w) = student {
            d.field("student", w);
        }
        for &i in group {
            let s = &samples[i];
            s.digest_into(&mut d);
            for img in &s.images {
                match by_image {
                    Some(m) => match m.digest_row(img, &mut d) {
                        Some(depth) => {
                            if let Some(dp) = depth {
                                d.field(
                                    "depth",
                                    &pipeline::filehash::hash_named(dp)
                                        .unwrap_or_else(|e| format!("unreadable: {e}")),
                                );
                            }
                        }
                        None => {
                            d.field("row", "missing");
                        }
                    },
                    None => {
                        d.field(
                            "image",
                            &pipeline::filehash::hash_named(img)
                                .unwrap_or_else(|e| format!("unreadable: {e}")),
                        );
                    }
                }
            }
        }
        let _ = ctx;
        Ok(d.finish())
    }

    /// Parts: each scene's samples in table order, in chunks of `samples_per_part`, scenes in
    /// the order they first appear. Grouping by scene rather than by position keeps the parts of
    /// existing scenes (and so their keys) unchanged when a scene or a dataset is added.
    fn groups(&self, ctx: &StageContext) -> StageResult<Arc<Vec<(String, Vec<usize>)>>> {
        if let Some(g) = self.groups.get() {
            return Ok(g.clone());
        }
        let g = self.group_samples(&self.samples(ctx)?);
        Ok(self.groups.get_or_init(|| Arc::new(g)).clone())
    }

    fn group_samples(&self, samples: &[SampleRow]) -> Vec<(String, Vec<usize>)> {
        let mut order: Vec<(String, Vec<usize>)> = Vec::new();
        let mut at: HashMap<(String, String), usize> = HashMap::new();
        for (i, s) in samples.iter().enumerate() {
            let k = (s.dataset.clone(), s.scene.clone());
            let g = *at.entry(k).or_insert_with(|| {
                order.push((format!("{}/{}", s.dataset, s.scene), Vec::new()));
                order.len() - 1
            });
            order[g].1.push(i);
        }
        let spp = self.p.samples_per_part;
        let mut out = Vec::new();
        for (scene, idx) in order {
            let chunks = idx.len().div_ceil(spp);
            for (c, chunk) in idx.chunks(spp).enumerate() {
                let label = if chunks == 1 {
                    format!("samples of {scene}")
                } else {
                    format!("samples {}..{} of {scene}", c * spp, c * spp + chunk.len())
                };
                out.push((label, chunk.to_vec()));
            }
        }
        if out.is_empty() {
            out.push(("no samples".into(), Vec::new()));
        }
        out
    }

    fn manifest(&self, ctx: &StageContext) -> StageResult<Arc<ManifestIndex>> {
        if !ctx.inputs.contains_key("manifest") {
            return Err(StageError::new(
                "model `ground_truth` needs the `manifest` input (depth, intrinsics and poses)",
            ));
        }
        crate::tables::manifest_index::by_image(ctx, "manifest", &self.by_image)
    }
}

impl Stage for Teacher {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }
    fn external_files(&self) -> Vec<ExternalFile> {
        let f = |label: &str, p: &Option<String>| {
            p.as_ref().map(|p| ExternalFile {
                label: label.into(),
                path: p.clone(),
                optional: false,
            })
        };
        // A checkpoint without `config` reads the `student.json` beside it: fingerprint that too.
        let sibling = match (&self.p.checkpoint, &self.p.config) {
            (Some(c), None) => Some(checkpoint_json(c)),
            _ => None,
        };
        f("weights", &self.p.weights)
            .into_iter()
            .chain(f("config", &self.p.config))
            .chain(f("checkpoint", &self.p.checkpoint))
            .chain(f("checkpoint config", &sibling))
            .collect()
    }
    fn plan(&self, ctx: &StageContext) -> StageResult<usize> {
        Ok(self.groups(ctx)?.len())
    }
    fn part_inputs(&self, ctx: &StageContext, _n: usize) -> StageResult<Option<Vec<PartInput>>> {
        let t0 = std::time::Instant::now();
        let all = self.samples(ctx)?;
        let by_image = match self.p.model {
            Model::GroundTruth if ctx.inputs.contains_key("manifest") => Some(self.manifest(ctx)?),
            _ => None,
        };
        let student = if ctx.inputs.contains_key("student") {
            Some(ctx.input_content("student")?)
        } else {
            None
        };
        let t_index = t0.elapsed().as_secs_f64();
        let groups = self.groups(ctx)?;
        let digests: Vec<String> = groups
            .par_iter()
            .map(|(_, g)| self.part_digest(ctx, &all, g, by_image.as_deref(), student.as_deref()))
            .collect::<StageResult<_>>()?;
        tracing::debug!(
            "`{}`: part inputs: manifest index by {t_index:.3} s, {} part digests by {:.3} s (the samples were read by `plan`)",
            ctx.stage,
            groups.len(),
            t0.elapsed().as_secs_f64()
        );
        Ok(Some(
            groups
                .iter()
                .zip(digests)
                .map(|((label, _), digest)| PartInput {
                    digest,
                    label: label.clone(),
                })
                .collect(),
        ))
    }
    fn plan_only_params(&self) -> &'static [&'static str] {
        // Which samples form a part is in each part's digest; how many go to a part is not.
        &["samples_per_part"]
    }
    fn run_part(&self, ctx: &StageContext, part: usize, _n: usize) -> StageResult<PartOutput> {
        let all = self.samples(ctx)?;
        let groups = self.groups(ctx)?;
        let picked: Vec<SampleRow> = groups
            .get(part)
            .map(|(_, g)| g.iter().map(|&i| all[i].clone()).collect())
            .unwrap_or_default();
        let chunk = &picked[..];
        let bar = ctx.bar(chunk.iter().map(|s| s.images.len() as u64).sum(), "views");
        let skip = self.p.on_error == crate::tables::manifest::OnError::Skip;
        if matches!(self.p.model, Model::Pi3 | Model::Student) {
            let net = self.network(ctx)?;
            let mut refined = crate::models::refine::RefineCounts::default();
            let (views, rejected) = crate::models::pi3::run(
                &net,
                self.p.model.as_str(),
                chunk,
                &self.resolution,
                self.p.batch_size,
                skip,
                self.p.pose_refine,
                &mut refined,
                &|n| bar.inc(n),
            )?;
            bar.finish_and_clear();
            if !self.p.pose_refine.is_none() {
                tracing::debug!(
                    "teacher `{}` part {part}: view pairs aligned from the head's motion {}, from none {}, from a neighbouring pair's motion {}, kept from the head (too little overlap, or a failed fit) {}; the alignment took {:.2} s for {} views ({:.2} ms per view)",
                    ctx.stage, refined.from_poses, refined.from_identity, refined.from_neighbour, refined.kept,
                    refined.seconds, refined.views,
                    1e3 * refined.seconds / refined.views.max(1) as f64
                );
            }
            return output(ctx, chunk.len(), views, rejected);
        }
        let by_image = self.manifest(ctx)?;
        let gt_size = self.p.resolution.is_some().then_some(&self.resolution);
        let per_sample: Vec<StageResult<Vec<TeacherView>>> = chunk
            .par_iter()
            .map(|s| {
                let v = ground_truth_sample(s, by_image.as_ref(), gt_size);
                bar.inc(s.images.len() as u64);
                v
            })
            .collect();
        bar.finish_and_clear();
        let mut views: Vec<TeacherView> = Vec::new();
        let mut rejected = Vec::new();
        for (s, r) in chunk.iter().zip(per_sample) {
            match r {
                Ok(v) => views.extend(v),
                Err(e) if skip => rejected.push((s.sample_id.clone(), e.to_string())),
                Err(e) => return Err(e),
            }
        }
        output(ctx, chunk.len(), views, rejected)
    }
    fn finish(
        &self,
        _ctx: &StageContext,
        parts: &[serde_json::Value],
    ) -> StageResult<(Vec<(String, bytes::Bytes)>, serde_json::Value)> {
        let sum = |k: &str| pipeline::stage::sum_parts(parts, k);
        Ok((
            Vec::new(),
            json!({"model": self.p.model.as_str(), "samples": sum("samples"), "views": sum("views"), "rejected": sum("rejected")}),
        ))
    }
}

/// A part's tables: the views, and the samples left out under `on_error: skip` (said once per
/// part in the log, with the first reason).
fn output(
    ctx: &StageContext,
    samples: usize,
    views: Vec<TeacherView>,
    rejected: Vec<(String, String)>,
) -> StageResult<PartOutput> {
    use arrow::array::{RecordBatch, StringArray};
    if let Some((id, why)) = rejected.first() {
        tracing::warn!("teacher `{}`: left out {} of {samples} samples (`on_error: skip`; all in `{}.rejected`), e.g. `{id}`: {why}", ctx.stage, rejected.len(), ctx.stage);
    }
    let b = RecordBatch::try_new(
        rejected_schema(),
        vec![
            Arc::new(StringArray::from_iter_values(
                rejected.iter().map(|r| r.0.as_str()),
            )),
            Arc::new(StringArray::from_iter_values(
                rejected.iter().map(|r| r.1.as_str()),
            )),
        ],
    )
    .map_err(|e| StageError::new(e.to_string()))?;
    let mut out = PartOutput::default();
    out.summary = json!({"samples": samples, "views": views.len(), "rejected": rejected.len()});
    out.tables.insert("views".into(), views::to_table(&views)?);
    out.tables
        .insert("rejected".into(), pipeline::dataset::Table::from_batch(b));
    Ok(out)
}

/// `teacher.rejected`: the samples `on_error: skip` left out.
fn rejected_schema() -> arrow::datatypes::SchemaRef {
    use arrow::datatypes::{DataType, Field, Schema};
    Arc::new(Schema::new(vec![
        Field::new("sample_id", DataType::Utf8, false),
        Field::new("reason", DataType::Utf8, false),
    ]))
}

/// The `teacher.rejected` layout.
const REJECTED_TABLE: TableDoc = TableDoc {
    schema: rejected_schema,
    columns: &[&[
        (&["sample_id"], "the sample left out"),
        (
            &["reason"],
            "which view and file, and what is wrong with it",
        ),
    ]],
    notes: Some("schemas/teacher.md"),
};

/// Ground-truth labels of one sample; every view must have depth, intrinsics and a pose, and
/// all views one size (a model sees one resolution per sample). With `resolution`, the maps
/// are resampled to the size it gives for the first view's image
/// ([`ott3r_geom::resample::resample_depth`]); without it they keep the depth maps' size.
pub fn ground_truth_sample(
    s: &SampleRow,
    by_image: &dyn RowsByImage,
    resolution: Option<&crate::io::preprocess::Resolution>,
) -> StageResult<Vec<TeacherView>> {
    let mut out: Vec<TeacherView> = Vec::with_capacity(s.images.len());
    let mut target: Option<(u32, u32)> = None;
    for (k, img) in s.images.iter().enumerate() {
        let at = || format!("sample `{}` view {k} (`{img}`)", s.sample_id);
        let row = by_image.row(img).ok_or_else(|| {
            StageError::new(format!("{}: the image is not in the manifest input", at()))
        })?;
        let k_ = row.intrinsics.ok_or_else(|| {
            StageError::new(format!(
                "{}: the manifest row has no intrinsics (fx, fy, cx, cy)",
                at()
            ))
        })?;
        let pose = row
            .pose
            .ok_or_else(|| StageError::new(format!("{}: the manifest row has no pose", at())))?;
        let dpath = row.depth.as_deref().ok_or_else(|| {
            StageError::new(format!("{}: the manifest row has no depth map", at()))
        })?;
        // The reader's typed error stays the source (same text: "<view>: <reader's message>").
        let d = read_depth(dpath).map_err(|e| StageError::with_source(at(), e))?;
        if (d.width, d.height) != (row.width, row.height) {
            return Err(StageError::new(format!(
                "{}: depth map is {}x{} but the image is {}x{} (depth must be registered to the image)",
                at(), d.width, d.height, row.width, row.height
            )));
        }
        let (d, k_) = match resolution {
            None => {
                if let Some(first) = out.first() {
                    if (first.width, first.height) != (d.width, d.height) {
                        return Err(StageError::new(format!(
                            "{}: views of one sample must share a size ({}x{} vs {}x{})",
                            at(),
                            d.width,
                            d.height,
                            first.width,
                            first.height
                        )));
                    }
                }
                (d, k_)
            }
            Some(r) => {
                // pi3's rule: one size from the first view, every view stretched to it.
                let to = match target {
                    Some(t) => t,
                    None => *target.insert(
                        r.target_size(row.width, row.height)
                            .map_err(|e| StageError::new(format!("{}: {e}", at())))?,
                    ),
                };
                if (d.width, d.height) == to {
                    (d, k_)
                } else {
                    let r = ott3r_geom::resample::resample_depth(
                        &d.metres,
                        (d.width, d.height),
                        &k_,
                        to,
                    );
                    (
                        crate::io::depth::DepthMap {
                            width: r.width,
                            height: r.height,
                            metres: r.metres,
                        },
                        r.intrinsics,
                    )
                }
            }
        };
        let (w, h) = (d.width as usize, d.height as usize);
        let mut pts = Vec::with_capacity(w * h);
        let mut conf = Vec::with_capacity(w * h);
        for v in 0..h {
            let ry = (v as f64 - k_.cy) / k_.fy;
            for u in 0..w {
                let z = d.metres[v * w + u];
                if z > 0.0 {
                    let rx = (u as f64 - k_.cx) / k_.fx;
                    pts.push([(rx * z as f64) as f32, (ry * z as f64) as f32, z]);
                    conf.push(GT_LOGIT_VALID);
                } else {
                    pts.push([0.0; 3]);
                    conf.push(GT_LOGIT_INVALID);
                }
            }
        }
        out.push(TeacherView {
            sample_id: s.sample_id.clone(),
            view: k as u32,
            dataset: s.dataset.clone(),
            scene: s.scene.clone(),
            split: s.split.clone(),
            strategy: s.strategy.clone(),
            image: img.clone(),
            frame: s.frames.get(k).copied().unwrap_or(row.frame),
            width: d.width,
            height: d.height,
            image_width: row.width,
            image_height: row.height,
            local_points: pts,
            conf,
            pose,
            model: Model::GroundTruth.as_str().into(),
        });
    }
    Ok(out)
}

#[cfg(test)]
mod device_param_tests {
    use super::*;

    fn pi3_on(device: &str) -> Result<Teacher, ParamError> {
        let p: TeacherParams = serde_json::from_value(
            json!({"model": "pi3", "weights": "model.safetensors", "device": device}),
        )
        .unwrap();
        <Teacher as TypedStage>::new(p)
    }

    #[test]
    // `cfg!` asserts: what the build accepts depends on its features.
    #[allow(clippy::assertions_on_constants)]
    fn device_names_are_checked_when_the_recipe_is_read() {
        assert!(pi3_on("cpu").is_ok());
        let e = pi3_on("gpu").err().expect("unknown device");
        assert_eq!(e.path, vec!["device".to_string()]);
        assert!(
            e.msg.contains("unknown device `gpu`") && e.msg.contains("`cpu`"),
            "{}",
            e.msg
        );
        // Precision is a closed set: serde rejects the rest when the recipe is read.
        let e = serde_json::from_value::<TeacherParams>(
            json!({"model": "pi3", "weights": "w", "precision": "fp8"}),
        )
        .unwrap_err();
        assert!(
            e.to_string().contains("fp8") && e.to_string().contains("bf16"),
            "{e}"
        );
        let p: TeacherParams =
            serde_json::from_value(json!({"model": "pi3", "weights": "w", "precision": "bf16"}))
                .unwrap();
        assert!(<Teacher as TypedStage>::new(p).is_ok());
        // A student runs where it is told too; ground truth runs no network.
        let p: TeacherParams =
            serde_json::from_value(json!({"model": "student", "preset": "tiny", "device": "tpu"}))
                .unwrap();
        assert_eq!(
            <Teacher as TypedStage>::new(p)
                .err()
                .expect("unknown device")
                .path,
            vec!["device".to_string()]
        );
        let p: TeacherParams = serde_json::from_value(
            json!({"model": "student", "preset": "tiny", "precision": "bf16"}),
        )
        .unwrap();
        assert!(<Teacher as TypedStage>::new(p).is_ok());
        for (k, v) in [("device", "wgpu"), ("precision", "bf16")] {
            let p: TeacherParams =
                serde_json::from_value(json!({"model": "ground_truth", k: v})).unwrap();
            let e = <Teacher as TypedStage>::new(p)
                .err()
                .expect("ground truth has no device");
            assert_eq!(e.path, vec![k.to_string()]);
        }
        // `wgpu` and `cuda` are accepted exactly when the binary carries the feature.
        match pi3_on("wgpu") {
            Ok(_) => assert!(cfg!(feature = "wgpu")),
            Err(e) => {
                assert!(!cfg!(feature = "wgpu"));
                assert!(e.msg.contains("--features wgpu"), "{}", e.msg);
            }
        }
        match pi3_on("cuda:1") {
            Ok(_) => assert!(cfg!(feature = "cuda")),
            Err(e) => {
                assert!(!cfg!(feature = "cuda"));
                assert!(e.msg.contains("--features cuda"), "{}", e.msg);
            }
        }
    }
}

#[cfg(test)]
mod model_param_tests {
    use super::*;

    fn teacher(v: serde_json::Value) -> Result<Teacher, ParamError> {
        <Teacher as TypedStage>::new(serde_json::from_value(v).unwrap())
    }

    /// A field of another model is refused, naming the field, rather than silently ignored.
    #[test]
    fn a_param_of_another_model_is_refused_by_name() {
        for (v, key) in [
            (
                json!({"model": "ground_truth", "weights": "w.safetensors"}),
                "weights",
            ),
            (json!({"model": "ground_truth", "preset": "tiny"}), "preset"),
            (
                json!({"model": "ground_truth", "checkpoint": "s.safetensors"}),
                "checkpoint",
            ),
            (
                json!({"model": "ground_truth", "precision": "bf16"}),
                "precision",
            ),
            (
                json!({"model": "pi3", "weights": "w.safetensors", "preset": "tiny"}),
                "preset",
            ),
            (
                json!({"model": "pi3", "weights": "w", "checkpoint": "s"}),
                "checkpoint",
            ),
            (
                json!({"model": "student", "weights": "w.safetensors"}),
                "weights",
            ),
            (
                json!({"model": "ground_truth", "pose_refine": "photometric"}),
                "pose_refine",
            ),
        ] {
            let Err(e) = teacher(v.clone()) else {
                panic!("{v} was accepted");
            };
            assert_eq!(e.path, [key], "{v}: {}", e.msg);
        }
        for ok in [
            json!({"model": "ground_truth", "resolution": "112x84"}),
            json!({"model": "student", "preset": "tiny", "pose_refine": "photometric"}),
            json!({"model": "pi3", "weights": "w.safetensors", "batch_size": 2}),
            json!({"model": "ground_truth", "pose_refine": "none"}),
        ] {
            assert!(teacher(ok.clone()).is_ok(), "{ok}");
        }
    }
}

#[cfg(test)]
mod ground_truth_resolution_tests {
    use super::*;
    use crate::tables::manifest::{Intrinsics, ManifestRow};

    /// A sample of two views whose depth maps (56x42, 16-bit mm) hold a fronto-parallel plane
    /// at 1.234 m with a hole and a 2.5 m block.
    #[test]
    fn a_missing_depth_map_keeps_the_readers_error_as_the_source() {
        let dir = tempfile::tempdir().unwrap();
        let (s, by_image) = fixture(dir.path());
        std::fs::remove_file(dir.path().join("1.depth.png")).unwrap();
        let e = ground_truth_sample(&s, &by_image, None).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.starts_with(&format!("sample `{}` view 1 (", s.sample_id))
                && msg.contains("1.depth.png"),
            "{msg}"
        );
        let read = std::error::Error::source(&e)
            .and_then(|src| src.downcast_ref::<crate::io::ReadError>())
            .expect("the ReadError is the source");
        assert_eq!(read.kind(), crate::io::ReadErrorKind::NotFound);
    }

    fn fixture(dir: &std::path::Path) -> (SampleRow, HashMap<String, ManifestRow>) {
        let (w, h) = (56u32, 42u32);
        let k = Intrinsics {
            fx: 50.0,
            fy: 52.0,
            cx: 27.5,
            cy: 20.5,
        };
        let mut by_image = HashMap::new();
        let mut images = Vec::new();
        for v in 0..2u32 {
            let depth = dir.join(format!("{v}.depth.png"));
            let mm: Vec<u16> = (0..h)
                .flat_map(|y| {
                    (0..w).map(move |x| {
                        if (10..16).contains(&x) && (10..16).contains(&y) {
                            0
                        } else if x >= 40 {
                            2500
                        } else {
                            1234
                        }
                    })
                })
                .collect();
            let mut bytes = Vec::new();
            {
                let mut e = png::Encoder::new(&mut bytes, w, h);
                e.set_color(png::ColorType::Grayscale);
                e.set_depth(png::BitDepth::Sixteen);
                let mut wr = e.write_header().unwrap();
                wr.write_image_data(&mm.iter().flat_map(|m| m.to_be_bytes()).collect::<Vec<u8>>())
                    .unwrap();
            }
            std::fs::write(&depth, bytes).unwrap();
            let image = dir.join(format!("{v}.png")).display().to_string();
            images.push(image.clone());
            by_image.insert(
                image.clone(),
                ManifestRow {
                    image,
                    scene: "s".into(),
                    dataset: "d".into(),
                    split: "train".into(),
                    frame: v,
                    width: w,
                    height: h,
                    intrinsics: Some(k),
                    depth: Some(depth.display().to_string()),
                    pose: Some(ott3r_geom::CamToWorld::from_row(&[
                        1.0, 0.0, 0.0, v as f64, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0,
                    ])),
                    stride: 1,
                    source: "m.csv".into(),
                    line: 2 + v as u64,
                },
            );
        }
        let s = SampleRow {
            sample_id: "d/s/0000".into(),
            dataset: "d".into(),
            scene: "s".into(),
            split: "train".into(),
            strategy: "temporal".into(),
            seed: 0,
            frames: vec![0, 1],
            images,
        };
        (s, by_image)
    }

    #[test]
    fn ground_truth_at_a_resolution_has_scaled_rays_and_unblended_depth() {
        let dir = tempfile::tempdir().unwrap();
        let (s, by_image) = fixture(dir.path());
        let native = ground_truth_sample(&s, &by_image, None).unwrap();
        assert_eq!((native[0].width, native[0].height), (56, 42));
        let r = crate::io::preprocess::Resolution::Fixed {
            width: 28,
            height: 14,
        };
        let views = ground_truth_sample(&s, &by_image, Some(&r)).unwrap();
        assert_eq!(views.len(), 2);
        let k = ott3r_geom::resample::scale_intrinsics(
            &Intrinsics {
                fx: 50.0,
                fy: 52.0,
                cx: 27.5,
                cy: 20.5,
            },
            (56, 42),
            (28, 14),
        );
        for v in &views {
            assert_eq!(
                (v.width, v.height, v.image_width, v.image_height),
                (28, 14, 56, 42)
            );
            assert_eq!(v.local_points.len(), 28 * 14);
            let mut depths = std::collections::BTreeSet::new();
            for (i, p) in v.local_points.iter().enumerate() {
                let (u, r) = ((i % 28) as f64, (i / 28) as f64);
                if v.conf[i] == GT_LOGIT_INVALID {
                    continue;
                }
                depths.insert((p[2] * 1000.0).round() as i64);
                // Every point lies on its pixel's ray under the scaled intrinsics.
                assert!(
                    (f64::from(p[0]) / f64::from(p[2]) - (u - k.cx) / k.fx).abs() < 1e-6,
                    "pixel {i}: {p:?}"
                );
                assert!(
                    (f64::from(p[1]) / f64::from(p[2]) - (r - k.cy) / k.fy).abs() < 1e-6,
                    "pixel {i}: {p:?}"
                );
            }
            // The plane and the block, nothing between them; the hole stays a hole.
            assert_eq!(depths.into_iter().collect::<Vec<_>>(), vec![1234, 2500]);
            assert!(v.conf.contains(&GT_LOGIT_INVALID));
        }
        // The budget rule sizes from the first view: 56x42 upscaled to pi3's 255,000 pixels.
        let b = crate::io::preprocess::Resolution::Budget {
            pixels: crate::io::preprocess::PI3_PIXEL_BUDGET,
        };
        let views = ground_truth_sample(&s, &by_image, Some(&b)).unwrap();
        assert_eq!(
            (views[0].width, views[0].height),
            crate::io::preprocess::budget_target_size(
                56,
                42,
                crate::io::preprocess::PI3_PIXEL_BUDGET,
                14
            )
        );
    }

    #[test]
    fn ground_truth_takes_a_resolution_param() {
        let p: TeacherParams =
            serde_json::from_value(json!({"model": "ground_truth", "resolution": "224x168"}))
                .unwrap();
        assert!(<Teacher as TypedStage>::new(p).is_ok());
        let p: TeacherParams =
            serde_json::from_value(json!({"model": "ground_truth", "resolution": "225x168"}))
                .unwrap();
        let e = <Teacher as TypedStage>::new(p)
            .err()
            .expect("not a multiple of 14");
        assert_eq!(e.path, vec!["resolution".to_string()]);
    }
}
