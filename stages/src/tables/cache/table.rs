//! The cache's Arrow layout (`<stage>.views` and `<stage>.index`): column meanings in
//! [`COLUMNS`] and [`INDEX_COLUMNS`] (rendered in `docs/reference/kinds/quantize.md`), the
//! codec in `schemas/cache.md`.

use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, FixedSizeListBuilder, Float64Array,
    Float64Builder, RecordBatch, StringArray, UInt32Array, UInt64Array,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;
use pipeline::stage::{ColumnDocs, StageError, StageResult, TableDoc};

use super::codec::EncodedView;
use crate::tables::columns::{col, pose_at, pose_column, pose_type};
use ott3r_geom::{CamToWorld, Intrinsics};

/// Version of the per-view codec, stored per row so readers can refuse what they don't know.
pub const CODEC_VERSION: u32 = 1;

/// The blob columns: already entropy-coded, so Parquet stores them as they are.
pub const BLOB_COLUMNS: [&str; 4] = ["mask", "depth", "rays", "conf"];

/// Queryable facts about a view (everything but the blobs).
#[derive(Debug, Clone, PartialEq)]
pub struct ViewMeta {
    pub sample_id: String,
    pub view: u32,
    pub dataset: String,
    pub scene: String,
    pub split: String,
    pub strategy: String,
    pub image: String,
    pub frame: u32,
    pub width: u32,
    pub height: u32,
    pub image_width: u32,
    pub image_height: u32,
    /// Camera-to-world `[R | t]`, the teacher's values exactly (f32 widened to f64).
    pub pose: CamToWorld,
    pub valid_fraction: f64,
    pub mean_conf: f64,
    /// Over valid pixels; None when the view has none.
    pub depth_min: Option<f64>,
    pub depth_median: Option<f64>,
    pub depth_max: Option<f64>,
    /// Pinhole intrinsics implied by the fitted ray model (pixels); None when degenerate.
    pub intrinsics: Option<Intrinsics>,
    pub model: String,
}

/// One row of the cache.
#[derive(Debug, Clone, PartialEq)]
pub struct CacheRow {
    pub meta: ViewMeta,
    pub code: EncodedView,
}

/// What each column of [`schema`] means, beyond the teacher's keys
/// ([`crate::tables::views::KEYS`]), carried over as they are.
pub const COLUMNS: ColumnDocs = &[
    (&["pose"], "camera-to-world `[R | t]`, the teacher's values exactly (never quantized)"),
    (&["valid_fraction", "mean_conf"], "from `filter`"),
    (&["depth_min", "depth_median", "depth_max"], "z over valid pixels (median: the lower middle value); null when no pixel is valid"),
    (&["fx", "fy", "cx", "cy"], "pinhole implied by the ray model: `fx = 1/a_x`, `cx = -b_x/a_x` (pixels, centres at integers)"),
    (&["codec"], "codec version (1)"),
    (&["ray_model"], "`[a_x, b_x, a_y, b_y]`: pixel (u, v) has the ray `(a_x u + b_x, a_y v + b_y, 1)` before its residual"),
    (&["depth_step"], "`q_z`, the step of ln z"),
    (&["ray_step"], "`q_r`, the step of the ray residuals (4.8e-4)"),
    (&["mask"], "zstd frame of the bit-packed mask (as `filter.masks`)"),
    (&["depth"], "zstd frame of the depth residual stream"),
    (&["rays"], "zstd frame of the ray residual stream"),
    (&["conf"], "zstd frame of the confidence residual stream"),
];

/// The `views` layout of the training cache.
pub const TABLE: TableDoc = TableDoc {
    schema,
    columns: &[COLUMNS, crate::tables::views::KEYS],
    notes: Some("schemas/cache.md"),
};

pub fn schema() -> SchemaRef {
    let s = |n: &str| Field::new(n, DataType::Utf8, false);
    let u = |n: &str| Field::new(n, DataType::UInt32, false);
    let f = |n: &str, null: bool| Field::new(n, DataType::Float64, null);
    let ray = DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float64, false)), 4);
    Arc::new(Schema::new(vec![
        s("sample_id"),
        u("view"),
        s("dataset"),
        s("scene"),
        s("split"),
        s("strategy"),
        s("image"),
        u("frame"),
        u("width"),
        u("height"),
        u("image_width"),
        u("image_height"),
        Field::new("pose", pose_type(), false),
        f("valid_fraction", false),
        f("mean_conf", false),
        f("depth_min", true),
        f("depth_median", true),
        f("depth_max", true),
        f("fx", true),
        f("fy", true),
        f("cx", true),
        f("cy", true),
        s("model"),
        u("codec"),
        Field::new("ray_model", ray, false),
        f("depth_step", false),
        f("ray_step", false),
        Field::new("mask", DataType::Binary, false),
        Field::new("depth", DataType::Binary, false),
        Field::new("rays", DataType::Binary, false),
        Field::new("conf", DataType::Binary, false),
    ]))
}

