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
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{ArrayRef, Float64Array, StringArray, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema};
use nalgebra::Matrix4;
use pipeline::dataset::Table;
use pipeline::stage::{
    InputSlot, OutputDecl, ParamError, PartOutput, Stage, StageContext, StageError, StageResult,
    TypedStage,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::io::colmap::quaternion_to_rotation;
use crate::metrics::relpose_metrics;
use crate::tables::eval::SampleEval;
use crate::tables::manifest;
use crate::tables::manifest_index::{ManifestIndex, RowsByImage};
use crate::tables::samples::{read_samples, SampleRow};

fn d_binary() -> String {
    "colmap".into()
}
fn d_split() -> Option<String> {
    Some("test".into())
}
fn d_true() -> bool {
    true
}

/// Params of `colmap`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ColmapParams {
    /// The COLMAP executable (a name on PATH or a path). Default `colmap`.
    #[serde(default = "d_binary")]
    pub binary: String,
    /// Samples of this split only (null: all). Default `test`.
    #[serde(default = "d_split")]
    pub split: Option<String>,
    /// One shared pinhole camera per sample (`ImageReader.single_camera`), as for video.
    /// Default true.
    #[serde(default = "d_true")]
    pub single_camera: bool,
    /// SIFT on the GPU (needs a CUDA build of COLMAP). Default false.
    #[serde(default)]
    pub use_gpu: bool,
    /// When the binary is not installed: `fail` (a clear error) or `skip` (an empty table and
    /// a warning, so a recipe such as the demo runs on machines without COLMAP; installing it
    /// later changes the fingerprint and reruns the stage). Default `fail`.
    #[serde(default)]
    pub missing: Missing,
}

/// What to do without the COLMAP binary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Missing {
    #[default]
    Fail,
    Skip,
}

/// Where `binary` resolves: a path (relative to `recipe_dir`) if it has a `/`, else the first
/// executable of that name on PATH. None when there is none.
pub fn find_binary(binary: &str, recipe_dir: &Path) -> Option<PathBuf> {
    use std::os::unix::fs::PermissionsExt;
    let ok = |p: &Path| {
        std::fs::metadata(p).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
    };
    if binary.contains('/') {
        let p = recipe_dir.join(binary);
        return ok(&p).then_some(p);
    }
    std::env::var_os("PATH").and_then(|path| {
        std::env::split_paths(&path)
            .map(|d| d.join(binary))
            .find(|p| ok(p))
    })
}

pub struct ColmapBaseline {
    p: ColmapParams,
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
        InputSlot {
            name: "samples",
            required: true,
            doc: "the samples table (`sample`)",
        },
        InputSlot {
            name: "ground_truth",
            required: true,
            doc: "a manifest with camera-to-world poses",
        },
    ];
    type Params = ColmapParams;
    fn new(p: ColmapParams) -> Result<Self, ParamError> {
        if p.binary.trim().is_empty() {
            return Err(ParamError {
                path: vec!["binary".into()],
                msg: "must name the COLMAP executable".into(),
            });
        }
        Ok(ColmapBaseline {
            p,
            samples: Default::default(),
            by_image: Default::default(),
        })
    }
}

/// One image of a COLMAP text model: its name and world-to-camera pose.
#[derive(Debug, Clone, PartialEq)]
pub struct RegisteredImage {
    pub name: String,
    pub world_to_cam: Matrix4<f64>,
}

