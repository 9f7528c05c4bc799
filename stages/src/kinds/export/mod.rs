//! The `export` stage: a teacher's (or student's) predictions as the files the field reads,
//! per scene, under `<workdir>/<stage>/<dataset>/<scene>/`:
//! - `points.ply`: the fused cloud, binary little-endian, `x y z` + `red green blue` +
//!   `confidence`, kept pixels only (filter mask, or sigmoid(conf) > `conf_threshold`);
//! - `sparse/0/{cameras,images,points3D}.txt`: a COLMAP text model at the source images'
//!   resolution (pinhole fitted per view to its local points; world-to-camera quaternions;
//!   `max_points3d` points subsampled from the cloud, each with its one observation), the layout
//!   COLMAP and Gaussian-splatting trainers load;
//! - `depth/<name>.png` (16-bit, millimetres of the model's unit, 0 = no depth),
//!   `depth/<name>.npy` (float32 H x W, 0 = no depth), `confidence/<name>.png` (8-bit,
//!   255 x sigmoid(logit)), at the maps' resolution;
//! - `cameras.json`: per frame the image, intrinsics and camera-to-world pose (OpenCV axes);
//! - `transforms.json`: the same cameras in nerfstudio's format (OpenGL axes, `nerfstudio.rs`);
//! - `preview.png`: the cloud rendered from a few cameras;
//! - `fused.ply` (with `fuse_voxel`): the cloud merged on a voxel grid (`fuse.rs`).
//!
//! Long sequences: `sample` with `strategy: chunks` and `align: chunks` here chain the windows
//! into one world by a Sim3 on their shared frames (`frames.rs`). `gauge: first_camera` puts the
//! first camera at the origin. Output table `frames`: one row per exported frame. One part per
//! scene; within a scene, samples stream through one at a time (`scene.rs`), so memory does
//! not grow with the scene's length.

pub mod chain;
pub mod frames;
pub mod fuse;
pub mod nerfstudio;
pub mod preview;
pub mod scene;

use pipeline::stage::Context as _;
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, RecordBatch, StringArray, UInt32Array, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use pipeline::dataset::Table;
use pipeline::stage::{
    InputSlot, OutputDecl, ParamError, PartOutput, Stage, StageContext, StageError, StageResult,
    TypedStage,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::io::image::{encode_png, PngPixels};
use crate::io::names::scene_folder;
use crate::io::npz::NpyArray;
use crate::tables::columns::pose_column;
use crate::tables::manifest::Intrinsics;
use crate::tables::masks::{self, ViewMask};
use crate::tables::views::{self, TeacherView};
pub use frames::{Align, CamToWorld, Frame, FrameInfo};

/// Where the world frame's origin goes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Gauge {
    /// Keep the teacher's world (ground truth: the dataset's).
    #[default]
    None,
    /// The first frame's camera is the origin with identity rotation.
    FirstCamera,
}

fn d_conf() -> f32 {
    0.1
}
fn d_points3d() -> usize {
    100_000
}
fn d_one() -> usize {
    1
}
fn d_tiles() -> usize {
    4
}
fn d_tile_w() -> u32 {
    320
}
fn d_true() -> bool {
    true
}

