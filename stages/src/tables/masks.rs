//! `filter.masks`: one bit-packed keep mask per teacher view and its pixel counts, written by
//! `filter` and read by `quantize` and `export`. Column meanings: [`COLUMNS`] (rendered in
//! `docs/reference/kinds/filter.md`); the rules: `schemas/filter.md`.

use pipeline::stage::Context as _;
use std::sync::Arc;

use arrow::array::{
    ArrayRef, BinaryArray, Float64Array, RecordBatch, StringArray, UInt32Array, UInt64Array,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use pipeline::dataset::Table;
use pipeline::stage::{ColumnDocs, StageError, StageResult, TableDoc};

use crate::tables::columns::{col, pack_bits, unpack_bits};

/// Pixel counts of one view.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MaskStats {
    pub valid: u64,
    pub conf_dropped: u64,
    pub edge_dropped: u64,
    pub depth_dropped: u64,
}

/// One row of `filter.masks`.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewMask {
    pub sample_id: String,
    pub view: u32,
    pub width: u32,
    pub height: u32,
    pub mask: Vec<bool>,
    pub valid_fraction: f64,
    /// Mean sigmoid(conf) over the kept pixels (0 when none).
    pub mean_conf: f64,
    pub stats: MaskStats,
}

/// What each column of [`schema`] means.
pub const COLUMNS: ColumnDocs = &[
    (&["sample_id"], "the teacher view's sample"),
    (&["view"], "the view's position in the sample"),
    (&["width", "height"], "map size"),
    (
        &["mask"],
        "bit-packed validity, pixel i = row-major index, bit `i % 8` (LSB first) of byte `i / 8`",
    ),
    (&["valid"], "kept pixels"),
    (&["valid_fraction"], "valid / (W H)"),
    (
        &["mean_conf"],
        "mean sigmoid(conf) over kept pixels (0 when none)",
    ),
    (
        &["conf_dropped"],
        "pixels with sigmoid(conf) <= `conf_threshold`",
    ),
    (
        &["edge_dropped"],
        "confident pixels on an edge (`edge` rule)",
    ),
    (&["depth_dropped"], "confident, not an edge, but z <= 0"),
];

/// The `filter.masks` layout.
pub const TABLE: TableDoc = TableDoc {
    schema,
    columns: &[COLUMNS],
    notes: Some("schemas/filter.md"),
};

pub fn schema() -> SchemaRef {
    let u32f = |n: &str| Field::new(n, DataType::UInt32, false);
    let u64f = |n: &str| Field::new(n, DataType::UInt64, false);
    Arc::new(Schema::new(vec![
        Field::new("sample_id", DataType::Utf8, false),
        u32f("view"),
        u32f("width"),
        u32f("height"),
        Field::new("mask", DataType::Binary, false),
        u64f("valid"),
        Field::new("valid_fraction", DataType::Float64, false),
        Field::new("mean_conf", DataType::Float64, false),
        u64f("conf_dropped"),
        u64f("edge_dropped"),
        u64f("depth_dropped"),
    ]))
}

pub fn to_table(m: &[ViewMask]) -> StageResult<Table> {
    let u = |f: &dyn Fn(&ViewMask) -> u32| -> ArrayRef {
        Arc::new(UInt32Array::from_iter_values(m.iter().map(f)))
    };
    let c = |f: &dyn Fn(&MaskStats) -> u64| -> ArrayRef {
        Arc::new(UInt64Array::from_iter_values(m.iter().map(|v| f(&v.stats))))
    };
    let bits: Vec<Vec<u8>> = m.iter().map(|v| pack_bits(&v.mask)).collect();
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(
            m.iter().map(|v| &v.sample_id),
        )),
        u(&|v| v.view),
        u(&|v| v.width),
        u(&|v| v.height),
        Arc::new(BinaryArray::from_iter_values(bits.iter())),
        c(&|s| s.valid),
        Arc::new(Float64Array::from_iter_values(
            m.iter().map(|v| v.valid_fraction),
        )),
        Arc::new(Float64Array::from_iter_values(
            m.iter().map(|v| v.mean_conf),
        )),
        c(&|s| s.conf_dropped),
        c(&|s| s.edge_dropped),
        c(&|s| s.depth_dropped),
    ];
    let b = RecordBatch::try_new(schema(), cols).context("filter masks table")?;
    Ok(Table::from_batch(b))
}

pub fn from_table(t: &Table) -> StageResult<Vec<ViewMask>> {
    const W: &str = "filter masks table";
    let mut out = Vec::with_capacity(t.num_rows());
    for b in &t.batches {
        let u = |n: &str| col::<UInt32Array>(b, n, W);
        let c = |n: &str| col::<UInt64Array>(b, n, W);
        let f = |n: &str| col::<Float64Array>(b, n, W);
        let sid = col::<StringArray>(b, "sample_id", W)?;
        let (view, w, h) = (u("view")?, u("width")?, u("height")?);
        let bits = col::<BinaryArray>(b, "mask", W)?;
        let (valid, cd, ed, dd) = (
            c("valid")?,
            c("conf_dropped")?,
            c("edge_dropped")?,
            c("depth_dropped")?,
        );
        let (vf, mc) = (f("valid_fraction")?, f("mean_conf")?);
        for i in 0..b.num_rows() {
            let n = w.value(i) as usize * h.value(i) as usize;
            let mask = unpack_bits(bits.value(i), n).ok_or_else(|| {
                StageError::new(format!(
                    "{W}: sample `{}` view {}: mask is shorter than {n} pixels",
                    sid.value(i),
                    view.value(i)
                ))
            })?;
            out.push(ViewMask {
                sample_id: sid.value(i).into(),
                view: view.value(i),
                width: w.value(i),
                height: h.value(i),
                mask,
                valid_fraction: vf.value(i),
                mean_conf: mc.value(i),
                stats: MaskStats {
                    valid: valid.value(i),
                    conf_dropped: cd.value(i),
                    edge_dropped: ed.value(i),
                    depth_dropped: dd.value(i),
                },
            });
        }
    }
    Ok(out)
}
