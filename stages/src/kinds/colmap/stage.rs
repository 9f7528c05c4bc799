//! The `colmap` stage: the classical baseline. COLMAP's sparse SfM (feature extraction,
//! exhaustive matching, incremental mapper) on each sample's images, its model read back from
//! the text export, and its poses scored with the same relative-pose metrics as `eval`.
//!
//! COLMAP is the user's binary (Debian: `apt install colmap`; `binary:` names another). A
//! sample where the mapper registers fewer than two views, or any COLMAP step fails, is a
//! failed reconstruction: kept in the table with `status` saying why, never an error of the
//! stage. Views the mapper did not register count as failures: every pair touching them is
//! wrong at every threshold (RRA / RTA / AUC scale by the share of pairs it did register);
//! median errors are over registered pairs. Depth and reconstruction columns are NaN: sparse
//! SfM has no dense depth (dense MVS needs COLMAP built with CUDA; not run here). Wall time per
//! sample is recorded, so throughput compares like for like with a network.

use pipeline::stage::Context as _;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, StringArray, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use pipeline::dataset::Table;
use pipeline::stage::{
    part_summaries, Columns, Finished, InputSlot, OutputDecl, OutputSlot, ParamError, PartOutput,
    Stage, StageContext, StageResult, TableDoc, TypedStage,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::run::{find_binary, Outcome};
use crate::tables::eval::SampleEval;
use crate::tables::manifest_index::ManifestIndex;
use crate::tables::samples::{read_samples, SampleRow};

/// Params of `colmap`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ColmapParams {
    /// The COLMAP executable (a name on PATH or a path). Default `colmap`.
    pub binary: String,
    /// Samples of this split only (null: all). Default `test`.
    pub split: Option<String>,
    /// One shared pinhole camera per sample (`ImageReader.single_camera`), as for video.
    /// Default true.
    pub single_camera: bool,
    /// SIFT on the GPU (needs a CUDA build of COLMAP). Default false.
    pub use_gpu: bool,
    /// When the binary is not installed: `fail` (a clear error) or `skip` (an empty table and
    /// a warning, so a recipe such as the demo runs on machines without COLMAP; installing it
    /// later changes the fingerprint and reruns the stage). Default `fail`.
    pub missing: Missing,
}

impl Default for ColmapParams {
    fn default() -> Self {
        ColmapParams {
            binary: "colmap".into(),
            split: Some("test".into()),
            single_camera: true,
            use_gpu: false,
            missing: Missing::default(),
        }
    }
}

/// What to do without the COLMAP binary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Missing {
    #[default]
    Fail,
    Skip,
}

pub struct ColmapBaseline {
    pub(super) p: ColmapParams,
    /// The split's samples and the ground truth by image, read once per process.
    samples: std::sync::OnceLock<Arc<Vec<SampleRow>>>,
    by_image: std::sync::OnceLock<Arc<ManifestIndex>>,
}

impl ColmapBaseline {
    fn split_samples(&self, ctx: &StageContext) -> StageResult<Arc<Vec<SampleRow>>> {
        if let Some(s) = self.samples.get() {
            return Ok(s.clone());
        }
        let v: Vec<SampleRow> = read_samples(ctx.dataset("samples")?)?
            .into_iter()
            .filter(|s| self.p.split.as_ref().is_none_or(|sp| &s.split == sp))
            .collect();
        Ok(self.samples.get_or_init(|| Arc::new(v)).clone())
    }
    fn ground_truth(&self, ctx: &StageContext) -> StageResult<Arc<ManifestIndex>> {
        crate::tables::manifest_index::by_image(ctx, "ground_truth", &self.by_image)
    }
}

