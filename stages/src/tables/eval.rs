//! `eval.samples`: one row of metrics per sample ([`SampleEval`]), written by `eval` and, with
//! the same columns, by `colmap`; [`SUMMARY`] names the means the stage summaries hold (and
//! `report` prints). Schema: `schemas/eval.md`.

use pipeline::stage::Context as _;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, RecordBatch, StringArray, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema};
use pipeline::dataset::Table;
use pipeline::stage::StageResult;

/// Metrics of one sample.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SampleEval {
    pub sample_id: String,
    pub dataset: String,
    pub scene: String,
    pub views: u32,
    pub abs_rel_median: f64,
    pub delta1_median: f64,
    pub abs_rel_irls: f64,
    pub delta1_irls: f64,
    pub rra: [f64; 3],
    pub rta: [f64; 3],
    pub auc30: f64,
    pub rot_err_median: f64,
    pub trans_err_median: f64,
    pub acc: f64,
    pub comp: f64,
    pub nc: f64,
    pub points: u32,
}

/// The `eval.samples` table (schemas/eval.md); other stages that score poses (the COLMAP
/// baseline) write the same columns, NaN where they have no value.
pub fn samples_table(rows: &[SampleEval]) -> StageResult<Table> {
    let f = |n: &str| Field::new(n, DataType::Float64, false);
    let mut fields = vec![
        Field::new("sample_id", DataType::Utf8, false),
        Field::new("dataset", DataType::Utf8, false),
        Field::new("scene", DataType::Utf8, false),
        Field::new("views", DataType::UInt32, false),
    ];
    let names = [
        "abs_rel_median",
        "delta1_median",
        "abs_rel_irls",
        "delta1_irls",
        "rra5",
        "rra15",
        "rra30",
        "rta5",
        "rta15",
        "rta30",
        "auc30",
        "rot_err_median_deg",
        "trans_err_median_deg",
        "acc",
        "comp",
        "nc",
    ];
    fields.extend(names.iter().map(|n| f(n)));
    fields.push(Field::new("points", DataType::UInt32, false));
    let vals = |r: &SampleEval| -> [f64; 16] {
        [
            r.abs_rel_median,
            r.delta1_median,
            r.abs_rel_irls,
            r.delta1_irls,
            r.rra[0],
            r.rra[1],
            r.rra[2],
            r.rta[0],
            r.rta[1],
            r.rta[2],
            r.auc30,
            r.rot_err_median,
            r.trans_err_median,
            r.acc,
            r.comp,
            r.nc,
        ]
    };
    let mut cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(
            rows.iter().map(|r| &r.sample_id),
        )),
        Arc::new(StringArray::from_iter_values(
            rows.iter().map(|r| &r.dataset),
        )),
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| &r.scene))),
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.views))),
    ];
    for j in 0..names.len() {
        cols.push(Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| vals(r)[j]),
        )));
    }
    cols.push(Arc::new(UInt32Array::from_iter_values(
        rows.iter().map(|r| r.points),
    )));
    let b = RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).context("eval table")?;
    Ok(Table::from_batch(b))
}

/// The summary keys: means over the evaluated samples (also the report's per-scene columns,
/// less the IRLS pair).
pub const SUMMARY: [&str; 10] = [
    "abs_rel_median",
    "delta1_median",
    "abs_rel_irls",
    "delta1_irls",
    "rra30",
    "rta30",
    "auc30",
    "acc",
    "comp",
    "nc",
];