/// Params of `export`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ExportParams {
    /// `none` (samples share one world; a frame seen twice keeps its first prediction) or
    /// `chunks` (chain samples by a Sim3 on their shared frames: `sample` `strategy: chunks`).
    /// Default `none`.
    #[serde(default = "d_align")]
    pub align: Align,
    /// `none` or `first_camera` (the first frame becomes the origin). Default `none`.
    #[serde(default)]
    pub gauge: Gauge,
    /// Keep pixels with sigmoid(conf) above this when there is no `masks` input. Default 0.1.
    #[serde(default = "d_conf")]
    pub conf_threshold: f32,
    /// Points in COLMAP's `points3D.txt` (a regular subsample of the cloud). Default 100000.
    #[serde(default = "d_points3d")]
    pub max_points3d: usize,
    /// Every k-th kept pixel of each view goes into `points.ply`. Default 1 (all).
    #[serde(default = "d_one")]
    pub ply_stride: usize,
    /// Write `depth/` and `confidence/` maps. Default true.
    #[serde(default = "d_true")]
    pub depth_maps: bool,
    /// Tiles in `preview.png` (0: no preview). Default 4.
    #[serde(default = "d_tiles")]
    pub preview_tiles: usize,
    /// Width of one preview tile in pixels. Default 320.
    #[serde(default = "d_tile_w")]
    pub preview_width: u32,
    /// Also write `fused.ply`: the cloud merged on a voxel grid (one point per occupied voxel:
    /// mean position and colour, highest confidence), the voxel edge being this fraction of
    /// the scene's first frame's median depth (e.g. 0.005). Default 0: no fused cloud.
    #[serde(default)]
    pub fuse_voxel: f64,
}

fn d_align() -> Align {
    Align::None
}

/// A chain link whose median relative residual is above this (5% of depth) is reported: the
/// two chunks' predictions of their shared frames disagree more than a teacher's depth error.
pub const DISAGREEING_LINK: f64 = 0.05;

pub struct Export {
    p: ExportParams,
    /// The scene index of the teacher table last planned on, by its content hash: `plan`
    /// reads it and every part uses it, so it is read once per run.
    index: Cached<SceneIndex>,
    /// The `filter` masks when they do not come part by part beside the views (read whole,
    /// once per run), by content hash.
    masks_whole: Cached<HashMap<(String, u32), ViewMask>>,
}

impl TypedStage for Export {
    const KIND: &'static str = "export";
    const VERSION: u32 = 2;
    const DOC: &'static str = "Predictions as files the field reads, per scene: points.ply, a COLMAP text model (sparse/0), nerfstudio's transforms.json, depth PNG/.npy and confidence PNG per view, cameras.json (camera-to-world, OpenCV) and preview.png; chains `chunks` samples by a robust Sim3.";
    const INPUTS: &'static [InputSlot] = &[
        InputSlot {
            name: "teacher",
            required: true,
            doc: "a `teacher` stage's views (any model)",
        },
        InputSlot {
            name: "masks",
            required: false,
            doc: "its `filter` stage: the pixels to keep (else `conf_threshold`)",
        },
    ];
    type Params = ExportParams;
    fn new(p: ExportParams) -> Result<Self, ParamError> {
        let bad = |k: &str, m: &str| {
            Err(ParamError {
                path: vec![k.into()],
                msg: m.into(),
            })
        };
        if p.ply_stride == 0 {
            return bad("ply_stride", "must be at least 1");
        }
        if !(0.0..1.0).contains(&p.conf_threshold) {
            return bad("conf_threshold", "must be in [0, 1)");
        }
        if p.preview_tiles > 16 {
            return bad("preview_tiles", "at most 16");
        }
        if !(p.fuse_voxel.is_finite() && (0.0..=1.0).contains(&p.fuse_voxel)) {
            return bad("fuse_voxel", "must be in [0, 1] (a fraction of the first frame's median depth; 0: no fused cloud)");
        }
        Ok(Export {
            p,
            index: Default::default(),
            masks_whole: Default::default(),
        })
    }
}

pub fn frames_schema() -> SchemaRef {
    let f = |n: &str, t: DataType| Field::new(n, t, false);
    Arc::new(Schema::new(vec![
        f("dataset", DataType::Utf8),
        f("scene", DataType::Utf8),
        f("folder", DataType::Utf8),
        f("image", DataType::Utf8),
        f("name", DataType::Utf8),
        f("frame", DataType::UInt32),
        f("sample_id", DataType::Utf8),
        f("view", DataType::UInt32),
        f("width", DataType::UInt32),
        f("height", DataType::UInt32),
        f("image_width", DataType::UInt32),
        f("image_height", DataType::UInt32),
        f("fx", DataType::Float64),
        f("fy", DataType::Float64),
        f("cx", DataType::Float64),
        f("cy", DataType::Float64),
        f("pose", crate::tables::columns::pose_type()),
        f("points", DataType::UInt64),
        f("valid_fraction", DataType::Float64),
        f("chain_scale", DataType::Float64),
        Field::new("chain_residual", DataType::Float64, true),
    ]))
}

