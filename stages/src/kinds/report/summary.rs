//! `report.summary`: one row per model, the mean of every metric the report shows.

use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, RecordBatch, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use pipeline::dataset::Table;
use pipeline::stage::{StageError, StageResult, TableDoc};

use super::model_rows::{ModelRows, METRICS};

/// `report.summary`: one row per model, the mean of every metric ([`METRICS`]).
fn schema() -> SchemaRef {
    let mut fields = vec![
        Field::new("model", DataType::Utf8, false),
        Field::new("eval", DataType::Utf8, false),
        Field::new("samples", DataType::UInt64, false),
    ];
    fields.extend(
        METRICS
            .iter()
            .map(|(name, _)| Field::new(*name, DataType::Float64, true)),
    );
    Arc::new(Schema::new(fields))
}

/// The `report.summary` layout. The metric columns are eval's
/// ([`crate::tables::eval::METRIC_COLUMNS`]); one line says what each holds.
pub(super) const TABLE: TableDoc = TableDoc {
    schema,
    columns: &[&[
        (&["model"], "the input's label (its slot name in the recipe)"),
        (&["eval"], "the `eval` stage wired to it"),
        (&["samples"], "samples that stage scored"),
        (
            &crate::tables::eval::METRIC_COLUMNS,
            "the mean over those samples of eval's column of the same name, non-finite values left out (null when none is finite)",
        ),
    ]],
    notes: None,
};

pub(super) fn table(models: &[ModelRows]) -> StageResult<Table> {
    let mut cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(
            models.iter().map(|m| m.label.as_str()),
        )),
        Arc::new(StringArray::from_iter_values(
            models.iter().map(|m| m.stage.as_str()),
        )),
        Arc::new(UInt64Array::from_iter_values(
            models.iter().map(|m| m.scenes.len() as u64),
        )),
    ];
    for k in 0..METRICS.len() {
        cols.push(Arc::new(Float64Array::from_iter(models.iter().map(|m| {
            let v = m.mean(k, &(0..m.scenes.len()).collect::<Vec<_>>());
            v.is_finite().then_some(v)
        }))));
    }
    let b = RecordBatch::try_new(schema(), cols)
        .map_err(|e| StageError::new(format!("report summary table: {e}")))?;
    Ok(Table::from_batch(b))
}