/// The images of a COLMAP `images.txt` (two lines per image; comments skipped).
pub fn read_images_txt(text: &str) -> Result<Vec<RegisteredImage>, String> {
    let lines: Vec<&str> = text.lines().filter(|l| !l.starts_with('#')).collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < lines.len() {
        let l = lines[i].trim();
        if l.is_empty() {
            i += 1;
            continue;
        }
        let f: Vec<&str> = l.split_whitespace().collect();
        if f.len() < 10 {
            return Err(format!(
                "images.txt: `{l}`: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"
            ));
        }
        let num = |k: usize| {
            f[k].parse::<f64>()
                .map_err(|_| format!("images.txt: `{}` is not a number in `{l}`", f[k]))
        };
        let q = [num(1)?, num(2)?, num(3)?, num(4)?];
        let t = [num(5)?, num(6)?, num(7)?];
        let r = quaternion_to_rotation(q);
        let m = Matrix4::new(
            r[(0, 0)],
            r[(0, 1)],
            r[(0, 2)],
            t[0],
            r[(1, 0)],
            r[(1, 1)],
            r[(1, 2)],
            t[1],
            r[(2, 0)],
            r[(2, 1)],
            r[(2, 2)],
            t[2],
            0.0,
            0.0,
            0.0,
            1.0,
        );
        out.push(RegisteredImage {
            name: f[9..].join(" "),
            world_to_cam: m,
        });
        i += 2; // the POINTS2D line (possibly empty) follows
    }
    Ok(out)
}

/// Runs one COLMAP subcommand; `Err` carries why (its stderr tail).
fn colmap(binary: &str, args: &[String], log: &Path) -> Result<(), String> {
    let out = Command::new(binary).args(args).output().map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            format!("NOTFOUND:COLMAP (`{binary}`) is not installed or not on PATH: install it (Debian: `apt install colmap`) or set `binary:` to its path")
        } else {
            format!("cannot run `{binary}`: {e}")
        }
    })?;
    let mut text = String::from_utf8_lossy(&out.stdout).into_owned();
    text += &String::from_utf8_lossy(&out.stderr);
    let _ = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .and_then(|mut f| std::io::Write::write_all(&mut f, text.as_bytes()));
    if out.status.success() {
        Ok(())
    } else {
        let tail: String = text
            .lines()
            .rev()
            .take(3)
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .collect::<Vec<_>>()
            .join(" | ");
        Err(format!(
            "`{} {}` failed ({}): {tail}",
            binary,
            args.first().map_or("", String::as_str),
            out.status
        ))
    }
}

/// A sample's outcome.
struct Outcome {
    eval: SampleEval,
    registered: u32,
    seconds: f64,
    status: String,
}

/// The files of one sample's COLMAP run, all under its folder.
struct RunFiles {
    images: PathBuf,
    db: PathBuf,
    sparse: PathBuf,
    txt: PathBuf,
    log: PathBuf,
}

impl RunFiles {
    fn new(dir: &Path) -> RunFiles {
        RunFiles {
            images: dir.join("images"),
            db: dir.join("database.db"),
            sparse: dir.join("sparse"),
            txt: dir.join("txt"),
            log: dir.join("colmap.log"),
        }
    }
}

/// A path as a COLMAP argument.
fn arg(x: &Path) -> String {
    x.to_string_lossy().into_owned()
}

impl ColmapBaseline {
    fn run_sample(
        &self,
        binary: &str,
        s: &SampleRow,
        gt: &dyn RowsByImage,
        dir: &Path,
    ) -> Result<Outcome, String> {
        let _ = std::fs::remove_dir_all(dir);
        let files = RunFiles::new(dir);
        let names = link_images(s, &files.images)?;
        std::fs::create_dir_all(&files.sparse).map_err(|e| e.to_string())?;
        let t = Instant::now();
        let mut status = self.sparse_sfm(binary, &files)?;
        let mut best: Vec<RegisteredImage> = Vec::new();
        if status == "ok" {
            best = largest_model(binary, &files, &mut status)?;
        }
        let seconds = t.elapsed().as_secs_f64();
        let (pred, truth) = registered_poses(s, gt, &names, &best)?;
        let registered = pred.len();
        let eval = score(s, pred, truth, &mut status)?;
        Ok(Outcome {
            eval,
            registered: registered as u32,
            seconds,
            status,
        })
    }

