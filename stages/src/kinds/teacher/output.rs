//! What a `teacher` part writes: its views, the samples `on_error: skip` left out (the
//! `rejected` output), and its summary.

use std::sync::Arc;

use pipeline::stage::{PartOutput, StageContext, StageError, StageResult, TableDoc};
use serde::{Deserialize, Serialize};

use crate::tables::views::{self, TeacherView};

/// A part's tables: the views, and the samples left out under `on_error: skip` (said once per
/// part in the log, with the first reason).
pub(super) fn output(
    ctx: &StageContext,
    samples: usize,
    views: Vec<TeacherView>,
    rejected: Vec<(String, String)>,
) -> StageResult<PartOutput> {
    use arrow::array::{RecordBatch, StringArray};
    if let Some((id, why)) = rejected.first() {
        tracing::warn!("teacher `{}`: left out {} of {samples} samples (`on_error: skip`; all in `{}.rejected`), e.g. `{id}`: {why}", ctx.stage, rejected.len(), ctx.stage);
    }
    let b = RecordBatch::try_new(
        rejected_schema(),
        vec![
            Arc::new(StringArray::from_iter_values(
                rejected.iter().map(|r| r.0.as_str()),
            )),
            Arc::new(StringArray::from_iter_values(
                rejected.iter().map(|r| r.1.as_str()),
            )),
        ],
    )
    .map_err(|e| StageError::new(e.to_string()))?;
    let mut out = PartOutput::default();
    out.set_summary(&PartSummary {
        samples: samples as u64,
        views: views.len() as u64,
        rejected: rejected.len() as u64,
    })?;
    out.tables.insert("views".into(), views::to_table(&views)?);
    out.tables
        .insert("rejected".into(), pipeline::dataset::Table::from_batch(b));
    Ok(out)
}

/// `teacher.rejected`: the samples `on_error: skip` left out.
fn rejected_schema() -> arrow::datatypes::SchemaRef {
    use arrow::datatypes::{DataType, Field, Schema};
    Arc::new(Schema::new(vec![
        Field::new("sample_id", DataType::Utf8, false),
        Field::new("reason", DataType::Utf8, false),
    ]))
}

/// The `teacher.rejected` layout.
pub(super) const REJECTED_TABLE: TableDoc = TableDoc {
    schema: rejected_schema,
    columns: &[&[
        (&["sample_id"], "the sample left out"),
        (
            &["reason"],
            "which view and file, and what is wrong with it",
        ),
    ]],
    notes: Some("schemas/teacher.md"),
};

/// What a part records.
#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct PartSummary {
    pub samples: u64,
    pub views: u64,
    pub rejected: u64,
}

/// The stage's summary in `_stage.json`.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct StageSummary {
    pub model: String,
    pub samples: u64,
    pub views: u64,
    pub rejected: u64,
}