/// One exported frame's row.
struct FrameRow {
    dataset: String,
    scene: String,
    folder: String,
    frame: frames::Placed,
}

impl Stage for Export {
    fn outputs(&self) -> Vec<OutputDecl> {
        vec![OutputDecl::new("frames", "one row per exported frame: image, fitted intrinsics, camera-to-world pose, output folder")]
    }
    fn plan(&self, ctx: &StageContext) -> StageResult<usize> {
        // One part per scene: a killed export resumes at the scene it was on, and `--shard`
        // shares scenes out. Within a scene, samples stream through one at a time (`scene.rs`).
        Ok(self.scene_index(ctx)?.0.len().max(1))
    }
    /// A scene's part reads the teacher parts holding its samples (teacher parts never span
    /// scenes, so that is the scene's views), the matching mask parts, and its images (colours).
    fn part_inputs(
        &self,
        ctx: &StageContext,
        _n: usize,
    ) -> StageResult<Option<Vec<pipeline::stage::PartInput>>> {
        let index = self.scene_index(ctx)?;
        let teacher = ctx.dataset("teacher")?;
        let masks = if ctx.inputs.contains_key("masks") {
            Some(ctx.dataset("masks")?)
        } else {
            None
        };
        let by_part = masks.filter(|m| m.num_parts() == teacher.num_parts());
        let whole = match (masks, by_part) {
            (Some(_), None) => Some(ctx.input_content("masks")?),
            _ => None,
        };
        if index.0.is_empty() {
            return Ok(Some(vec![pipeline::stage::PartInput {
                digest: "no views".into(),
                label: "no views".into(),
            }]));
        }
        Ok(Some(
            index
                .0
                .iter()
                .map(|sc| {
                    let label = format!("scene {}/{}", sc.dataset, sc.scene);
                    let mut d = pipeline::fingerprint::Digest::new();
                    d.field("scene", &label);
                    let parts: std::collections::BTreeSet<usize> = sc
                        .samples
                        .iter()
                        .flat_map(|(_, p)| p.iter().copied())
                        .collect();
                    for p in parts {
                        d.field(
                            "teacher",
                            teacher
                                .record
                                .parts
                                .get(p)
                                .map_or("", |f| f.blake3.as_str()),
                        );
                        if let Some(m) = by_part {
                            d.field(
                                "masks",
                                m.record.parts.get(p).map_or("", |f| f.blake3.as_str()),
                            );
                        }
                    }
                    if let Some(w) = &whole {
                        d.field("masks", w);
                    }
                    crate::filedeps::digest(
                        &mut d,
                        "image",
                        sc.images.iter().map(|(p, _)| p.as_str()),
                    );
                    pipeline::stage::PartInput {
                        digest: d.finish(),
                        label,
                    }
                })
                .collect(),
        ))
    }
    fn run_part(&self, ctx: &StageContext, part: usize, _n: usize) -> StageResult<PartOutput> {
        let teacher = ctx.dataset("teacher")?;
        let masks_ds = if ctx.inputs.contains_key("masks") {
            Some(ctx.dataset("masks")?)
        } else {
            None
        };
        // Masks come part by part beside the views (filter writes part i from teacher part i);
        // any other layout is read whole.
        let masks_whole = match masks_ds {
            Some(m) if m.num_parts() != teacher.num_parts() => Some(self.whole_masks(m)?),
            _ => None,
        };
        let index = self.scene_index(ctx)?;
        let mut out = PartOutput::default();
        let Some(sc) = index.0.get(part) else {
            // A teacher table with no views: one empty part.
            out.tables.insert("frames".into(), frames_table(&[])?);
            out.summary = json!({"scenes": [], "frames": 0, "notes": []});
            return Ok(out);
        };
        let mut parts = PartCache {
            teacher,
            masks: if masks_whole.is_none() {
                masks_ds
            } else {
                None
            },
            at: None,
        };
        let label = format!("{}/{}", sc.dataset, sc.scene);
        let in_scene = |e: String| StageError::new(format!("scene `{label}`: {e}"));
        let folder = scene_folder(&sc.dataset, &sc.scene);
        let bar = ctx.bar(sc.views, "views");
        let mut writer = scene::SceneWriter::new(
            ctx,
            &self.p,
            label.clone(),
            folder.clone(),
            file_names(&sc.images),
        )
        .map_err(in_scene)?;
        let mut chain = frames::Chainer::new(self.p.align, self.p.conf_threshold);
        let mut notes = Vec::new();
        for (sample_id, in_parts) in &sc.samples {
            let (views, masks) = parts.take(sample_id, in_parts, masks_whole.as_deref())?;
            let n = views.len() as u64;
            let placed = chain.place(views, &masks).map_err(in_scene)?;
            if let Some(r) = placed
                .first()
                .and_then(|f| f.info.chain_residual)
                .filter(|r| *r > DISAGREEING_LINK)
            {
                notes.push(format!(
                    "`{label}`: sample `{sample_id}` chains onto the frames before it with a median residual of {:.1}% of depth: the two predictions of the shared frames disagree (a failed chunk, or too little overlap), so the cameras after it may be off",
                    100.0 * r
                ));
            }
            writer.add(placed).map_err(in_scene)?;
            bar.inc(n);
        }
        let done = writer.finish().map_err(in_scene)?;
        bar.finish_and_clear();
        notes.extend(done.note);
        for n in &notes {
            tracing::warn!("export: {n}");
        }
        out.stored = done.stored;
        let rows: Vec<FrameRow> = done
            .frames
            .into_iter()
            .map(|frame| FrameRow {
                dataset: sc.dataset.clone(),
                scene: sc.scene.clone(),
                folder: folder.clone(),
                frame,
            })
            .collect();
        out.tables.insert("frames".into(), frames_table(&rows)?);
        out.summary = json!({
            "scenes": [{"dataset": sc.dataset, "scene": sc.scene, "folder": folder, "frames": rows.len(), "points": done.points, "fused_points": done.fused_points}],
            "frames": rows.len(),
            "notes": notes,
        });
        Ok(out)
    }
    fn finish(
        &self,
        _ctx: &StageContext,
        parts: &[serde_json::Value],
    ) -> StageResult<(Vec<(String, bytes::Bytes)>, serde_json::Value)> {
        // The parts' scenes, frame counts and notes, in scene order.
        let list = |k: &str| -> Vec<serde_json::Value> {
            parts
                .iter()
                .flat_map(|p| p[k].as_array().cloned().unwrap_or_default())
                .collect()
        };
        let frames: u64 = parts.iter().filter_map(|p| p["frames"].as_u64()).sum();
        let mut p = json!({"scenes": list("scenes"), "frames": frames, "notes": list("notes")});
        // What `ott3r run` prints at the end (the first scenes' main files).
        let see: Vec<String> = p["scenes"]
            .as_array()
            .map(|v| {
                v.iter()
                    .take(3)
                    .filter_map(|s| s["folder"].as_str())
                    .flat_map(|f| {
                        let mut v = vec![format!("{f}/points.ply"), format!("{f}/sparse/0")];
                        if self.p.preview_tiles > 0 {
                            v.push(format!("{f}/preview.png"));
                        }
                        v
                    })
                    .collect()
            })
            .unwrap_or_default();
        p["see"] = json!(see);
        let index =
            serde_json::to_vec_pretty(&p["scenes"]).map_err(|e| StageError::new(e.to_string()))?;
        Ok((vec![("scenes.json".into(), index.into())], p))
    }
}

