//! Small deterministic stage kinds for the engine's own tests and benchmarks. They are not
//! registered in the `ott3r` binary (see [`registry`]).

use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, RecordBatch, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::dataset::Table;
use crate::stage::{
    part_summaries, Columns, Finished, InputSlot, OutputDecl, OutputSlot, ParamError, PartInput,
    PartOutput, Reads, Registry, Stage, StageContext, StageError, StageResult, TableDoc,
    TypedStage,
};

/// The builtins plus `seq` and `sum` (not [`Peek`]: the reference and the recipe-error
/// snapshots list exactly these kinds; tests that need it register it).
pub fn registry() -> Registry {
    let mut r = Registry::with_builtins();
    r.register::<Seq>().register::<Sum>();
    r
}

fn zero() -> f64 {
    0.0
}

/// Params of `seq`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SeqParams {
    /// Number of parts.
    pub parts: usize,
    /// Rows in each part.
    pub rows_per_part: usize,
    /// Added to every value. Default 0.
    #[serde(default = "zero")]
    pub offset: f64,
    /// Milliseconds to sleep per part (to test kills). Does not change the output. Default 0.
    #[serde(default)]
    pub sleep_ms: u64,
    /// Declare part inputs (part i's key is its index), so added parts reuse the others.
    /// Default false.
    #[serde(default)]
    pub keyed: bool,
}

/// `seq`'s part and stage summary: rows written.
#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(default)]
struct SeqSummary {
    rows: u64,
}

/// `seq`: `parts x rows_per_part` rows `(part, row, value, label)`; value depends on the seed.
pub struct Seq(SeqParams);

impl TypedStage for Seq {
    const KIND: &'static str = "seq";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Deterministic rows for engine tests.";
    const INPUTS: &'static [InputSlot] = &[];
    const OUTPUTS: &'static [OutputSlot] = &[OutputSlot {
        name: "rows",
        doc: "the generated rows",
        columns: Columns::Fixed(TableDoc {
            schema: seq_schema,
            columns: &[&[
                (&["part"], "the part that wrote the row"),
                (&["row"], "its index within the part"),
                (
                    &["value"],
                    "a number from the seed, part and row, plus `offset`",
                ),
                (&["label"], "`p<part>-r<row>`"),
            ]],
            notes: None,
        }),
    }];
    const USES_SEED: bool = true;
    type Params = SeqParams;
    fn new(p: SeqParams) -> Result<Self, ParamError> {
        if p.parts == 0 {
            return Err(ParamError::at("parts", "must be at least 1"));
        }
        Ok(Seq(p))
    }
}

pub fn seq_schema() -> Arc<Schema> {
    Arc::new(Schema::new(vec![
        Field::new("part", DataType::UInt64, false),
        Field::new("row", DataType::UInt64, false),
        Field::new("value", DataType::Float64, false),
        Field::new("label", DataType::Utf8, false),
    ]))
}

impl Stage for Seq {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }
    fn plan(&self, _ctx: &StageContext) -> StageResult<usize> {
        Ok(self.0.parts)
    }
    fn part_inputs(&self, _ctx: &StageContext, n: usize) -> StageResult<Option<Vec<PartInput>>> {
        Ok(self.0.keyed.then(|| {
            (0..n)
                .map(|i| PartInput {
                    digest: i.to_string(),
                    label: format!("part {i}"),
                })
                .collect()
        }))
    }
    fn plan_only_params(&self) -> &'static [&'static str] {
        &["parts"]
    }
    fn run_part(&self, ctx: &StageContext, part: usize, _n: usize) -> StageResult<PartOutput> {
        if self.0.sleep_ms > 0 {
            std::thread::sleep(std::time::Duration::from_millis(self.0.sleep_ms));
        }
        let n = self.0.rows_per_part;
        let seed = ctx.seed.unwrap_or(0);
        let rows: Vec<u64> = (0..n as u64).collect();
        let values: Vec<f64> = rows
            .iter()
            .map(|r| ((seed * 31 + part as u64 * 1_000_003 + r) % 997) as f64 * 0.5 + self.0.offset)
            .collect();
        let labels: Vec<String> = rows.iter().map(|r| format!("p{part}-r{r}")).collect();
        let cols: Vec<ArrayRef> = vec![
            Arc::new(UInt64Array::from(vec![part as u64; n])),
            Arc::new(UInt64Array::from(rows)),
            Arc::new(Float64Array::from(values)),
            Arc::new(StringArray::from(labels)),
        ];
        let b =
            RecordBatch::try_new(seq_schema(), cols).map_err(|e| StageError::new(e.to_string()))?;
        let mut out = PartOutput::default();
        out.tables.insert("rows".into(), Table::from_batch(b));
        out.set_summary(&SeqSummary { rows: n as u64 })?;
        Ok(out)
    }
    fn finish(&self, _ctx: &StageContext, parts: &[Value]) -> StageResult<Finished> {
        let rows = part_summaries::<SeqSummary>(parts)?
            .iter()
            .map(|p| p.rows)
            .sum();
        Ok(Finished::summary(&SeqSummary { rows })?
            .with_artifact("report.txt", bytes::Bytes::from(format!("{rows} rows\n"))))
    }
}

/// Params of `sum`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct SumParams {
    /// Multiplies each sum. Default 1.
    pub scale: f64,
    /// Declare part inputs (input part i and the index), so unchanged input parts are reused.
    /// Default false.
    pub keyed: bool,
}

