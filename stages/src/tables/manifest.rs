//! The manifest table: one row per image. Written by `ingest` (and `distill`, `synthetic`,
//! `dataset`), read by `sample` and the teacher. Column meanings: [`COLUMNS`] (rendered in
//! `docs/reference/kinds/ingest.md`); the CSV input: `schemas/manifest.md`.

use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, FixedSizeListArray, FixedSizeListBuilder, Float64Array, Float64Builder,
    RecordBatch, StringArray, UInt32Array, UInt64Array,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use pipeline::dataset::Table;
use pipeline::fingerprint::Digest;
use pipeline::stage::{ColumnDocs, StageContext, StageError, StageResult, TableDoc};

/// The pose column's type ([`CamToWorld`], stored as its row-major `[R | t]`) and the
/// intrinsics columns' are `ott3r_geom`'s.
pub use ott3r_geom::{CamToWorld, Intrinsics};

#[derive(Debug, Clone, PartialEq)]
pub struct ManifestRow {
    /// Absolute local path or URL of the image.
    pub image: String,
    pub scene: String,
    pub dataset: String,
    pub split: String,
    /// Position of the frame in its scene (sorting key; gaps allowed).
    pub frame: u32,
    pub width: u32,
    pub height: u32,
    pub intrinsics: Option<Intrinsics>,
    /// Metric depth map (`.npy` float32 H x W, or 16-bit PNG in millimetres).
    pub depth: Option<String>,
    pub pose: Option<CamToWorld>,
    /// Frames of the original scene per kept frame (1 unless `distill` thinned the scene).
    pub stride: u32,
    /// The CSV (or dataset) the row came from, and its line (1-based, header = line 1).
    pub source: String,
    pub line: u64,
}

pub fn schema() -> SchemaRef {
    let pose = DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float64, false)), 12);
    Arc::new(Schema::new(vec![
        Field::new("image", DataType::Utf8, false),
        Field::new("scene", DataType::Utf8, false),
        Field::new("dataset", DataType::Utf8, false),
        Field::new("split", DataType::Utf8, false),
        Field::new("frame", DataType::UInt32, false),
        Field::new("width", DataType::UInt32, false),
        Field::new("height", DataType::UInt32, false),
        Field::new("fx", DataType::Float64, true),
        Field::new("fy", DataType::Float64, true),
        Field::new("cx", DataType::Float64, true),
        Field::new("cy", DataType::Float64, true),
        Field::new("depth", DataType::Utf8, true),
        Field::new("pose", pose, true),
        Field::new("stride", DataType::UInt32, false),
        Field::new("source", DataType::Utf8, false),
        Field::new("line", DataType::UInt64, false),
    ]))
}

/// What each column of [`schema`] means.
pub const COLUMNS: ColumnDocs = &[
    (&["image"], "absolute local path or object-store URL of the image (relative CSV paths are resolved against the CSV's folder)"),
    (&["scene"], "scene / sequence id; frames of a scene are ordered by `frame`"),
    (&["dataset"], "dataset name (e.g. `co3d`, `arkitscenes`)"),
    (&["split"], "`train`, `test`, ... (default `train`)"),
    (&["frame"], "position in the scene: the CSV's `frame` column, else the order of appearance"),
    (&["width", "height"], "pixels, from the image header (or the CSV with `check_files: false`)"),
    (&["fx", "fy", "cx", "cy"], "pinhole intrinsics in pixels: `u = fx x / z + cx`, `v = fy y / z + cy`, pixel centres at integer (u, v)"),
    (&["depth"], "metric depth map: `.npy` float32 H x W of camera-frame z in metres (or a 16-bit PNG in millimetres); a pixel of 0 has no depth"),
    (&["pose"], "camera-to-world `[R | t]` row-major (3x4), OpenCV camera axes (x right, y down, z forward): `world = R camera + t`"),
    (&["stride"], "source frames this row stands for (1; `distill` multiplies it by its stride)"),
    (&["source"], "the CSV (or dataset) the row came from"),
    (&["line"], "its 1-based line in `source` (header = line 1)"),
];

/// The manifest layout, as every kind that writes one declares it.
pub const TABLE: TableDoc = TableDoc {
    schema,
    columns: &[COLUMNS],
    notes: Some("schemas/manifest.md"),
};

