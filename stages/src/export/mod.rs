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
//! - `preview.png`: the cloud rendered from a few cameras.
//!
//! Long sequences: `sample` with `strategy: chunks` and `align: chunks` here chain the windows
//! into one world by a Sim3 on their shared frames (`frames.rs`). `gauge: first_camera` puts the
//! first camera at the origin. Output table `frames`: one row per exported frame.

pub mod colmap;
pub mod frames;
pub mod preview;

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, RecordBatch, StringArray, UInt32Array, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use pipeline::dataset::Table;
use pipeline::stage::{InputSlot, OutputDecl, ParamError, PartOutput, Stage, StageContext, StageError, StageResult, TypedStage};
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::columns::pose_column;
use crate::filter::{self, ViewMask};
use crate::imageio::{decode_rgb, encode_png, PngPixels};
use crate::manifest::Intrinsics;
use crate::npz::NpyArray;
use crate::views::{self, TeacherView};
pub use frames::{Align, CamToWorld, Frame};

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
}

fn d_align() -> Align {
    Align::None
}

pub struct Export {
    p: ExportParams,
}

impl TypedStage for Export {
    const KIND: &'static str = "export";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Predictions as files the field reads, per scene: points.ply, a COLMAP text model (sparse/0), depth PNG/.npy and confidence PNG per view, cameras.json (camera-to-world, OpenCV) and preview.png; chains `chunks` samples by Sim3.";
    const INPUTS: &'static [InputSlot] = &[
        InputSlot { name: "teacher", required: true, doc: "a `teacher` stage's views (any model)" },
        InputSlot { name: "masks", required: false, doc: "its `filter` stage: the pixels to keep (else `conf_threshold`)" },
    ];
    type Params = ExportParams;
    fn new(p: ExportParams) -> Result<Self, ParamError> {
        let bad = |k: &str, m: &str| Err(ParamError { path: vec![k.into()], msg: m.into() });
        if p.ply_stride == 0 {
            return bad("ply_stride", "must be at least 1");
        }
        if !(0.0..1.0).contains(&p.conf_threshold) {
            return bad("conf_threshold", "must be in [0, 1)");
        }
        if p.preview_tiles > 16 {
            return bad("preview_tiles", "at most 16");
        }
        Ok(Export { p })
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
        f("pose", crate::columns::pose_type()),
        f("points", DataType::UInt64),
        f("valid_fraction", DataType::Float64),
        f("chain_scale", DataType::Float64),
    ]))
}

/// One exported frame's row.
struct FrameRow {
    dataset: String,
    scene: String,
    folder: String,
    name: String,
    frame: Frame,
    k: Intrinsics,
    points: u64,
}