    /// Feature extraction, exhaustive matching and the mapper; `Ok` with the status (`ok`, or
    /// why a step failed), `Err` only when COLMAP is not installed.
    fn sparse_sfm(&self, binary: &str, files: &RunFiles) -> Result<String, String> {
        let gpu = if self.p.use_gpu { "1" } else { "0" };
        let steps: Vec<Vec<String>> = vec![
            vec![
                "feature_extractor".into(),
                "--database_path".into(),
                arg(&files.db),
                "--image_path".into(),
                arg(&files.images),
                "--ImageReader.single_camera".into(),
                (self.p.single_camera as u8).to_string(),
                "--SiftExtraction.use_gpu".into(),
                gpu.into(),
            ],
            vec![
                "exhaustive_matcher".into(),
                "--database_path".into(),
                arg(&files.db),
                "--SiftMatching.use_gpu".into(),
                gpu.into(),
            ],
            vec![
                "mapper".into(),
                "--database_path".into(),
                arg(&files.db),
                "--image_path".into(),
                arg(&files.images),
                "--output_path".into(),
                arg(&files.sparse),
            ],
        ];
        for step in &steps {
            if let Err(e) = colmap(binary, step, &files.log) {
                if let Some(msg) = e.strip_prefix("NOTFOUND:") {
                    return Err(msg.to_string());
                }
                return Ok(e);
            }
        }
        Ok("ok".to_string())
    }
}

/// Links the sample's images into `images` under unique names in view order (COLMAP reads the
/// folder); returns the names.
fn link_images(s: &SampleRow, images: &Path) -> Result<Vec<String>, String> {
    std::fs::create_dir_all(images).map_err(|e| format!("`{}`: {e}", images.display()))?;
    let mut names = Vec::new();
    for (k, img) in s.images.iter().enumerate() {
        let base = Path::new(img)
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("image");
        let name = format!("{k:03}_{base}");
        let src = std::fs::canonicalize(pipeline::filehash::resolve(img))
            .map_err(|e| format!("sample `{}` view {k}: `{img}`: {e}", s.sample_id))?;
        std::os::unix::fs::symlink(&src, images.join(&name))
            .map_err(|e| format!("`{}`: {e}", images.join(&name).display()))?;
        names.push(name);
    }
    Ok(names)
}

/// The mapper may write several models (0, 1, ...): the one registering most views, each
/// converted to text first. A failed conversion or no model at all sets `status`.
fn largest_model(
    binary: &str,
    files: &RunFiles,
    status: &mut String,
) -> Result<Vec<RegisteredImage>, String> {
    let mut best: Vec<RegisteredImage> = Vec::new();
    let mut models: Vec<PathBuf> = std::fs::read_dir(&files.sparse)
        .map(|d| {
            d.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_dir())
                .collect()
        })
        .unwrap_or_default();
    models.sort();
    for (i, m) in models.iter().enumerate() {
        let out = files.txt.join(i.to_string());
        std::fs::create_dir_all(&out).map_err(|e| e.to_string())?;
        if let Err(e) = colmap(
            binary,
            &[
                "model_converter".into(),
                "--input_path".into(),
                arg(m),
                "--output_path".into(),
                arg(&out),
                "--output_type".into(),
                "TXT".into(),
            ],
            &files.log,
        ) {
            *status = e;
            continue;
        }
        let text = std::fs::read_to_string(out.join("images.txt"))
            .map_err(|e| format!("`{}`: {e}", out.join("images.txt").display()))?;
        let imgs = read_images_txt(&text)?;
        if imgs.len() > best.len() {
            best = imgs;
        }
    }
    if models.is_empty() {
        *status = "the mapper produced no model".into();
    }
    Ok(best)
}