/// Writer settings: zstd for the metadata columns; the coded blobs are stored as they are,
/// without dictionaries or statistics (min/max of a blob is meaningless and large).
pub fn writer_props() -> WriterProperties {
    let mut b = WriterProperties::builder().set_compression(Compression::ZSTD(
        ZstdLevel::try_new(3).expect("valid zstd level"),
    ));
    for c in BLOB_COLUMNS {
        let p = ColumnPath::from(c);
        b = b
            .set_column_compression(p.clone(), Compression::UNCOMPRESSED)
            .set_column_dictionary_enabled(p.clone(), false)
            .set_column_statistics_enabled(p, EnabledStatistics::None);
    }
    b.build()
}

fn err(e: impl std::fmt::Display) -> StageError {
    StageError::new(format!("cache table: {e}"))
}

/// Rows (one sample's views, normally) -> one batch.
pub fn to_batch(rows: &[CacheRow]) -> StageResult<RecordBatch> {
    let m = |f: &dyn Fn(&ViewMeta) -> &str| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(
            rows.iter().map(|r| f(&r.meta)),
        ))
    };
    let u = |f: &dyn Fn(&ViewMeta) -> u32| -> ArrayRef {
        Arc::new(UInt32Array::from_iter_values(
            rows.iter().map(|r| f(&r.meta)),
        ))
    };
    let fv = |f: &dyn Fn(&ViewMeta) -> f64| -> ArrayRef {
        Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| f(&r.meta)),
        ))
    };
    let fo = |f: &dyn Fn(&ViewMeta) -> Option<f64>| -> ArrayRef {
        Arc::new(Float64Array::from_iter(rows.iter().map(|r| f(&r.meta))))
    };
    let k = |j: usize| -> ArrayRef {
        Arc::new(Float64Array::from_iter(
            rows.iter()
                .map(|r| r.meta.intrinsics.map(|k| [k.fx, k.fy, k.cx, k.cy][j])),
        ))
    };
    let blob = |f: &dyn Fn(&EncodedView) -> &[u8]| -> ArrayRef {
        Arc::new(BinaryArray::from_iter_values(
            rows.iter().map(|r| f(&r.code)),
        ))
    };
    let mut ray = FixedSizeListBuilder::new(Float64Builder::new(), 4)
        .with_field(Arc::new(Field::new("item", DataType::Float64, false)));
    for r in rows {
        ray.values().append_slice(&r.code.ray_model);
        ray.append(true);
    }
    let cols: Vec<ArrayRef> = vec![
        m(&|v| &v.sample_id),
        u(&|v| v.view),
        m(&|v| &v.dataset),
        m(&|v| &v.scene),
        m(&|v| &v.split),
        m(&|v| &v.strategy),
        m(&|v| &v.image),
        u(&|v| v.frame),
        u(&|v| v.width),
        u(&|v| v.height),
        u(&|v| v.image_width),
        u(&|v| v.image_height),
        pose_column(rows.iter().map(|r| r.meta.pose)),
        fv(&|v| v.valid_fraction),
        fv(&|v| v.mean_conf),
        fo(&|v| v.depth_min),
        fo(&|v| v.depth_median),
        fo(&|v| v.depth_max),
        k(0),
        k(1),
        k(2),
        k(3),
        m(&|v| &v.model),
        Arc::new(UInt32Array::from_iter_values(
            rows.iter().map(|_| CODEC_VERSION),
        )),
        Arc::new(ray.finish()),
        Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| r.code.depth_step),
        )),
        Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| r.code.ray_step),
        )),
        blob(&|c| &c.mask),
        blob(&|c| &c.depth),
        blob(&|c| &c.rays),
        blob(&|c| &c.conf),
    ];
    RecordBatch::try_new(schema(), cols).map_err(err)
}