impl Stage for Export {
    fn outputs(&self) -> Vec<OutputDecl> {
        vec![OutputDecl::new("frames", "one row per exported frame: image, fitted intrinsics, camera-to-world pose, output folder")]
    }
    fn plan(&self, _ctx: &StageContext) -> StageResult<usize> {
        // One part: scenes stream through in the teacher's order, one scene in memory at a time.
        Ok(1)
    }
    fn run_part(&self, ctx: &StageContext, _part: usize, _n: usize) -> StageResult<PartOutput> {
        let teacher = ctx.dataset("teacher")?;
        let masks_ds = if ctx.inputs.contains_key("masks") { Some(ctx.dataset("masks")?) } else { None };
        // Masks come part by part beside the views (filter writes part i from teacher part i);
        // any other layout is read whole.
        let masks_whole: Option<HashMap<(String, u32), ViewMask>> = match &masks_ds {
            Some(m) if m.num_parts() != teacher.num_parts() => Some(index_masks(filter::from_table(&m.read_all()?)?)),
            _ => None,
        };
        let mut out = PartOutput::default();
        let mut rows: Vec<FrameRow> = Vec::new();
        let mut pending: Vec<TeacherView> = Vec::new();
        let mut masks: HashMap<(String, u32), ViewMask> = HashMap::new();
        let mut folders: Vec<serde_json::Value> = Vec::new();
        let mut notes: Vec<String> = Vec::new();
        let bar = ctx.bar(teacher.num_rows(), "views");
        let mut flush = |pending: &mut Vec<TeacherView>, masks: &HashMap<(String, u32), ViewMask>, out: &mut PartOutput, rows: &mut Vec<FrameRow>| -> StageResult<()> {
            if pending.is_empty() {
                return Ok(());
            }
            let vs = std::mem::take(pending);
            let (dataset, scene) = (vs[0].dataset.clone(), vs[0].scene.clone());
            let n = vs.len() as u64;
            let m = masks_whole.as_ref().unwrap_or(masks);
            let scene_out = self.export_scene(vs, m).map_err(|e| StageError::new(format!("scene `{dataset}/{scene}`: {e}")))?;
            bar.inc(n);
            folders.push(json!({"dataset": dataset, "scene": scene, "folder": scene_out.folder, "frames": scene_out.rows.len(), "points": scene_out.points}));
            if let Some(note) = scene_out.note {
                notes.push(note);
            }
            out.artifacts.extend(scene_out.files);
            rows.extend(scene_out.rows);
            Ok(())
        };
        for i in 0..teacher.num_parts() {
            let vs = views::from_table(&teacher.read_part(i)?)?;
            if masks_whole.is_none() {
                if let Some(m) = &masks_ds {
                    masks.extend(index_masks(filter::from_table(&m.read_part(i)?)?));
                }
            }
            for v in vs {
                if pending.last().is_some_and(|p| (&p.dataset, &p.scene) != (&v.dataset, &v.scene)) {
                    flush(&mut pending, &masks, &mut out, &mut rows)?;
                    let prefix = format!("{}/{}/", v.dataset, v.scene);
                    masks.retain(|(id, _), _| id.starts_with(&prefix));
                }
                pending.push(v);
            }
        }
        flush(&mut pending, &masks, &mut out, &mut rows)?;
        bar.finish_and_clear();
        let seen: std::collections::HashSet<(&str, &str)> = rows.iter().map(|r| (r.dataset.as_str(), r.scene.as_str())).collect();
        if seen.len() != folders.len() {
            return Err(StageError::new("the teacher's views of one scene are not contiguous (they must come in scene order, as `sample` writes them)"));
        }
        out.tables.insert("frames".into(), frames_table(&rows)?);
        out.summary = json!({"scenes": folders, "frames": rows.len(), "notes": notes});
        Ok(out)
    }
    fn finish(&self, _ctx: &StageContext, parts: &[serde_json::Value]) -> StageResult<(Vec<(String, bytes::Bytes)>, serde_json::Value)> {
        let mut p = parts.first().cloned().unwrap_or_default();
        // What `ott3r run` prints at the end (the first scenes' main files).
        let see: Vec<String> = p["scenes"]
            .as_array()
            .map(|v| v.iter().take(3).filter_map(|s| s["folder"].as_str()).flat_map(|f| {
                        let mut v = vec![format!("{f}/points.ply"), format!("{f}/sparse/0")];
                        if self.p.preview_tiles > 0 {
                            v.push(format!("{f}/preview.png"));
                        }
                        v
                    })
                    .collect())
            .unwrap_or_default();
        p["see"] = json!(see);
        let index = serde_json::to_vec_pretty(&p["scenes"]).map_err(|e| StageError::new(e.to_string()))?;
        Ok((vec![("scenes.json".into(), index.into())], p))
    }
}

fn index_masks(m: Vec<ViewMask>) -> HashMap<(String, u32), ViewMask> {
    m.into_iter().map(|m| ((m.sample_id.clone(), m.view), m)).collect()
}

struct SceneOut {
    folder: String,
    files: Vec<(String, bytes::Bytes)>,
    rows: Vec<FrameRow>,
    points: u64,
    note: Option<String>,
}