impl TypedStage for ColmapBaseline {
    const KIND: &'static str = "colmap";
    // 2: rotation errors from normalised quaternions (as `eval`).
    const VERSION: u32 = 2;
    const DOC: &'static str = "The COLMAP baseline: sparse SfM (features, exhaustive matching, mapper) per sample, poses scored like `eval` (unregistered views count as failures), wall time per sample; `samples` has eval's columns.";
    const INPUTS: &'static [InputSlot] = &[
        InputSlot::new("samples", true, "the samples table (`sample`)"),
        InputSlot::new(
            "ground_truth",
            true,
            "a manifest with camera-to-world poses",
        ),
    ];
    const OUTPUTS: &'static [OutputSlot] = &[
        OutputSlot {
            name: "samples",
            doc: "eval's columns per sample (depth and reconstruction NaN) plus `registered`, `seconds` and `status`",
            columns: Columns::Fixed(SAMPLES_TABLE),
        },
    ];
    type Params = ColmapParams;
    fn new(p: ColmapParams) -> Result<Self, ParamError> {
        if p.binary.trim().is_empty() {
            return Err(ParamError::at("binary", "must name the COLMAP executable"));
        }
        Ok(ColmapBaseline {
            p,
            samples: Default::default(),
            by_image: Default::default(),
        })
    }
}

impl Stage for ColmapBaseline {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }
    /// Whether (and where) COLMAP is installed, and its size: installing or upgrading it reruns
    /// the stage.
    fn extra_fingerprint(&self, recipe_dir: &Path) -> serde_json::Value {
        match find_binary(&self.p.binary, recipe_dir) {
            Some(p) => {
                json!({"binary": p.to_string_lossy(), "bytes": std::fs::metadata(&p).map(|m| m.len()).unwrap_or(0)})
            }
            None => json!({"binary": null}),
        }
    }
    /// One part per sample of the split: COLMAP runs sample by sample anyway, so a killed run
    /// resumes at the sample it was on and a grown corpus reconstructs only its new samples.
    fn plan(&self, ctx: &StageContext) -> StageResult<usize> {
        Ok(self.split_samples(ctx)?.len().max(1))
    }
    /// A sample's part reads its row, its images (by content) and their ground-truth rows.
    fn part_inputs(
        &self,
        ctx: &StageContext,
        n: usize,
    ) -> StageResult<Option<Vec<pipeline::stage::PartInput>>> {
        let samples = self.split_samples(ctx)?;
        if samples.is_empty() {
            return Ok(Some(vec![
                pipeline::stage::PartInput {
                    digest: "no samples".into(),
                    label: "no samples".into()
                };
                n
            ]));
        }
        let gt = self.ground_truth(ctx)?;
        Ok(Some(
            samples
                .iter()
                .map(|s| {
                    let mut d = pipeline::fingerprint::Digest::new();
                    s.digest_into(&mut d);
                    for img in &s.images {
                        if gt.digest_row(img, &mut d).is_none() {
                            d.field("row", "missing");
                        }
                    }
                    crate::filedeps::digest(&mut d, "image", s.images.iter().map(String::as_str));
                    pipeline::stage::PartInput {
                        digest: d.finish(),
                        label: format!("sample {}", s.sample_id),
                    }
                })
                .collect(),
        ))
    }
    fn finish(&self, _ctx: &StageContext, parts: &[serde_json::Value]) -> StageResult<Finished> {
        let parts = part_summaries::<Summary>(parts)?;
        let sum = |f: fn(&Summary) -> u64| parts.iter().map(f).sum();
        Finished::summary(&Summary {
            samples: sum(|p| p.samples),
            failed: sum(|p| p.failed),
            seconds: parts.iter().map(|p| p.seconds).sum(),
            registered_views: sum(|p| p.registered_views),
            skipped: parts.iter().find_map(|p| p.skipped.clone()),
        })
    }
    fn run_part(&self, ctx: &StageContext, part: usize, _n: usize) -> StageResult<PartOutput> {
        if self.p.missing == Missing::Skip && find_binary(&self.p.binary, ctx.recipe_dir).is_none()
        {
            // Said once, by the first part.
            if part == 0 {
                tracing::warn!("colmap `{}`: `{}` is not installed: skipped (`missing: skip`); install COLMAP (Debian: `apt install colmap`) and rerun", ctx.stage, self.p.binary);
            }
            let mut out = PartOutput::default();
            out.set_summary(&SkippedPart {
                samples: 0,
                skipped: "COLMAP is not installed".into(),
            })?;
            out.tables.insert("samples".into(), table(&[])?);
            return Ok(out);
        }
        let samples: Vec<SampleRow> = self
            .split_samples(ctx)?
            .get(part)
            .cloned()
            .into_iter()
            .collect();
        let gt = self.ground_truth(ctx)?;
        // A path (with a `/`) is relative to the recipe; a bare name is looked up on PATH.
        let binary = if self.p.binary.contains('/') {
            ctx.resolve(&self.p.binary).to_string_lossy().into_owned()
        } else {
            self.p.binary.clone()
        };
        let work = ctx
            .store
            .local_path(&format!("{}/_work", ctx.stage))
            .unwrap_or_else(|| {
                std::env::temp_dir().join(format!("ott3r-colmap-{}", std::process::id()))
            });
        let bar = ctx.bar(samples.len() as u64, "samples");
        let mut rows = Vec::new();
        for s in &samples {
            let o = self.run_sample(&binary, s, gt.as_ref(), &work.join(format!("{part:05}")))?;
            if o.status != "ok" {
                tracing::warn!(
                    "colmap `{}`: sample `{}`: {}",
                    ctx.stage,
                    s.sample_id,
                    o.status
                );
            }
            rows.push(o);
            bar.inc(1);
        }
        bar.finish_and_clear();
        let failed = rows.iter().filter(|o| o.status != "ok").count();
        let mut out = PartOutput::default();
        out.set_summary(&Summary {
            samples: rows.len() as u64,
            failed: failed as u64,
            seconds: rows.iter().map(|o| o.seconds).sum(),
            registered_views: rows.iter().map(|o| o.registered as u64).sum(),
            skipped: None,
        })?;
        out.tables.insert("samples".into(), table(&rows)?);
        Ok(out)
    }
}