/// A value derived from one input dataset, kept for the run by the dataset's content hash.
type Cached<T> = std::sync::Mutex<Option<(String, Arc<T>)>>;

/// The cached value when `content` matches, else `load`'s, cached.
fn cached<T>(
    slot: &Cached<T>,
    content: &str,
    load: impl FnOnce() -> StageResult<T>,
) -> StageResult<Arc<T>> {
    let mut slot = slot.lock().expect("export cache lock");
    if let Some((_, v)) = slot.as_ref().filter(|(c, _)| c == content) {
        return Ok(v.clone());
    }
    let v = Arc::new(load()?);
    *slot = Some((content.to_string(), v.clone()));
    Ok(v)
}

impl Export {
    fn scene_index(&self, ctx: &StageContext) -> StageResult<Arc<SceneIndex>> {
        let teacher = ctx.dataset("teacher")?;
        cached(&self.index, &teacher.record.content, || {
            SceneIndex::read(teacher)
        })
    }

    fn whole_masks(
        &self,
        masks: &pipeline::dataset::Dataset,
    ) -> StageResult<Arc<HashMap<(String, u32), ViewMask>>> {
        cached(&self.masks_whole, &masks.record.content, || {
            Ok(index_masks(masks::from_table(&masks.read_all()?)?))
        })
    }
}

