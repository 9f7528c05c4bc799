//! The `export` stage: params, the stage (one part per scene, its samples chained and
//! streamed through [`super::scene`]'s writer), the scene index and masks it reads once per
//! run, and the `frames` table.

use pipeline::stage::Context as _;
use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, RecordBatch, StringArray, UInt32Array, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use pipeline::dataset::Table;
use pipeline::stage::{
    part_summaries, ColumnDocs, Columns, Finished, InputSlot, OutputDecl, OutputSlot, ParamError,
    PartOutput, Stage, StageContext, StageError, StageResult, TableDoc, TypedStage,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::files::file_names;
use super::frames::{self, Align, FrameInfo};
use super::index::{index_masks, PartCache, SceneIndex};
use super::scene;
use crate::io::names::scene_folder;
use crate::tables::columns::pose_column;
use crate::tables::masks::{self, ViewMask};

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

/// Params of `export`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ExportParams {
    /// `none` (samples share one world; a frame seen twice keeps its first prediction) or
    /// `chunks` (chain samples by a Sim3 on their shared frames: `sample` `strategy: chunks`).
    /// Default `none`.
    pub align: Align,
    /// `none` or `first_camera` (the first frame becomes the origin). Default `none`.
    pub gauge: Gauge,
    /// Keep pixels with sigmoid(conf) above this when there is no `masks` input. Default 0.1.
    pub conf_threshold: f32,
    /// Points in COLMAP's `points3D.txt` (a regular subsample of the cloud). Default 100000.
    pub max_points3d: usize,
    /// Every k-th kept pixel of each view goes into `points.ply`. Default 1 (all).
    pub ply_stride: usize,
    /// Write `depth/` and `confidence/` maps. Default true.
    pub depth_maps: bool,
    /// Tiles in `preview.png` (0: no preview). Default 4.
    pub preview_tiles: usize,
    /// Width of one preview tile in pixels. Default 320.
    pub preview_width: u32,
    /// Also write `fused.ply`: the cloud merged on a voxel grid (one point per occupied voxel:
    /// mean position and colour, highest confidence), the voxel edge being this fraction of
    /// the scene's first frame's median depth (e.g. 0.005). Default 0: no fused cloud.
    pub fuse_voxel: f64,
}

impl Default for ExportParams {
    fn default() -> Self {
        ExportParams {
            align: Align::None,
            gauge: Gauge::default(),
            conf_threshold: 0.1,
            max_points3d: 100_000,
            ply_stride: 1,
            depth_maps: true,
            preview_tiles: 4,
            preview_width: 320,
            fuse_voxel: 0.0,
        }
    }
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
        InputSlot::new("teacher", true, "a `teacher` stage's views (any model)"),
        InputSlot::new(
            "masks",
            false,
            "its `filter` stage: the pixels to keep (else `conf_threshold`)",
        ),
    ];
    const OUTPUTS: &'static [OutputSlot] = &[
        OutputSlot {
            name: "frames",
            doc: "one row per exported frame: image, fitted intrinsics, camera-to-world pose, output folder",
            columns: Columns::Fixed(FRAMES_TABLE),
        },
    ];
    type Params = ExportParams;
    fn new(p: ExportParams) -> Result<Self, ParamError> {
        if p.ply_stride == 0 {
            return Err(ParamError::at("ply_stride", "must be at least 1"));
        }
        if !(0.0..1.0).contains(&p.conf_threshold) {
            return Err(ParamError::at("conf_threshold", "must be in [0, 1)"));
        }
        if p.preview_tiles > 16 {
            return Err(ParamError::at("preview_tiles", "at most 16"));
        }
        if !(p.fuse_voxel.is_finite() && (0.0..=1.0).contains(&p.fuse_voxel)) {
            return Err(ParamError::at("fuse_voxel", "must be in [0, 1] (a fraction of the first frame's median depth; 0: no fused cloud)"));
        }
        Ok(Export {
            p,
            index: Default::default(),
            masks_whole: Default::default(),
        })
    }
}