/// What a part that ran records and, summed over the parts, the stage's summary in
/// `_stage.json`.
#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct Summary {
    pub samples: u64,
    pub failed: u64,
    pub seconds: f64,
    pub registered_views: u64,
    /// Why the stage did nothing (`missing: skip` without the binary).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub skipped: Option<String>,
}

/// What a part records when the binary is missing (`missing: skip`); read back as a
/// [`Summary`].
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct SkippedPart {
    pub samples: u64,
    pub skipped: String,
}

/// eval's `samples` columns, then `registered`, `seconds`, `status`.
fn schema() -> SchemaRef {
    let mut fields: Vec<Field> = crate::tables::eval::schema()
        .fields()
        .iter()
        .map(|f| f.as_ref().clone())
        .collect();
    fields.extend([
        Field::new("registered", DataType::UInt32, false),
        Field::new("seconds", DataType::Float64, false),
        Field::new("status", DataType::Utf8, false),
    ]);
    Arc::new(Schema::new(fields))
}

/// The `colmap.samples` layout: eval's columns mean what they mean there (NaN where COLMAP
/// gives no value: depth and reconstruction).
const SAMPLES_TABLE: TableDoc = TableDoc {
    schema,
    columns: &[
        crate::tables::eval::COLUMNS,
        &[
            (
                &["registered"],
                "views COLMAP registered (the others count as pose failures)",
            ),
            (&["seconds"], "wall time of the reconstruction"),
            (&["status"], "`ok`, or why the sample failed"),
        ],
    ],
    notes: Some("schemas/eval.md"),
};

/// Rows of [`schema`].
fn table(rows: &[Outcome]) -> StageResult<Table> {
    let evals: Vec<SampleEval> = rows.iter().map(|o| o.eval.clone()).collect();
    let base = crate::tables::eval::samples_table(&evals)?.concat()?;
    let mut cols: Vec<ArrayRef> = base.columns().to_vec();
    cols.push(Arc::new(UInt32Array::from_iter_values(
        rows.iter().map(|o| o.registered),
    )));
    cols.push(Arc::new(Float64Array::from_iter_values(
        rows.iter().map(|o| o.seconds),
    )));
    cols.push(Arc::new(StringArray::from_iter_values(
        rows.iter().map(|o| o.status.as_str()),
    )));
    let b = arrow::array::RecordBatch::try_new(schema(), cols).context("colmap table")?;
    Ok(Table::from_batch(b))
}