fn err(e: impl std::fmt::Display) -> StageError {
    StageError::new(format!("manifest table: {e}"))
}

/// Rows -> one Arrow table with [`schema`].
pub fn to_table(rows: &[ManifestRow]) -> StageResult<Table> {
    let s = |f: &dyn Fn(&ManifestRow) -> &str| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(rows.iter().map(f)))
    };
    let u32c = |f: &dyn Fn(&ManifestRow) -> u32| -> ArrayRef {
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(f)))
    };
    let k = |f: &dyn Fn(&Intrinsics) -> f64| -> ArrayRef {
        Arc::new(Float64Array::from_iter(
            rows.iter().map(|r| r.intrinsics.as_ref().map(f)),
        ))
    };
    let mut pose = FixedSizeListBuilder::new(Float64Builder::new(), 12)
        .with_field(Arc::new(Field::new("item", DataType::Float64, false)));
    for r in rows {
        match &r.pose {
            Some(p) => {
                pose.values().append_slice(&p.to_row());
                pose.append(true);
            }
            None => {
                pose.values().append_slice(&[0.0; 12]);
                pose.append(false);
            }
        }
    }
    let cols: Vec<ArrayRef> = vec![
        s(&|r| &r.image),
        s(&|r| &r.scene),
        s(&|r| &r.dataset),
        s(&|r| &r.split),
        u32c(&|r| r.frame),
        u32c(&|r| r.width),
        u32c(&|r| r.height),
        k(&|i| i.fx),
        k(&|i| i.fy),
        k(&|i| i.cx),
        k(&|i| i.cy),
        Arc::new(StringArray::from_iter(
            rows.iter().map(|r| r.depth.as_deref()),
        )),
        Arc::new(pose.finish()),
        u32c(&|r| r.stride),
        s(&|r| &r.source),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.line))),
    ];
    let b = RecordBatch::try_new(schema(), cols).map_err(err)?;
    Ok(Table::from_batch(b))
}

fn col<'a, T: 'static>(b: &'a RecordBatch, name: &str) -> StageResult<&'a T> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| err(format!("column `{name}` is missing or has the wrong type")))
}

/// One batch of a manifest table as typed columns, to decode rows from.
pub(crate) struct Columns {
    image: StringArray,
    scene: StringArray,
    dataset: StringArray,
    split: StringArray,
    frame: UInt32Array,
    width: UInt32Array,
    height: UInt32Array,
    k: [Float64Array; 4],
    depth: StringArray,
    pose: FixedSizeListArray,
    pose_vals: Float64Array,
    stride: UInt32Array,
    /// Absent when the table was read without them ([`by_image`]: no lookup needs them).
    source: Option<StringArray>,
    line: Option<UInt64Array>,
}

impl Columns {
    pub(crate) fn new(b: &RecordBatch) -> StageResult<Columns> {
        let pose = col::<FixedSizeListArray>(b, "pose")?.clone();
        let pose_vals = pose
            .values()
            .as_any()
            .downcast_ref::<Float64Array>()
            .ok_or_else(|| err("column `pose` must hold Float64 values"))?
            .clone();
        Ok(Columns {
            image: col::<StringArray>(b, "image")?.clone(),
            scene: col::<StringArray>(b, "scene")?.clone(),
            dataset: col::<StringArray>(b, "dataset")?.clone(),
            split: col::<StringArray>(b, "split")?.clone(),
            frame: col::<UInt32Array>(b, "frame")?.clone(),
            width: col::<UInt32Array>(b, "width")?.clone(),
            height: col::<UInt32Array>(b, "height")?.clone(),
            k: [
                col::<Float64Array>(b, "fx")?.clone(),
                col::<Float64Array>(b, "fy")?.clone(),
                col::<Float64Array>(b, "cx")?.clone(),
                col::<Float64Array>(b, "cy")?.clone(),
            ],
            depth: col::<StringArray>(b, "depth")?.clone(),
            pose,
            pose_vals,
            stride: col::<UInt32Array>(b, "stride")?.clone(),
            source: match b.column_by_name("source") {
                Some(_) => Some(col::<StringArray>(b, "source")?.clone()),
                None => None,
            },
            line: match b.column_by_name("line") {
                Some(_) => Some(col::<UInt64Array>(b, "line")?.clone()),
                None => None,
            },
        })
    }