fn index_masks(m: Vec<ViewMask>) -> HashMap<(String, u32), ViewMask> {
    m.into_iter()
        .map(|m| ((m.sample_id.clone(), m.view), m))
        .collect()
}

/// The scenes of a teacher table, read from its small columns only: per scene (in order of
/// first appearance) its samples in the order the chain places them, with the parts that hold
/// each, and its distinct images with their frame index.
struct SceneIndex(Vec<IndexedScene>);

struct IndexedScene {
    dataset: String,
    scene: String,
    samples: Vec<(String, Vec<usize>)>,
    images: Vec<(String, u32)>,
    /// Teacher rows (views) of the scene.
    views: u64,
}

impl SceneIndex {
    fn read(teacher: &pipeline::dataset::Dataset) -> StageResult<SceneIndex> {
        use crate::tables::columns::col;
        use arrow::array::{StringArray, UInt32Array};
        struct Acc {
            dataset: String,
            scene: String,
            frames: Vec<(String, u32)>,
            parts: HashMap<String, Vec<usize>>,
            images: HashMap<String, u32>,
        }
        let mut scenes: Vec<Acc> = Vec::new();
        let mut at: HashMap<(String, String), usize> = HashMap::new();
        for part in 0..teacher.num_parts() {
            let t = teacher
                .read_part_columns(part, &["sample_id", "dataset", "scene", "image", "frame"])?;
            for b in &t.batches {
                let what = teacher.name();
                let s = |n: &str| col::<StringArray>(b, n, &what);
                let (ids, ds, sc, im) = (s("sample_id")?, s("dataset")?, s("scene")?, s("image")?);
                let fr = col::<UInt32Array>(b, "frame", &what)?;
                for r in 0..b.num_rows() {
                    let key = (ds.value(r).to_string(), sc.value(r).to_string());
                    let k = *at.entry(key.clone()).or_insert_with(|| {
                        scenes.push(Acc {
                            dataset: key.0,
                            scene: key.1,
                            frames: Vec::new(),
                            parts: HashMap::new(),
                            images: HashMap::new(),
                        });
                        scenes.len() - 1
                    });
                    let a = &mut scenes[k];
                    let id = ids.value(r);
                    a.frames.push((id.to_string(), fr.value(r)));
                    let ps = a.parts.entry(id.to_string()).or_default();
                    if ps.last() != Some(&part) {
                        ps.push(part);
                    }
                    a.images
                        .entry(im.value(r).to_string())
                        .or_insert(fr.value(r));
                }
            }
        }
        Ok(SceneIndex(
            scenes
                .into_iter()
                .map(|mut a| {
                    let order =
                        frames::sample_order(a.frames.iter().map(|(id, f)| (id.as_str(), *f)));
                    let samples = order
                        .into_iter()
                        .map(|id| {
                            let p = a.parts.remove(&id).unwrap_or_default();
                            (id, p)
                        })
                        .collect();
                    let mut images: Vec<(String, u32)> = a.images.into_iter().collect();
                    images.sort_by(|x, y| (x.1, &x.0).cmp(&(y.1, &y.0)));
                    IndexedScene {
                        dataset: a.dataset,
                        scene: a.scene,
                        samples,
                        images,
                        views: a.frames.len() as u64,
                    }
                })
                .collect(),
        ))
    }
}