impl Export {
    fn export_scene(&self, views: Vec<TeacherView>, masks: &HashMap<(String, u32), ViewMask>) -> Result<SceneOut, String> {
        let (dataset, scene) = (views[0].dataset.clone(), views[0].scene.clone());
        let folder = scene_folder(&dataset, &scene);
        let mut frames = frames::scene_frames(views, masks, self.p.conf_threshold, self.p.align)?;
        if self.p.gauge == Gauge::FirstCamera {
            frames::gauge_first_camera(&mut frames);
        }
        let names = file_names(&frames);
        let images: Vec<Result<crate::imageio::Rgb8, String>> = frames.par_iter().map(|f| decode_rgb(&f.image)).collect();
        let note = images.iter().find_map(|r| r.as_ref().err()).map(|e| format!("`{dataset}/{scene}`: colours are grey where images do not decode ({e})"));
        let color = |k: usize, i: usize| -> [u8; 3] {
            let f = &frames[k];
            match &images[k] {
                Ok(im) => im.nearest(i % f.width as usize, i / f.width as usize, f.width as usize, f.height as usize),
                Err(_) => [160, 160, 160],
            }
        };
        let intr: Vec<Intrinsics> = frames
            .iter()
            .map(|f| fit_pinhole(f, true).or_else(|| fit_pinhole(f, false)).ok_or_else(|| format!("frame `{}`: too few pixels with positive depth to fit intrinsics on", f.image)))
            .collect::<Result<_, _>>()?;

        // The fused cloud.
        let (mut xyz, mut rgb, mut conf) = (Vec::new(), Vec::new(), Vec::new());
        let mut per_frame = vec![0u64; frames.len()];
        for (k, f) in frames.iter().enumerate() {
            for (j, (i, p)) in f.world_points().enumerate() {
                per_frame[k] += 1;
                if j % self.p.ply_stride == 0 {
                    xyz.push(p);
                    rgb.push(color(k, i));
                    conf.push(f.conf[i]);
                }
            }
        }
        let mut files: Vec<(String, bytes::Bytes)> = Vec::new();
        let pts32: Vec<[f32; 3]> = xyz.iter().map(|p| p.map(|v| v as f32)).collect();
        files.push((format!("{folder}/points.ply"), crate::ply::write_ply(&pts32, Some(&rgb), &[("confidence", &conf)])?.into()));

        // COLMAP text model at the source images' resolution.
        let common = common_parent(frames.iter().map(|f| f.image.as_str()));
        let mut cams = Vec::new();
        let mut ims = Vec::new();
        for (f, k) in frames.iter().zip(&intr) {
            let (sx, sy) = (f.image_width as f64 / f.width as f64, f.image_height as f64 / f.height as f64);
            cams.push(colmap::ColmapCamera { width: f.image_width, height: f.image_height, fx: k.fx * sx, fy: k.fy * sy, cx: (k.cx + 0.5) * sx, cy: (k.cy + 0.5) * sy });
            let (r, t) = f.pose.inverse();
            ims.push(colmap::ColmapImage { name: relative_name(&f.image, &common), world_to_cam_rotation: r, world_to_cam_translation: t, points2d: Vec::new() });
        }
        let kept: u64 = per_frame.iter().sum();
        let mut pts3d = Vec::new();
        if self.p.max_points3d > 0 && kept > 0 {
            let step = (kept as usize).div_ceil(self.p.max_points3d).max(1);
            let mut j = 0usize;
            for (k, f) in frames.iter().enumerate() {
                let (sx, sy) = (f.image_width as f64 / f.width as f64, f.image_height as f64 / f.height as f64);
                for (i, p) in f.world_points() {
                    if j % step == 0 {
                        let (u, r) = ((i % f.width as usize) as f64, (i / f.width as usize) as f64);
                        let id = pts3d.len() as u64 + 1;
                        ims[k].points2d.push(((u + 0.5) * sx, (r + 0.5) * sy, id));
                        pts3d.push(colmap::ColmapPoint { xyz: p, rgb: color(k, i), track: vec![(k, ims[k].points2d.len() - 1)] });
                    }
                    j += 1;
                }
            }
        }
        files.push((format!("{folder}/sparse/0/cameras.txt"), colmap::cameras_txt(&cams).into_bytes().into()));
        files.push((format!("{folder}/sparse/0/images.txt"), colmap::images_txt(&ims).into_bytes().into()));
        files.push((format!("{folder}/sparse/0/points3D.txt"), colmap::points3d_txt(&pts3d).into_bytes().into()));

        // Per-view maps.
        if self.p.depth_maps {
            let maps: Vec<Vec<(String, bytes::Bytes)>> = frames
                .par_iter()
                .zip(&names)
                .map(|(f, name)| depth_files(f, &format!("{folder}/depth/{name}"), &format!("{folder}/confidence/{name}.png")))
                .collect::<Result<_, _>>()?;
            files.extend(maps.into_iter().flatten());
        }

        // cameras.json
        let cam_json: Vec<serde_json::Value> = frames
            .iter()
            .zip(&intr)
            .zip(&names)
            .map(|((f, k), name)| {
                json!({
                    "image": f.image, "name": name, "frame": f.frame, "sample_id": f.sample_id, "view": f.view,
                    "width": f.width, "height": f.height, "image_width": f.image_width, "image_height": f.image_height,
                    "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
                    "camera_to_world": f.pose.matrix(),
                    "chain_scale": f.chain_scale,
                })
            })
            .collect();
        let doc = json!({
            "convention": "camera_to_world maps OpenCV camera coordinates (x right, y down, z forward) to the world: x_world = R x_cam + t. intrinsics are at the maps' width x height with pixel centres at integer coordinates (u = fx x / z + cx); COLMAP's sparse/0 uses the images' resolution and centres at +0.5.",
            "frames": cam_json,
        });
        files.push((format!("{folder}/cameras.json"), serde_json::to_vec_pretty(&doc).map_err(|e| e.to_string())?.into()));

        if self.p.preview_tiles > 0 {
            // At most ~2M points: enough for a 320-pixel tile, and quick.
            let step = xyz.len().div_ceil(2_000_000).max(1);
            let (px, pc): (Vec<[f64; 3]>, Vec<[u8; 3]>) = xyz.iter().zip(&rgb).step_by(step).map(|(p, c)| (*p, *c)).unzip();
            let spec = preview::PreviewSpec { tiles: self.p.preview_tiles, tile_width: self.p.preview_width };
            files.push((format!("{folder}/preview.png"), preview::render(&px, &pc, &frames, &intr, &spec)?.into()));
        }

        let points = xyz.len() as u64;
        let note = match note {
            None if points == 0 => Some(format!("`{dataset}/{scene}`: no pixel is kept (the filter or `conf_threshold` dropped all): the cloud and points3D.txt are empty")),
            n => n,
        };
        if let Some(n) = &note {
            tracing::warn!("export: {n}");
        }
        let rows = frames
            .into_iter()
            .zip(intr)
            .zip(names)
            .zip(per_frame)
            .map(|(((frame, k), name), n)| FrameRow { dataset: dataset.clone(), scene: scene.clone(), folder: folder.clone(), name, frame, k, points: n })
            .collect();
        Ok(SceneOut { folder, files, rows, points, note })
    }
}

