//! The `report` stage: the evaluations of several models side by side, as `report.md` with
//! Markdown tables and PNG figures (plotters), plus a `summary` table (one row per model).
//!
//! Inputs are named by the user: every slot is a label (`trained: student_eval`), in the
//! recipe's order. What an input is follows from the kind of its stage (`inputs.rs`): a slot
//! wired to an `eval` stage is a model; one wired to an `export` stage adds its `preview.png`
//! renders; one wired to a `bench` stage adds its latency and memory against the view count
//! (a table and a figure); one wired to a `train` stage adds its learning curves (training
//! terms, held-out depth and rotation scores against the step).

use pipeline::stage::{
    Columns, InputSlot, OutputDecl, OutputSlot, ParamError, PartOutput, Stage, StageContext,
    StageError, StageResult, TypedStage,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::inputs::Inputs;
use super::page::Page;

/// Params of `report`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ReportParams {
    /// The report's title. Default `Evaluation`.
    pub title: String,
}

impl Default for ReportParams {
    fn default() -> Self {
        ReportParams {
            title: "Evaluation".into(),
        }
    }
}

pub struct Report {
    p: ReportParams,
}

impl TypedStage for Report {
    const KIND: &'static str = "report";
    // 2: depth / confidence / error grids of export inputs; 3: bench base memory column; 5: learning curves of train inputs.
    const VERSION: u32 = 5;
    const DOC: &'static str = "Several `eval` stages side by side: report.md with summary and per-scene tables and PNG figures (metric bars, error histograms, accuracy vs completion), export previews, and a `summary` table.";
    const INPUTS: &'static [InputSlot] = &[InputSlot::new("*", false, "label: an `eval` stage (a model), an `export` stage (its previews and depth / confidence grids), a `bench` stage (latency and memory), or a manifest with depth (error maps for the exports)")];
    const OUTPUTS: &'static [OutputSlot] = &[OutputSlot {
        name: "summary",
        doc: "one row per model: label, eval stage, samples, mean of every metric",
        columns: Columns::Fixed(super::summary::TABLE),
    }];
    type Params = ReportParams;
    fn new(p: ReportParams) -> Result<Self, ParamError> {
        Ok(Report { p })
    }
}

impl Stage for Report {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }
    fn plan(&self, _ctx: &StageContext) -> StageResult<usize> {
        Ok(1)
    }
    fn run_part(&self, ctx: &StageContext, _part: usize, _n: usize) -> StageResult<PartOutput> {
        let inputs = Inputs::gather(ctx)?;
        let mut grids = Vec::new();
        for e in &inputs.exports {
            let png = super::views::export_views(ctx, &e.stage, &e.frames, &inputs.truth)?;
            grids.push((e.label.clone(), png));
        }
        if inputs.shows_nothing() {
            return Err(StageError::new("`report` needs at least one input wired to an `eval`, `train`, `bench` or `export` stage (`inputs: {trained: student_eval, ...}`)"));
        }
        let mut page = Page::new(&self.p.title);
        page.models(&inputs.models, &inputs.empty)?;
        page.learning_curves(&inputs.curves)?;
        page.efficiency(&inputs.benches)?;
        page.reconstructions(&inputs.previews, &inputs.exports)?;
        page.depth_and_confidence(grids);
        let mut out = PartOutput::default();
        out.artifacts = page.finish();
        out.tables
            .insert("summary".into(), super::summary::table(&inputs.models)?);
        out.summary = json!({"models": inputs.models.iter().map(|m| &m.label).collect::<Vec<_>>(), "see": ["report.md"]});
        Ok(out)
    }
}