/// The teacher part (and its masks) that the samples being placed come from: parts are read
/// once each when the samples come in the teacher's order, as `sample` writes them.
struct PartCache<'a> {
    teacher: &'a pipeline::dataset::Dataset,
    /// The `filter` stage's masks when they come part by part beside the views.
    masks: Option<&'a pipeline::dataset::Dataset>,
    at: Option<(
        usize,
        HashMap<String, Vec<TeacherView>>,
        HashMap<(String, u32), ViewMask>,
    )>,
}

impl PartCache<'_> {
    /// The views of `sample_id` (held in `parts`) and their masks.
    fn take(
        &mut self,
        sample_id: &str,
        parts: &[usize],
        whole: Option<&HashMap<(String, u32), ViewMask>>,
    ) -> StageResult<(Vec<TeacherView>, HashMap<(String, u32), ViewMask>)> {
        let mut views = Vec::new();
        let mut masks = HashMap::new();
        for &p in parts {
            if self.at.as_ref().map(|a| a.0) != Some(p) {
                let mut by: HashMap<String, Vec<TeacherView>> = HashMap::new();
                for v in views::from_table(&self.teacher.read_part(p)?)? {
                    by.entry(v.sample_id.clone()).or_default().push(v);
                }
                let m = match self.masks {
                    Some(d) => index_masks(masks::from_table(&d.read_part(p)?)?),
                    None => HashMap::new(),
                };
                self.at = Some((p, by, m));
            }
            let (_, by, m) = self.at.as_mut().expect("just loaded");
            let vs = by.remove(sample_id).unwrap_or_default();
            for v in &vs {
                let key = (v.sample_id.clone(), v.view);
                if let Some(mask) = whole.map_or_else(|| m.remove(&key), |w| w.get(&key).cloned()) {
                    masks.insert(key, mask);
                }
            }
            views.extend(vs);
        }
        Ok((views, masks))
    }
}