impl Default for SumParams {
    fn default() -> Self {
        SumParams {
            scale: 1.0,
            keyed: false,
        }
    }
}

fn sums_schema() -> Arc<Schema> {
    Arc::new(Schema::new(vec![
        Field::new("part", DataType::UInt64, false),
        Field::new("sum", DataType::Float64, false),
    ]))
}

/// `sum`: one row per input part: the sum of column `value`, times `scale`.
pub struct Sum(SumParams);

impl TypedStage for Sum {
    const KIND: &'static str = "sum";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Sums `value` per input part, for engine tests.";
    const INPUTS: &'static [InputSlot] = &[InputSlot::new(
        "rows",
        true,
        "a dataset with a Float64 `value` column",
    )];
    const OUTPUTS: &'static [OutputSlot] = &[OutputSlot {
        name: "sums",
        doc: "one row per input part",
        columns: Columns::Fixed(TableDoc {
            schema: sums_schema,
            columns: &[&[
                (&["part"], "the input part"),
                (&["sum"], "the sum of its `value` column, times `scale`"),
            ]],
            notes: None,
        }),
    }];
    type Params = SumParams;
    fn new(p: SumParams) -> Result<Self, ParamError> {
        Ok(Sum(p))
    }
}

impl Stage for Sum {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }
    fn plan(&self, ctx: &StageContext) -> StageResult<usize> {
        Ok(ctx.dataset("rows")?.num_parts())
    }
    fn part_inputs(&self, ctx: &StageContext, n: usize) -> StageResult<Option<Vec<PartInput>>> {
        if !self.0.keyed {
            return Ok(None);
        }
        let d = ctx.dataset("rows")?;
        // The output names its part index, so the index is an input too.
        Ok(Some(
            (0..n)
                .map(|i| PartInput {
                    digest: format!("{i}:{}", d.record.parts[i].blake3),
                    label: format!("part {i}"),
                })
                .collect(),
        ))
    }
    fn run_part(&self, ctx: &StageContext, part: usize, _n: usize) -> StageResult<PartOutput> {
        let t = ctx.dataset("rows")?.read_part(part)?;
        let mut s = 0.0;
        for b in &t.batches {
            let col = b
                .column_by_name("value")
                .and_then(|c| c.as_any().downcast_ref::<Float64Array>())
                .ok_or_else(|| StageError::new("input `rows` has no Float64 column `value`"))?;
            s += col.values().iter().sum::<f64>();
        }
        let b = RecordBatch::try_new(
            sums_schema(),
            vec![
                Arc::new(UInt64Array::from(vec![part as u64])),
                Arc::new(Float64Array::from(vec![s * self.0.scale])),
            ],
        )
        .map_err(|e| StageError::new(e.to_string()))?;
        let mut out = PartOutput::default();
        out.tables.insert("sums".into(), Table::from_batch(b));
        Ok(out)
    }
}

/// Params of `peek`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PeekParams {
    /// Declare part inputs (what `from` reads), so the part key is that content. Default
    /// false.
    #[serde(default)]
    pub keyed: bool,
}

fn report_schema() -> Arc<Schema> {
    Arc::new(Schema::new(vec![Field::new("text", DataType::Utf8, false)]))
}

/// `peek`: one row, the text of the `report.txt` its input's stage (a `seq`) wrote; it reads
/// that artifact and nothing else, and says so in its slot, so the rows of the `seq` do not
/// count in its fingerprint or part key.
pub struct Peek(PeekParams);

impl TypedStage for Peek {
    const KIND: &'static str = "peek";
    const VERSION: u32 = 1;
    const DOC: &'static str =
        "Copies the `report.txt` of its input's stage, for engine tests of slots that read only artifacts.";
    const INPUTS: &'static [InputSlot] = &[InputSlot::new(
        "from",
        true,
        "a `seq` stage: its `report.txt`, not its rows",
    )
    .reading(Reads::Artifacts(&["report.txt"]))];
    const OUTPUTS: &'static [OutputSlot] = &[OutputSlot {
        name: "report",
        doc: "one row: the report",
        columns: Columns::Fixed(TableDoc {
            schema: report_schema,
            columns: &[&[(&["text"], "the text of `report.txt`")]],
            notes: None,
        }),
    }];
    type Params = PeekParams;
    fn new(p: PeekParams) -> Result<Self, ParamError> {
        Ok(Peek(p))
    }
}

impl Stage for Peek {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }
    fn plan(&self, _ctx: &StageContext) -> StageResult<usize> {
        Ok(1)
    }
    fn part_inputs(&self, ctx: &StageContext, _n: usize) -> StageResult<Option<Vec<PartInput>>> {
        if !self.0.keyed {
            return Ok(None);
        }
        Ok(Some(vec![PartInput {
            digest: ctx.input_content("from")?,
            label: "report".into(),
        }]))
    }
    fn run_part(&self, ctx: &StageContext, _part: usize, _n: usize) -> StageResult<PartOutput> {
        let d = ctx.dataset("from")?;
        let key = format!("{}/report.txt", d.stage);
        let bytes = ctx
            .store
            .get(&key)?
            .ok_or_else(|| StageError::new(format!("`{key}` is missing")))?;
        let text = String::from_utf8_lossy(&bytes).into_owned();
        let b = RecordBatch::try_new(
            report_schema(),
            vec![Arc::new(StringArray::from(vec![text]))],
        )
        .map_err(|e| StageError::new(e.to_string()))?;
        let mut out = PartOutput::default();
        out.tables.insert("report".into(), Table::from_batch(b));
        Ok(out)
    }
}