/// World-to-camera poses of the registered views, COLMAP's and the ground truth's, in view
/// order.
fn registered_poses(
    s: &SampleRow,
    gt: &dyn RowsByImage,
    names: &[String],
    best: &[RegisteredImage],
) -> Result<(Vec<Matrix4<f64>>, Vec<Matrix4<f64>>), String> {
    let by_name: HashMap<&str, &RegisteredImage> =
        best.iter().map(|r| (r.name.as_str(), r)).collect();
    let (mut pred, mut truth) = (Vec::new(), Vec::new());
    for (k, name) in names.iter().enumerate() {
        let Some(r) = by_name.get(name.as_str()) else {
            continue;
        };
        let row = gt.row(&s.images[k]).ok_or_else(|| {
            format!(
                "sample `{}` view {k}: `{}` is not in the ground-truth manifest",
                s.sample_id, s.images[k]
            )
        })?;
        let g = row.pose.ok_or_else(|| {
            format!(
                "sample `{}` view {k}: the ground truth has no pose",
                s.sample_id
            )
        })?;
        truth.push(manifest::pose_matrix(&g).try_inverse().ok_or_else(|| {
            format!(
                "sample `{}` view {k}: singular ground-truth pose",
                s.sample_id
            )
        })?);
        pred.push(r.world_to_cam);
    }
    Ok((pred, truth))
}

/// eval's columns for the sample: relative-pose scores over the registered views (NaN
/// elsewhere); fewer than two registered views sets an `ok` status to say so.
fn score(
    s: &SampleRow,
    pred: Vec<Matrix4<f64>>,
    truth: Vec<Matrix4<f64>>,
    status: &mut String,
) -> Result<SampleEval, String> {
    let n = s.images.len();
    let registered = pred.len();
    let nan = f64::NAN;
    let mut e = SampleEval {
        sample_id: s.sample_id.clone(),
        dataset: s.dataset.clone(),
        scene: s.scene.clone(),
        views: n as u32,
        abs_rel_median: nan,
        delta1_median: nan,
        abs_rel_irls: nan,
        delta1_irls: nan,
        acc: nan,
        comp: nan,
        nc: nan,
        rot_err_median: nan,
        trans_err_median: nan,
        ..Default::default()
    };
    if registered >= 2 {
        let rigid = |v: Vec<Matrix4<f64>>| {
            v.iter()
                .map(crate::metrics::relpose::rigid)
                .collect::<Vec<_>>()
        };
        let rp = relpose_metrics(&[rigid(pred)], &[rigid(truth)])
            .map_err(|e| format!("sample `{}`: {e}", s.sample_id))?;
        // Pairs with an unregistered view are wrong at every threshold.
        let share = (registered * (registered - 1)) as f64 / (n * (n - 1)).max(1) as f64;
        e.rra = rp.rra.map(|v| v * share);
        e.rta = rp.rta.map(|v| v * share);
        e.auc30 = rp.auc[2] * share;
        (e.rot_err_median, e.trans_err_median) = (rp.median_rot_err_deg, rp.median_trans_err_deg);
    } else if *status == "ok" {
        *status = format!("{registered} of {n} views registered");
    }
    Ok(e)
}

