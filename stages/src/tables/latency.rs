//! `bench.latency`: one row per view count ([`LatencyRow`]), written by `bench` ([`table`])
//! and read by `report` ([`read`]) for its efficiency table and figure. Column meanings:
//! [`TABLE`] (rendered in `docs/reference/kinds/bench.md`).

use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, Float64Array, RecordBatch, StringArray, UInt32Array, UInt64Array,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use pipeline::dataset::Table;
use pipeline::stage::{Context as _, StageResult, TableDoc};

/// One view count's figures.
#[derive(Debug, Clone, PartialEq)]
pub struct LatencyRow {
    pub model: String,
    pub params: u64,
    pub views: u32,
    pub width: u32,
    pub height: u32,
    pub seconds: f64,
    pub ms_per_view: f64,
    pub peak_rss_mib: f64,
    pub base_rss_mib: f64,
    pub device: String,
    pub precision: String,
    /// The device pool's peak (GPU); None on the CPU.
    pub device_peak_mib: Option<f64>,
}

/// `bench.latency`: one row per view count.
pub fn schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("model", DataType::Utf8, false),
        Field::new("params", DataType::UInt64, false),
        Field::new("views", DataType::UInt32, false),
        Field::new("width", DataType::UInt32, false),
        Field::new("height", DataType::UInt32, false),
        Field::new("seconds", DataType::Float64, false),
        Field::new("ms_per_view", DataType::Float64, false),
        Field::new("peak_rss_mib", DataType::Float64, false),
        Field::new("base_rss_mib", DataType::Float64, false),
        Field::new("device", DataType::Utf8, false),
        Field::new("precision", DataType::Utf8, false),
        Field::new("device_peak_mib", DataType::Float64, true),
    ]))
}

/// The `bench.latency` layout.
pub const TABLE: TableDoc = TableDoc {
    schema,
    columns: &[&[
        (&["model"], "`pi3`, `student`, or `<preset> (untrained)`"),
        (&["params"], "the network's parameter count"),
        (&["views"], "N, the views of one pass"),
        (&["width", "height"], "the input resolution (`resolution`)"),
        (&["seconds"], "median seconds per pass over `repeats` timed passes (after one untimed warm-up)"),
        (&["ms_per_view"], "milliseconds per view: `1000 seconds / views`"),
        (&["peak_rss_mib"], "the process's peak resident set during the passes, MiB (Linux `VmHWM`, reset before each N; weights and runtime included)"),
        (&["base_rss_mib"], "the resident set just before the passes, MiB (the model's own share is peak - base)"),
        (&["device"], "the `device` it ran on"),
        (&["precision"], "the `precision` it computed in"),
        (&["device_peak_mib"], "the peak the device's allocator reserved over the passes, MiB; null on the CPU"),
    ]],
    notes: None,
};

/// The `bench.latency` table of `rows` ([`schema`]).
pub fn table(rows: &[LatencyRow]) -> StageResult<Table> {
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(
            rows.iter().map(|r| r.model.as_str()),
        )),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.params))),
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.views))),
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.width))),
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.height))),
        Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| r.seconds),
        )),
        Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| r.ms_per_view),
        )),
        Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| r.peak_rss_mib),
        )),
        Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| r.base_rss_mib),
        )),
        Arc::new(StringArray::from_iter_values(
            rows.iter().map(|r| r.device.as_str()),
        )),
        Arc::new(StringArray::from_iter_values(
            rows.iter().map(|r| r.precision.as_str()),
        )),
        Arc::new(Float64Array::from_iter(
            rows.iter().map(|r| r.device_peak_mib),
        )),
    ];
    let b = RecordBatch::try_new(schema(), cols).context("bench table")?;
    Ok(Table::from_batch(b))
}

/// The rows of a `bench.latency` table; `what` names it in errors.
pub fn read(t: &Table, what: &str) -> StageResult<Vec<LatencyRow>> {
    let mut rows = Vec::new();
    for b in &t.batches {
        read_batch(b, what, &mut rows)?;
    }
    Ok(rows)
}

fn read_batch(b: &RecordBatch, what: &str, rows: &mut Vec<LatencyRow>) -> StageResult<()> {
    use crate::tables::columns::col;
    let (m, p) = (
        col::<StringArray>(b, "model", what)?,
        col::<UInt64Array>(b, "params", what)?,
    );
    let (v, w, h) = (
        col::<UInt32Array>(b, "views", what)?,
        col::<UInt32Array>(b, "width", what)?,
        col::<UInt32Array>(b, "height", what)?,
    );
    let (s, ms, mib) = (
        col::<Float64Array>(b, "seconds", what)?,
        col::<Float64Array>(b, "ms_per_view", what)?,
        col::<Float64Array>(b, "peak_rss_mib", what)?,
    );
    let base = col::<Float64Array>(b, "base_rss_mib", what)?;
    let (dev, prec, dpeak) = (
        col::<StringArray>(b, "device", what)?,
        col::<StringArray>(b, "precision", what)?,
        col::<Float64Array>(b, "device_peak_mib", what)?,
    );
    for i in 0..b.num_rows() {
        rows.push(LatencyRow {
            model: m.value(i).into(),
            params: p.value(i),
            views: v.value(i),
            width: w.value(i),
            height: h.value(i),
            seconds: s.value(i),
            ms_per_view: ms.value(i),
            peak_rss_mib: mib.value(i),
            base_rss_mib: base.value(i),
            device: dev.value(i).into(),
            precision: prec.value(i).into(),
            device_peak_mib: dpeak.is_valid(i).then(|| dpeak.value(i)),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reader_gives_back_the_written_rows() {
        let row = |views: u32, device_peak_mib: Option<f64>| LatencyRow {
            model: "tiny (untrained)".into(),
            params: 1234,
            views,
            width: 224,
            height: 168,
            seconds: 0.5 * views as f64,
            ms_per_view: 500.0,
            peak_rss_mib: 900.0,
            base_rss_mib: 400.0,
            device: "cpu".into(),
            precision: "f32".into(),
            device_peak_mib,
        };
        let rows = vec![row(2, None), row(8, Some(64.0))];
        let t = table(&rows).unwrap();
        assert_eq!(t.schema, schema());
        assert_eq!(read(&t, "latency").unwrap(), rows);
    }
}
