//! `eval.samples`: one row of metrics per sample ([`SampleEval`]), written by `eval` and, with
//! the same columns, by `colmap`; [`SUMMARY`] names the means the stage summaries hold (and
//! `report` prints). Column meanings: [`COLUMNS`] (rendered in `docs/reference/kinds/eval.md`);
//! how predictions meet the ground truth: `schemas/eval.md`.

use pipeline::stage::Context as _;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, RecordBatch, StringArray, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use pipeline::dataset::Table;
use pipeline::stage::{ColumnDocs, StageResult, TableDoc};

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

/// The metric columns, in order: Float64, between `views` and `points`.
pub const METRIC_COLUMNS: [&str; 16] = [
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

/// The `eval.samples` layout; other stages that score poses (the COLMAP baseline) write the
/// same columns first, NaN where they have no value.
pub fn schema() -> SchemaRef {
    let mut fields = vec![
        Field::new("sample_id", DataType::Utf8, false),
        Field::new("dataset", DataType::Utf8, false),
        Field::new("scene", DataType::Utf8, false),
        Field::new("views", DataType::UInt32, false),
    ];
    fields.extend(
        METRIC_COLUMNS
            .iter()
            .map(|n| Field::new(*n, DataType::Float64, false)),
    );
    fields.push(Field::new("points", DataType::UInt32, false));
    Arc::new(Schema::new(fields))
}

/// What each column of [`schema`] means.
pub const COLUMNS: ColumnDocs = &[
    (&["sample_id", "dataset", "scene"], "the sample"),
    (&["views"], "N"),
    (&["abs_rel_median", "delta1_median"], "monocular depth after per-view median scaling (s = median(gt)/median(pred)): AbsRel = mean |s p - g|/g, delta1 = share of max(sp/g, g/sp) < 1.25; pixel-weighted over the sample's views; pixels valid in both the prediction mask and the ground truth"),
    (&["abs_rel_irls", "delta1_irls"], "the same after pi3's 10-step IRLS L1 scale fit"),
    (&["rra5", "rra15", "rra30", "rta5", "rta15", "rta30"], "% of the N(N-1)/2 view pairs whose relative rotation / translation-direction error is below 5 / 15 / 30 degrees; both poses' rotations are first taken to the nearest rotation (SVD), since pose files may hold slightly scaled ones (7-Scenes' are scaled by about 0.9999, which made the reference's quaternion formula read every error below about 2 degrees as 0)"),
    (&["auc30"], "area under the max(rot, trans) error curve up to 30 degrees (%)"),
    (&["rot_err_median_deg", "trans_err_median_deg"], "medians over pairs (degrees)"),
    (&["acc", "comp", "nc"], "reconstruction: Umeyama Sim3 (with scale) of predicted world points onto ground-truth world points over valid correspondences, point-to-point ICP (`icp_threshold`), then mean nearest-neighbour distance pred->gt (accuracy) and gt->pred (completion) in the ground truth's unit, and mean normal consistency (30-NN PCA normals)"),
    (&["points"], "correspondences used (every k-th valid pixel, at most `max_points`)"),
];

/// The `eval.samples` layout with its meanings.
pub const TABLE: TableDoc = TableDoc {
    schema,
    columns: &[COLUMNS],
    notes: Some("schemas/eval.md"),
};

/// The `eval.samples` table ([`schema`]).
pub fn samples_table(rows: &[SampleEval]) -> StageResult<Table> {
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
    for j in 0..METRIC_COLUMNS.len() {
        cols.push(Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| vals(r)[j]),
        )));
    }
    cols.push(Arc::new(UInt32Array::from_iter_values(
        rows.iter().map(|r| r.points),
    )));
    let b = RecordBatch::try_new(schema(), cols).context("eval table")?;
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