/// What each column of [`frames_schema`] means.
pub const FRAMES_COLUMNS: ColumnDocs = &[
    (&["dataset", "scene"], "the scene"),
    (&["folder"], "its folder, relative to the stage folder"),
    (&["image"], "source image path"),
    (&["name"], "file stem used for the per-frame files (`<frame>_<stem>` when stems repeat)"),
    (&["frame"], "manifest frame index"),
    (&["sample_id"], "the sample its prediction came from"),
    (&["view"], "its view in that sample"),
    (&["width", "height"], "maps' resolution (the model's input size)"),
    (&["image_width", "image_height"], "source image size"),
    (&["fx", "fy", "cx", "cy"], "pinhole fitted to the kept pixels' local points at the maps' resolution, pixel centres at integer coordinates: least squares of `u` on `x/z`, `v` on `y/z`"),
    (&["pose"], "camera-to-world `[R | t]` row-major, OpenCV axes, after chaining and gauge"),
    (&["points"], "kept pixels"),
    (&["valid_fraction"], "`points / (width * height)`"),
    (&["chain_scale"], "the product of the Sim3 scales applied to its sample (1 when not chained)"),
    (&["chain_residual"], "weighted median relative residual of the link that chained its sample (null for the first sample and without `align: chunks`)"),
];

/// The `export.frames` layout.
pub const FRAMES_TABLE: TableDoc = TableDoc {
    schema: frames_schema,
    columns: &[FRAMES_COLUMNS],
    notes: Some("schemas/export.md"),
};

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
        OutputDecl::from_slots(Self::OUTPUTS)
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
            out.set_summary(&PartSummary::default())?;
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
        let in_scene = || format!("scene `{label}`");
        let folder = scene_folder(&sc.dataset, &sc.scene);
        let bar = ctx.bar(sc.views, "views");
        let mut writer = scene::SceneWriter::new(
            ctx,
            &self.p,
            label.clone(),
            folder.clone(),
            file_names(&sc.images),
        )
        .with_context(in_scene)?;
        let mut chain = frames::Chainer::new(self.p.align, self.p.conf_threshold);
        let mut notes = Vec::new();
        for (sample_id, in_parts) in &sc.samples {
            let (views, masks) = parts.take(sample_id, in_parts, masks_whole.as_deref())?;
            let n = views.len() as u64;
            let placed = chain.place(views, &masks).with_context(in_scene)?;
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
            writer.add(placed).with_context(in_scene)?;
            bar.inc(n);
        }
        let done = writer.finish().with_context(in_scene)?;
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
        out.set_summary(&PartSummary {
            scenes: vec![SceneSummary {
                dataset: sc.dataset.clone(),
                scene: sc.scene.clone(),
                folder,
                frames: rows.len() as u64,
                points: done.points,
                fused_points: done.fused_points,
            }],
            frames: rows.len() as u64,
            notes,
        })?;
        Ok(out)
    }
    fn finish(&self, _ctx: &StageContext, parts: &[serde_json::Value]) -> StageResult<Finished> {
        let parts = part_summaries::<PartSummary>(parts)?;
        // The parts' scenes, frame counts and notes, in scene order.
        let scenes: Vec<SceneSummary> = parts.iter().flat_map(|p| p.scenes.clone()).collect();
        // What `ott3r run` prints at the end (the first scenes' main files).
        let see: Vec<String> = scenes
            .iter()
            .take(3)
            .flat_map(|s| {
                let f = &s.folder;
                let mut v = vec![format!("{f}/points.ply"), format!("{f}/sparse/0")];
                if self.p.preview_tiles > 0 {
                    v.push(format!("{f}/preview.png"));
                }
                v
            })
            .collect();
        let index =
            serde_json::to_vec_pretty(&scenes).map_err(|e| StageError::new(e.to_string()))?;
        let summary = StageSummary {
            frames: parts.iter().map(|p| p.frames).sum(),
            notes: parts.iter().flat_map(|p| p.notes.clone()).collect(),
            scenes,
            see,
        };
        Ok(Finished::summary(&summary)?.with_artifact("scenes.json", index.into()))
    }
}

/// One exported scene, in the part and stage summaries and `scenes.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct SceneSummary {
    pub dataset: String,
    pub scene: String,
    pub folder: String,
    pub frames: u64,
    pub points: u64,
    pub fused_points: Option<u64>,
}

/// What a part (one scene, or none for a teacher table without views) records.
#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct PartSummary {
    pub scenes: Vec<SceneSummary>,
    pub frames: u64,
    pub notes: Vec<String>,
}

/// The stage's summary in `_stage.json`.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct StageSummary {
    pub scenes: Vec<SceneSummary>,
    pub frames: u64,
    pub notes: Vec<String>,
    /// The first scenes' main files, which `ott3r run` prints at the end.
    pub see: Vec<String>,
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
        pose_column(rows.iter().map(|r| i(r).pose)),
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