/// Depth (PNG mm + `.npy`) and confidence PNG of one frame, at the maps' resolution.
fn depth_files(
    f: &Frame,
    depth_stem: &str,
    conf_path: &str,
) -> Result<Vec<(String, bytes::Bytes)>, String> {
    let (w, h) = (f.info.width, f.info.height);
    let z: Vec<f32> = f
        .local_points
        .iter()
        .zip(&f.mask)
        .map(|(p, &m)| if m { p[2] } else { 0.0 })
        .collect();
    let mm: Vec<u16> = z.iter().map(|&d| depth_to_mm(d)).collect();
    let conf: Vec<u8> = f
        .conf
        .iter()
        .map(|&c| (c.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    let npy = NpyArray::f32("depth", &[h as usize, w as usize], &z).to_npy();
    Ok(vec![
        (
            format!("{depth_stem}.png"),
            encode_png(w, h, PngPixels::Gray16(&mm))?.into(),
        ),
        (format!("{depth_stem}.npy"), npy.into()),
        (
            conf_path.to_string(),
            encode_png(w, h, PngPixels::Gray8(&conf))?.into(),
        ),
    ])
}

/// Depth in the model's unit -> 16-bit millimetres (x 1000, rounded); 0 where there is no
/// depth or it does not fit (beyond 65.535 units), as TUM, ScanNet and most tools read it.
pub fn depth_to_mm(d: f32) -> u16 {
    let mm = (f64::from(d) * 1000.0).round();
    if d > 0.0 && (1.0..=65535.0).contains(&mm) {
        mm as u16
    } else {
        0
    }
}

/// Pinhole intrinsics fitted to a frame's kept pixels, at the maps' resolution (pixel centres
/// at integer coordinates): least squares of `u` on `x / z` (and `v` on `y / z`), i.e.
/// `fx = cov(x/z, u) / var(x/z)`, `cx = mean u - fx mean(x/z)`. None with too few pixels.
/// `masked: false` fits every pixel with positive depth (for views the filter emptied).
pub fn fit_pinhole(f: &Frame, masked: bool) -> Option<Intrinsics> {
    let w = f.info.width as usize;
    let (mut n, mut sx, mut su, mut sxx, mut sxu) = (0.0f64, 0.0, 0.0, 0.0, 0.0);
    let (mut sy, mut sv, mut syy, mut syv) = (0.0f64, 0.0, 0.0, 0.0);
    for (i, p) in f.local_points.iter().enumerate() {
        if (masked && !f.mask[i]) || p[2] <= 0.0 {
            continue;
        }
        let (x, y) = (
            f64::from(p[0]) / f64::from(p[2]),
            f64::from(p[1]) / f64::from(p[2]),
        );
        let (u, v) = ((i % w) as f64, (i / w) as f64);
        n += 1.0;
        sx += x;
        su += u;
        sxx += x * x;
        sxu += x * u;
        sy += y;
        sv += v;
        syy += y * y;
        syv += y * v;
    }
    let (vx, vy) = (sxx - sx * sx / n, syy - sy * sy / n);
    if n < 2.0 || vx <= 1e-12 * n || vy <= 1e-12 * n {
        return None;
    }
    let fx = (sxu - sx * su / n) / vx;
    let fy = (syv - sy * sv / n) / vy;
    Some(Intrinsics {
        fx,
        fy,
        cx: (su - fx * sx) / n,
        cy: (sv - fy * sy) / n,
    })
}

/// Per-image file names: the image's file stem, or `<frame>_<stem>` for all when stems repeat
/// within the scene. `images` are the scene's distinct images with their frame index.
fn file_names(images: &[(String, u32)]) -> HashMap<String, String> {
    let stem = |image: &str| -> String {
        let s = Path::new(image)
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("frame");
        scene_folder("", s)
    };
    let stems: Vec<String> = images.iter().map(|(im, _)| stem(im)).collect();
    let unique = stems.iter().collect::<std::collections::HashSet<_>>().len() == stems.len();
    images
        .iter()
        .zip(stems)
        .map(|((im, frame), s)| {
            (
                im.clone(),
                if unique { s } else { format!("{frame:06}_{s}") },
            )
        })
        .collect()
}

/// The deepest folder holding every image (`/` separated; empty when none is shared).
fn common_parent<'a>(paths: impl Iterator<Item = &'a str>) -> String {
    let mut common: Option<Vec<&str>> = None;
    for p in paths {
        let dir: Vec<&str> = p
            .rsplit_once('/')
            .map(|(d, _)| d.split('/').collect())
            .unwrap_or_default();
        common = Some(match common {
            None => dir,
            Some(c) => c
                .iter()
                .zip(&dir)
                .take_while(|(a, b)| a == b)
                .map(|(a, _)| *a)
                .collect(),
        });
    }
    common.unwrap_or_default().join("/")
}

/// An image path relative to `parent` (COLMAP's NAME, relative to the image folder).
fn relative_name(image: &str, parent: &str) -> String {
    if parent.is_empty() {
        return image.trim_start_matches('/').to_string();
    }
    image
        .strip_prefix(parent)
        .map(|s| s.trim_start_matches('/').to_string())
        .unwrap_or_else(|| image.to_string())
}

fn frames_table(rows: &[FrameRow]) -> StageResult<Table> {
    let s = |f: &dyn Fn(&FrameRow) -> &str| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(rows.iter().map(f)))
    };
    let u = |f: &dyn Fn(&FrameRow) -> u32| -> ArrayRef {
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(f)))
    };
    let d = |f: &dyn Fn(&FrameRow) -> f64| -> ArrayRef {
        Arc::new(Float64Array::from_iter_values(rows.iter().map(f)))
    };
    fn i(r: &FrameRow) -> &FrameInfo {
        &r.frame.info
    }
    let cols: Vec<ArrayRef> = vec![
        s(&|r| &r.dataset),
        s(&|r| &r.scene),
        s(&|r| &r.folder),
        s(&|r| &i(r).image),
        s(&|r| &r.frame.name),
        u(&|r| i(r).frame),
        s(&|r| &i(r).sample_id),
        u(&|r| i(r).view),
        u(&|r| i(r).width),
        u(&|r| i(r).height),
        u(&|r| i(r).image_width),
        u(&|r| i(r).image_height),
        d(&|r| r.frame.k.fx),
        d(&|r| r.frame.k.fy),
        d(&|r| r.frame.k.cx),
        d(&|r| r.frame.k.cy),
        pose_column(rows.iter().map(|r| i(r).pose.to_pose())),
        Arc::new(UInt64Array::from_iter_values(
            rows.iter().map(|r| r.frame.points),
        )),
        d(&|r| r.frame.points as f64 / i(r).pixels().max(1) as f64),
        d(&|r| i(r).chain_scale),
        Arc::new(Float64Array::from(
            rows.iter().map(|r| i(r).chain_residual).collect::<Vec<_>>(),
        )),
    ];
    let b = RecordBatch::try_new(frames_schema(), cols).context("export frames table")?;
    Ok(Table::from_batch(b))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_in_millimetres_rounds_and_zeroes_what_does_not_fit() {
        assert_eq!(depth_to_mm(1.2345), 1235);
        assert_eq!(depth_to_mm(0.0), 0);
        assert_eq!(depth_to_mm(-1.0), 0);
        assert_eq!(depth_to_mm(65.535), 65535);
        assert_eq!(depth_to_mm(70.0), 0);
        assert_eq!(depth_to_mm(0.0004), 0);
    }

    #[test]
    fn folders_and_names_are_safe_and_unique() {
        assert_eq!(
            scene_folder("7scenes", "chess/seq-01"),
            "7scenes/chess/seq-01"
        );
        assert_eq!(scene_folder("my data", "_x"), "my_data/s_x");
        assert_eq!(
            common_parent(["/a/b/c/1.png", "/a/b/d/2.png"].into_iter()),
            "/a/b"
        );
        assert_eq!(relative_name("/a/b/c/1.png", "/a/b"), "c/1.png");
        assert_eq!(relative_name("1.png", ""), "1.png");
    }

    #[test]
    fn pinhole_fit_recovers_the_intrinsics_of_an_exact_pinhole() {
        let (w, h) = (40u32, 30u32);
        let (fx, fy, cx, cy) = (35.0, 33.0, 19.0, 14.2);
        let mut pts = Vec::new();
        for r in 0..h {
            for u in 0..w {
                let z = 1.0 + 0.01 * (u + r) as f64;
                pts.push([
                    ((u as f64 - cx) / fx * z) as f32,
                    ((r as f64 - cy) / fy * z) as f32,
                    z as f32,
                ]);
            }
        }
        let f = Frame {
            info: FrameInfo {
                image: "a.png".into(),
                frame: 0,
                sample_id: "s".into(),
                view: 0,
                width: w,
                height: h,
                image_width: w,
                image_height: h,
                pose: CamToWorld {
                    rotation: nalgebra::Matrix3::identity(),
                    translation: nalgebra::Vector3::zeros(),
                },
                chain_scale: 1.0,
                chain_residual: None,
            },
            local_points: pts,
            conf: vec![1.0; (w * h) as usize],
            mask: vec![true; (w * h) as usize],
        };
        let k = fit_pinhole(&f, true).unwrap();
        for (a, b) in [(k.fx, fx), (k.fy, fy), (k.cx, cx), (k.cy, cy)] {
            assert!((a - b).abs() < 1e-3, "{k:?}");
        }
    }
}