/// A batch with [`schema`] -> rows.
pub fn from_batch(b: &RecordBatch, what: &str) -> StageResult<Vec<CacheRow>> {
    let s = |n: &str| col::<StringArray>(b, n, what);
    let u = |n: &str| col::<UInt32Array>(b, n, what);
    let f = |n: &str| col::<Float64Array>(b, n, what);
    let bl = |n: &str| col::<BinaryArray>(b, n, what);
    let (sid, ds, sc, sp, st, im, model) = (
        s("sample_id")?,
        s("dataset")?,
        s("scene")?,
        s("split")?,
        s("strategy")?,
        s("image")?,
        s("model")?,
    );
    let (view, frame, w, h, iw, ih, codec) = (
        u("view")?,
        u("frame")?,
        u("width")?,
        u("height")?,
        u("image_width")?,
        u("image_height")?,
        u("codec")?,
    );
    let (vf, mc, dmin, dmed, dmax) = (
        f("valid_fraction")?,
        f("mean_conf")?,
        f("depth_min")?,
        f("depth_median")?,
        f("depth_max")?,
    );
    let (fx, fy, cx, cy, dstep, rstep) = (
        f("fx")?,
        f("fy")?,
        f("cx")?,
        f("cy")?,
        f("depth_step")?,
        f("ray_step")?,
    );
    let pose = col::<FixedSizeListArray>(b, "pose", what)?;
    let ray = col::<FixedSizeListArray>(b, "ray_model", what)?;
    let ray_vals = ray
        .values()
        .as_any()
        .downcast_ref::<Float64Array>()
        .ok_or_else(|| err("`ray_model` must hold Float64"))?;
    let (mask, depth, rays, conf) = (bl("mask")?, bl("depth")?, bl("rays")?, bl("conf")?);
    let opt = |a: &Float64Array, i: usize| a.is_valid(i).then(|| a.value(i));
    let mut out = Vec::with_capacity(b.num_rows());
    for i in 0..b.num_rows() {
        if codec.value(i) != CODEC_VERSION {
            return Err(StageError::new(format!(
                "{what}: sample `{}` view {} uses cache codec {}, this build reads {CODEC_VERSION}",
                sid.value(i),
                view.value(i),
                codec.value(i)
            )));
        }
        let o = ray.value_offset_at(i);
        let rm = &ray_vals.values()[o..o + 4];
        let intrinsics = match (opt(fx, i), opt(fy, i), opt(cx, i), opt(cy, i)) {
            (Some(fx), Some(fy), Some(cx), Some(cy)) => Some(Intrinsics { fx, fy, cx, cy }),
            _ => None,
        };
        out.push(CacheRow {
            meta: ViewMeta {
                sample_id: sid.value(i).into(),
                view: view.value(i),
                dataset: ds.value(i).into(),
                scene: sc.value(i).into(),
                split: sp.value(i).into(),
                strategy: st.value(i).into(),
                image: im.value(i).into(),
                frame: frame.value(i),
                width: w.value(i),
                height: h.value(i),
                image_width: iw.value(i),
                image_height: ih.value(i),
                pose: pose_at(pose, i, what)?.ok_or_else(|| err("null pose"))?,
                valid_fraction: vf.value(i),
                mean_conf: mc.value(i),
                depth_min: opt(dmin, i),
                depth_median: opt(dmed, i),
                depth_max: opt(dmax, i),
                intrinsics,
                model: model.value(i).into(),
            },
            code: EncodedView {
                width: w.value(i),
                height: h.value(i),
                mask: mask.value(i).to_vec(),
                depth: depth.value(i).to_vec(),
                rays: rays.value(i).to_vec(),
                conf: conf.value(i).to_vec(),
                ray_model: [rm[0], rm[1], rm[2], rm[3]],
                depth_step: dstep.value(i),
                ray_step: rstep.value(i),
            },
        });
    }
    Ok(out)
}

/// What each column of [`index_schema`] means.
pub const INDEX_COLUMNS: ColumnDocs = &[
    (&["sample_id"], "the sample"),
    (&["row_group"], "its row group within the part of `views` with this index part's number (index part i describes views part i; the number is not stored, so a part reused at another position needs no rewrite)"),
    (&["views"], "rows in the row group"),
    (&["bytes"], "coded bytes of its maps (blobs plus 56 bytes of numbers per view)"),
];

/// The `index` layout of the training cache.
pub const INDEX_TABLE: TableDoc = TableDoc {
    schema: index_schema,
    columns: &[INDEX_COLUMNS],
    notes: Some("schemas/cache.md"),
};

/// `<stage>.index`: where each sample lives, for random access without a scan.
pub fn index_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("sample_id", DataType::Utf8, false),
        Field::new("row_group", DataType::UInt32, false),
        Field::new("views", DataType::UInt32, false),
        Field::new("bytes", DataType::UInt64, false),
    ]))
}

/// One index entry.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IndexEntry {
    pub sample_id: String,
    /// The part of `views` holding it: the part of `index` the entry sits in (not stored, so
    /// a part reused at another position needs no rewrite).
    pub part: u32,
    pub row_group: u32,
    pub views: u32,
    /// Coded bytes of the sample's maps (blobs only).
    pub bytes: u64,
}

pub fn index_batch(e: &[IndexEntry]) -> StageResult<RecordBatch> {
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(
            e.iter().map(|x| &x.sample_id),
        )),
        Arc::new(UInt32Array::from_iter_values(e.iter().map(|x| x.row_group))),
        Arc::new(UInt32Array::from_iter_values(e.iter().map(|x| x.views))),
        Arc::new(UInt64Array::from_iter_values(e.iter().map(|x| x.bytes))),
    ];
    RecordBatch::try_new(index_schema(), cols).map_err(err)
}

/// The entries of one batch of `index` part `part`.
pub fn index_from_batch(b: &RecordBatch, what: &str, part: u32) -> StageResult<Vec<IndexEntry>> {
    let sid = col::<StringArray>(b, "sample_id", what)?;
    let u = |n: &str| col::<UInt32Array>(b, n, what);
    let (rg, views) = (u("row_group")?, u("views")?);
    let bytes = col::<UInt64Array>(b, "bytes", what)?;
    Ok((0..b.num_rows())
        .map(|i| IndexEntry {
            sample_id: sid.value(i).into(),
            part,
            row_group: rg.value(i),
            views: views.value(i),
            bytes: bytes.value(i),
        })
        .collect())
}