    pub(crate) fn len(&self) -> usize {
        self.image.len()
    }

    pub(crate) fn image(&self, i: usize) -> &str {
        self.image.value(i)
    }

    /// Adds everything a consumer reads of row `i` to a part key ([`digest_fields`]), straight
    /// from the columns (no row decoded); returns the row's depth path.
    pub(crate) fn digest_row(&self, i: usize, d: &mut Digest) -> Option<&str> {
        let [fx, fy, cx, cy] = &self.k;
        let k = (fx.is_valid(i) && fy.is_valid(i) && cx.is_valid(i) && cy.is_valid(i))
            .then(|| [fx.value(i), fy.value(i), cx.value(i), cy.value(i)]);
        let pose = self
            .pose
            .is_valid(i)
            .then(|| &self.pose_vals.values()[i * 12..i * 12 + 12]);
        let depth = self.depth.is_valid(i).then(|| self.depth.value(i));
        digest_fields(
            d,
            [
                self.image.value(i),
                self.scene.value(i),
                self.dataset.value(i),
                self.split.value(i),
            ],
            [
                self.frame.value(i),
                self.width.value(i),
                self.height.value(i),
                self.stride.value(i),
            ],
            k.as_ref().map(|k| &k[..]),
            pose,
            depth,
        );
        depth
    }

    pub(crate) fn row(&self, i: usize) -> ManifestRow {
        let [fx, fy, cx, cy] = &self.k;
        let intrinsics = if fx.is_valid(i) && fy.is_valid(i) && cx.is_valid(i) && cy.is_valid(i) {
            Some(Intrinsics {
                fx: fx.value(i),
                fy: fy.value(i),
                cx: cx.value(i),
                cy: cy.value(i),
            })
        } else {
            None
        };
        let pose = if self.pose.is_valid(i) {
            let mut p = [0.0; 12];
            p.copy_from_slice(&self.pose_vals.values()[i * 12..i * 12 + 12]);
            Some(CamToWorld::from_row(&p))
        } else {
            None
        };
        ManifestRow {
            image: self.image.value(i).to_string(),
            scene: self.scene.value(i).to_string(),
            dataset: self.dataset.value(i).to_string(),
            split: self.split.value(i).to_string(),
            frame: self.frame.value(i),
            width: self.width.value(i),
            height: self.height.value(i),
            intrinsics,
            depth: self
                .depth
                .is_valid(i)
                .then(|| self.depth.value(i).to_string()),
            pose,
            stride: self.stride.value(i),
            source: self
                .source
                .as_ref()
                .map(|c| c.value(i).to_string())
                .unwrap_or_default(),
            line: self.line.as_ref().map_or(0, |c| c.value(i)),
        }
    }
}

/// Arrow table with [`schema`] -> rows.
pub fn from_table(t: &Table) -> StageResult<Vec<ManifestRow>> {
    let mut out = Vec::with_capacity(t.num_rows());
    for b in &t.batches {
        let c = Columns::new(b)?;
        out.extend((0..c.len()).map(|i| c.row(i)));
    }
    Ok(out)
}

/// What to do with a bad row.
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    schemars::JsonSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum OnError {
    /// The stage fails and names the bad rows (nothing is committed; an earlier commit stays).
    #[default]
    Fail,
    /// Bad rows go to the `rejected` output with the reason; the rest is ingested.
    Skip,
}

#[cfg(test)]
impl ManifestRow {
    /// [`digest_fields`] of a decoded row: the reference the column path
    /// ([`Columns::digest_row`], what the stages use) is tested against.
    pub(crate) fn digest_into(&self, d: &mut Digest) {
        let k = self.intrinsics.map(|k| [k.fx, k.fy, k.cx, k.cy]);
        let pose = self.pose.map(|p| p.to_row());
        digest_fields(
            d,
            [&self.image, &self.scene, &self.dataset, &self.split],
            [self.frame, self.width, self.height, self.stride],
            k.as_ref().map(|k| &k[..]),
            pose.as_ref().map(|p| &p[..]),
            self.depth.as_deref(),
        );
    }
}