/// Depth (PNG mm + `.npy`) and confidence PNG of one frame, at the maps' resolution.
fn depth_files(f: &Frame, depth_stem: &str, conf_path: &str) -> Result<Vec<(String, bytes::Bytes)>, String> {
    let z: Vec<f32> = f.local_points.iter().zip(&f.mask).map(|(p, &m)| if m { p[2] } else { 0.0 }).collect();
    let mm: Vec<u16> = z.iter().map(|&d| depth_to_mm(d)).collect();
    let conf: Vec<u8> = f.conf.iter().map(|&c| (c.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    let npy = NpyArray::f32("depth", &[f.height as usize, f.width as usize], &z).to_npy();
    Ok(vec![
        (format!("{depth_stem}.png"), encode_png(f.width, f.height, PngPixels::Gray16(&mm))?.into()),
        (format!("{depth_stem}.npy"), npy.into()),
        (conf_path.to_string(), encode_png(f.width, f.height, PngPixels::Gray8(&conf))?.into()),
    ])
}

/// Depth in the model's unit -> 16-bit millimetres (x 1000, rounded); 0 where there is no
/// depth or it does not fit (beyond 65.535 units), as TUM, ScanNet and most tools read it.
pub fn depth_to_mm(d: f32) -> u16 {
    let mm = (f64::from(d) * 1000.0).round();
    if d > 0.0 && mm >= 1.0 && mm <= 65535.0 {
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
    let w = f.width as usize;
    let (mut n, mut sx, mut su, mut sxx, mut sxu) = (0.0f64, 0.0, 0.0, 0.0, 0.0);
    let (mut sy, mut sv, mut syy, mut syv) = (0.0f64, 0.0, 0.0, 0.0);
    for (i, p) in f.local_points.iter().enumerate() {
        if (masked && !f.mask[i]) || p[2] <= 0.0 {
            continue;
        }
        let (x, y) = (f64::from(p[0]) / f64::from(p[2]), f64::from(p[1]) / f64::from(p[2]));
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
    Some(Intrinsics { fx, fy, cx: (su - fx * sx) / n, cy: (sv - fy * sy) / n })
}

/// `<dataset>/<scene>` as a folder name: characters other than letters, digits, `.`, `-`, `_`
/// become `_`, and no segment starts with `_` or `.` (reserved by the engine, hidden on Unix).
pub fn scene_folder(dataset: &str, scene: &str) -> String {
    let seg = |s: &str| -> String {
        let t: String = s.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect();
        match t.chars().next() {
            None => "unnamed".into(),
            Some('_') | Some('.') => format!("s{t}"),
            _ => t,
        }
    };
    let parts: Vec<String> = dataset.split('/').chain(scene.split('/')).filter(|s| !s.is_empty()).map(seg).collect();
    parts.join("/")
}

/// Per-frame file names: the image's file stem, or `<frame>_<stem>` for all when stems repeat.
fn file_names(frames: &[Frame]) -> Vec<String> {
    let stem = |f: &Frame| -> String {
        let s = Path::new(&f.image).file_stem().and_then(|s| s.to_str()).unwrap_or("frame");
        scene_folder("", s)
    };
    let stems: Vec<String> = frames.iter().map(stem).collect();
    let unique = stems.iter().collect::<std::collections::HashSet<_>>().len() == stems.len();
    if unique {
        stems
    } else {
        frames.iter().zip(stems).map(|(f, s)| format!("{:06}_{s}", f.frame)).collect()
    }
}

/// The deepest folder holding every image (`/` separated; empty when none is shared).
fn common_parent<'a>(paths: impl Iterator<Item = &'a str>) -> String {
    let mut common: Option<Vec<&str>> = None;
    for p in paths {
        let dir: Vec<&str> = p.rsplit_once('/').map(|(d, _)| d.split('/').collect()).unwrap_or_default();
        common = Some(match common {
            None => dir,
            Some(c) => c.iter().zip(&dir).take_while(|(a, b)| a == b).map(|(a, _)| *a).collect(),
        });
    }
    common.unwrap_or_default().join("/")
}

/// An image path relative to `parent` (COLMAP's NAME, relative to the image folder).
fn relative_name(image: &str, parent: &str) -> String {
    if parent.is_empty() {
        return image.trim_start_matches('/').to_string();
    }
    image.strip_prefix(parent).map(|s| s.trim_start_matches('/').to_string()).unwrap_or_else(|| image.to_string())
}

fn frames_table(rows: &[FrameRow]) -> StageResult<Table> {
    let s = |f: &dyn Fn(&FrameRow) -> &str| -> ArrayRef { Arc::new(StringArray::from_iter_values(rows.iter().map(f))) };
    let u = |f: &dyn Fn(&FrameRow) -> u32| -> ArrayRef { Arc::new(UInt32Array::from_iter_values(rows.iter().map(f))) };
    let d = |f: &dyn Fn(&FrameRow) -> f64| -> ArrayRef { Arc::new(Float64Array::from_iter_values(rows.iter().map(f))) };
    let cols: Vec<ArrayRef> = vec![
        s(&|r| &r.dataset),
        s(&|r| &r.scene),
        s(&|r| &r.folder),
        s(&|r| &r.frame.image),
        s(&|r| &r.name),
        u(&|r| r.frame.frame),
        s(&|r| &r.frame.sample_id),
        u(&|r| r.frame.view),
        u(&|r| r.frame.width),
        u(&|r| r.frame.height),
        u(&|r| r.frame.image_width),
        u(&|r| r.frame.image_height),
        d(&|r| r.k.fx),
        d(&|r| r.k.fy),
        d(&|r| r.k.cx),
        d(&|r| r.k.cy),
        pose_column(rows.iter().map(|r| r.frame.pose.to_pose())),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.points))),
        d(&|r| r.points as f64 / r.frame.pixels().max(1) as f64),
        d(&|r| r.frame.chain_scale),
    ];
    let b = RecordBatch::try_new(frames_schema(), cols).map_err(|e| StageError::new(format!("export frames table: {e}")))?;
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
        assert_eq!(scene_folder("7scenes", "chess/seq-01"), "7scenes/chess/seq-01");
        assert_eq!(scene_folder("my data", "_x"), "my_data/s_x");
        assert_eq!(common_parent(["/a/b/c/1.png", "/a/b/d/2.png"].into_iter()), "/a/b");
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
                pts.push([((u as f64 - cx) / fx * z) as f32, ((r as f64 - cy) / fy * z) as f32, z as f32]);
            }
        }
        let f = Frame {
            image: "a.png".into(), frame: 0, sample_id: "s".into(), view: 0, width: w, height: h, image_width: w, image_height: h,
            local_points: pts, conf: vec![1.0; (w * h) as usize], mask: vec![true; (w * h) as usize],
            pose: CamToWorld { rotation: nalgebra::Matrix3::identity(), translation: nalgebra::Vector3::zeros() }, chain_scale: 1.0,
        };
        let k = fit_pinhole(&f, true).unwrap();
        for (a, b) in [(k.fx, fx), (k.fy, fy), (k.cx, cx), (k.cy, cy)] {
            assert!((a - b).abs() < 1e-3, "{k:?}");
        }
    }
}