impl Stage for ColmapBaseline {
    fn outputs(&self) -> Vec<OutputDecl> {
        vec![OutputDecl::new("samples", "eval's columns per sample (depth and reconstruction NaN) plus `registered`, `seconds` and `status`")]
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
    fn finish(
        &self,
        _ctx: &StageContext,
        parts: &[serde_json::Value],
    ) -> StageResult<(Vec<(String, bytes::Bytes)>, serde_json::Value)> {
        let sum_u = |k: &str| pipeline::stage::sum_parts(parts, k);
        let mut s = json!({
            "samples": sum_u("samples"), "failed": sum_u("failed"),
            "seconds": parts.iter().map(|p| p["seconds"].as_f64().unwrap_or(0.0)).sum::<f64>(),
            "registered_views": sum_u("registered_views"),
        });
        if let Some(why) = parts.iter().find_map(|p| p["skipped"].as_str()) {
            s["skipped"] = json!(why);
        }
        Ok((Vec::new(), s))
    }
    fn run_part(&self, ctx: &StageContext, part: usize, _n: usize) -> StageResult<PartOutput> {
        if self.p.missing == Missing::Skip && find_binary(&self.p.binary, ctx.recipe_dir).is_none()
        {
            // Said once, by the first part.
            if part == 0 {
                tracing::warn!("colmap `{}`: `{}` is not installed: skipped (`missing: skip`); install COLMAP (Debian: `apt install colmap`) and rerun", ctx.stage, self.p.binary);
            }
            let mut out = PartOutput::default();
            out.summary = json!({"samples": 0, "skipped": "COLMAP is not installed"});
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
            let o = self
                .run_sample(&binary, s, gt.as_ref(), &work.join(format!("{part:05}")))
                .map_err(StageError::new)?;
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
        out.summary = json!({
            "samples": rows.len(), "failed": failed,
            "seconds": rows.iter().map(|o| o.seconds).sum::<f64>(),
            "registered_views": rows.iter().map(|o| o.registered as u64).sum::<u64>(),
        });
        out.tables.insert("samples".into(), table(&rows)?);
        Ok(out)
    }
}

/// eval's `samples` columns, then `registered`, `seconds`, `status`.
fn table(rows: &[Outcome]) -> StageResult<Table> {
    let evals: Vec<SampleEval> = rows.iter().map(|o| o.eval.clone()).collect();
    let base = crate::tables::eval::samples_table(&evals)?.concat()?;
    let mut fields: Vec<Field> = base
        .schema()
        .fields()
        .iter()
        .map(|f| f.as_ref().clone())
        .collect();
    let mut cols: Vec<ArrayRef> = base.columns().to_vec();
    fields.extend([
        Field::new("registered", DataType::UInt32, false),
        Field::new("seconds", DataType::Float64, false),
        Field::new("status", DataType::Utf8, false),
    ]);
    cols.push(Arc::new(UInt32Array::from_iter_values(
        rows.iter().map(|o| o.registered),
    )));
    cols.push(Arc::new(Float64Array::from_iter_values(
        rows.iter().map(|o| o.seconds),
    )));
    cols.push(Arc::new(StringArray::from_iter_values(
        rows.iter().map(|o| o.status.as_str()),
    )));
    let b = arrow::array::RecordBatch::try_new(Arc::new(Schema::new(fields)), cols)
        .context("colmap table")?;
    Ok(Table::from_batch(b))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::colmap::{images_txt, ColmapImage};
    use nalgebra::{Rotation3, Vector3};

    #[test]
    fn images_txt_reads_back_what_the_exporter_writes() {
        let r = *Rotation3::from_euler_angles(0.3, -1.1, 2.0).matrix();
        let t = Vector3::new(1.0, -2.0, 0.25);
        let text = images_txt(&[
            ColmapImage {
                name: "000_a b.png".into(),
                world_to_cam_rotation: r,
                world_to_cam_translation: t,
                points2d: vec![(1.0, 2.0, 1)],
            },
            ColmapImage {
                name: "001_c.png".into(),
                world_to_cam_rotation: Matrix3::identity(),
                world_to_cam_translation: Vector3::zeros(),
                points2d: vec![],
            },
        ]);
        let got = read_images_txt(&text).unwrap();
        assert_eq!(
            got.iter().map(|g| g.name.as_str()).collect::<Vec<_>>(),
            ["000_a b.png", "001_c.png"]
        );
        let m = got[0].world_to_cam;
        for i in 0..3 {
            for j in 0..3 {
                assert!((m[(i, j)] - r[(i, j)]).abs() < 1e-12);
            }
            assert!((m[(i, 3)] - t[i]).abs() < 1e-12);
        }
        assert!(read_images_txt("1 x 0 0 0 0 0 0 1 a.png\n\n")
            .unwrap_err()
            .contains("`x` is not a number"));
    }

    use nalgebra::Matrix3;
}