/// The one layout of a row's part-key content: every field but where the row was read from
/// (`source`, `line`, which only name it in messages); numbers as their bits (no text
/// formatting: a teacher plans keys for hundreds of thousands of views).
fn digest_fields(
    d: &mut Digest,
    texts: [&str; 4],
    ints: [u32; 4],
    intrinsics: Option<&[f64]>,
    pose: Option<&[f64]>,
    depth: Option<&str>,
) {
    for (label, t) in ["image", "scene", "dataset", "split"].iter().zip(texts) {
        d.field(label, t);
    }
    let mut nums = [0u8; 4 * 4 + 2 + 4 * 8 + 12 * 8];
    let mut n = 0;
    let mut put = |b: &[u8]| {
        nums[n..n + b.len()].copy_from_slice(b);
        n += b.len();
    };
    for v in ints {
        put(&v.to_le_bytes());
    }
    for vals in [intrinsics, pose] {
        match vals {
            Some(vs) => {
                put(&[1]);
                for v in vs {
                    put(&v.to_le_bytes());
                }
            }
            None => put(&[0]),
        }
    }
    d.bytes("numbers", &nums[..n]);
    match depth {
        Some(p) => d.field("depth", p),
        None => d.field("no depth", ""),
    };
}

pub fn read_input(
    ctx: &StageContext,
    slot: &str,
    where_: Option<&str>,
) -> StageResult<Vec<ManifestRow>> {
    let mut table = ctx.dataset(slot)?.read_all()?;
    if let Some(w) = where_ {
        table = pipeline::query::filter_where(&table, w)?;
    }
    from_table(&table)
}

/// Part `part` of the manifest wired to `slot`, narrowed by an optional `where:` predicate.
pub fn read_input_part(
    ctx: &StageContext,
    slot: &str,
    part: usize,
    where_: Option<&str>,
) -> StageResult<Vec<ManifestRow>> {
    let ds = ctx.dataset(slot)?;
    if ds.num_parts() == 0 {
        return Ok(Vec::new());
    }
    let mut table = ds.read_part(part)?;
    if let Some(w) = where_ {
        table = pipeline::query::filter_where(&table, w)?;
    }
    from_table(&table)
}

/// Rows grouped by (dataset, scene), each group ordered by frame; groups in sorted order.
pub fn scenes(rows: &[ManifestRow]) -> Vec<Vec<&ManifestRow>> {
    let mut idx: Vec<usize> = (0..rows.len()).collect();
    idx.sort_by(|&a, &b| {
        let (x, y) = (&rows[a], &rows[b]);
        (&x.dataset, &x.scene, x.frame, x.line).cmp(&(&y.dataset, &y.scene, y.frame, y.line))
    });
    let mut out: Vec<Vec<&ManifestRow>> = Vec::new();
    for i in idx {
        let r = &rows[i];
        match out.last_mut() {
            Some(g) if g[0].dataset == r.dataset && g[0].scene == r.scene => g.push(r),
            _ => out.push(vec![r]),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    pub fn row(scene: &str, frame: u32) -> ManifestRow {
        ManifestRow {
            image: format!("/data/{scene}/{frame:04}.png"),
            scene: scene.into(),
            dataset: "d".into(),
            split: "train".into(),
            frame,
            width: 64,
            height: 48,
            intrinsics: frame.is_multiple_of(2).then_some(Intrinsics {
                fx: 50.0,
                fy: 51.0,
                cx: 31.5,
                cy: 23.5,
            }),
            depth: None,
            pose: frame.is_multiple_of(3).then_some(CamToWorld::from_row(&[
                1.0, 0.0, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 2.0,
            ])),
            stride: 1,
            source: "m.csv".into(),
            line: frame as u64 + 2,
        }
    }

    #[test]
    fn table_roundtrip_keeps_every_field() {
        let rows: Vec<_> = (0..7)
            .map(|i| row(if i < 4 { "b" } else { "a" }, i))
            .collect();
        let back = from_table(&to_table(&rows).unwrap()).unwrap();
        assert_eq!(back, rows);
        let groups = scenes(&back);
        assert_eq!(groups.len(), 2);
        assert_eq!(groups[0][0].scene, "a");
        assert_eq!(
            groups[1].iter().map(|r| r.frame).collect::<Vec<_>>(),
            vec![0, 1, 2, 3]
        );
    }
}
