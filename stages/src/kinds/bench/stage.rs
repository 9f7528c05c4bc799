//! The `bench` stage: a model's latency and peak memory against the number of views, the
//! paper's efficiency table (OTT3R.md, "Evaluation"). Per view count N: one untimed warm-up
//! pass, then `repeats` timed passes of one `[1, N, 3, H, W]` input (uniform noise from the
//! seed: the work does not depend on the pixels); latency is the median pass. Peak memory is
//! the process's peak resident set during those passes (Linux `VmHWM`, reset before each N by
//! writing 5 to `/proc/self/clear_refs`), so it includes the weights and the runtime, as a user
//! running the model sees it; `base_rss_mib` is the resident set just before the passes (in a
//! recipe run the process may still hold memory of earlier stages: the model's own share is
//! peak - base). On a GPU (`device: wgpu...` or `cuda...`, builds with that feature)
//! `device_peak_mib` is the peak the device's allocator reserved over the warm-up pass and the
//! timed passes (cached pages released before each N; see `ott3r_nn::device::PeakReserved`);
//! it is null on the CPU.
//!
//! Figures land in a table (`latency`) that `report` turns into a table and a figure. They
//! are measurements of the machine the stage ran on: rerun it (`--force`) to re-measure.

use pipeline::stage::Context as _;
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{ArrayRef, Float64Array, RecordBatch, StringArray, UInt32Array, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use ott3r_nn::memory::{self, Resident};
use pipeline::dataset::Table;
use pipeline::stage::{
    Columns, ExternalFile, InputSlot, OutputDecl, OutputSlot, ParamError, PartOutput, Stage,
    StageContext, StageResult, TableDoc, TypedStage,
};
use serde_json::json;

use super::params::BenchParams;
use crate::models::spec::Network;

pub struct Bench {
    p: BenchParams,
}

impl TypedStage for Bench {
    const KIND: &'static str = "bench";
    // 2: base_rss_mib. 3: device, precision, device_peak_mib. 4: params read as types (a
    // model takes only its own keys).
    const VERSION: u32 = 4;
    const DOC: &'static str = "Latency and peak memory of a model (a student or pi3) against the number of views, warm-up excluded: the paper's efficiency table, as a `latency` table for `report`.";
    const INPUTS: &'static [InputSlot] = &[InputSlot {
        name: "student",
        required: false,
        doc: "a `train` stage (model `student`)",
    }];
    const USES_SEED: bool = true;
    const OUTPUTS: &'static [OutputSlot] = &[OutputSlot {
        name: "latency",
        doc: "one row per view count: median seconds per pass, per view, peak resident memory",
        columns: Columns::Fixed(LATENCY_TABLE),
    }];
    type Params = BenchParams;
    fn parse_params(v: serde_json::Value) -> Result<BenchParams, ParamError> {
        BenchParams::parse(v)
    }
    fn new(p: BenchParams) -> Result<Self, ParamError> {
        Ok(Bench { p })
    }
}

/// `bench.latency`: one row per view count.
fn latency_schema() -> SchemaRef {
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
const LATENCY_TABLE: TableDoc = TableDoc {
    schema: latency_schema,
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

impl Stage for Bench {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }
    fn external_files(&self) -> Vec<ExternalFile> {
        self.p
            .net
            .files()
            .into_iter()
            .map(|(label, path)| ExternalFile {
                label: label.into(),
                path,
                optional: false,
            })
            .collect()
    }
    fn plan(&self, _ctx: &StageContext) -> StageResult<usize> {
        Ok(1)
    }
    fn run_part(&self, ctx: &StageContext, _part: usize, _n: usize) -> StageResult<PartOutput> {
        let run = &self.p.run;
        let device = crate::placement::open(&run.device, run.precision)?;
        let net = self.p.net.load(ctx, &device, run.precision)?;
        let (w, h) = self.p.size;
        let params = net.config.param_count() as u64;
        let name = match &self.p.net {
            Network::Pi3(_) => "pi3".to_string(),
            Network::Student(s) => match (s.preset, &s.checkpoint) {
                (Some(p), None) if !ctx.inputs.contains_key("student") => {
                    format!("{} (untrained)", p.name())
                }
                _ => "student".into(),
            },
        };
        let mut rng =
            crate::rng::Rng::new(crate::rng::derive_seed(ctx.seed.unwrap_or(0), "bench", 0));
        let mut rows = Vec::new();
        let bar = ctx.bar(self.p.timing.views.len() as u64, "view counts");
        for &n in &self.p.timing.views {
            let input: Vec<f32> = (0..n * 3 * h * w).map(|_| rng.f64() as f32).collect();
            let pass = || -> StageResult<f64> {
                let t = Instant::now();
                let out = net
                    .forward_host(input.clone(), 1, n, h, w)
                    .with_context(|| format!("N = {n}"))?;
                std::hint::black_box(&out);
                Ok(t.elapsed().as_secs_f64())
            };
            memory::reset_peak();
            let base = memory::resident_mib(Resident::Now);
            // One untimed warm-up pass: allocator, thread pool and shader cache settle.
            let (median, device_peak) =
                ott3r_nn::device::time_passes(&device, 1, self.p.timing.repeats, pass)?;
            let peak = memory::resident_mib(Resident::Peak);
            let device_mib = device_peak.map(|b| b as f64 / (1024.0 * 1024.0));
            tracing::info!("bench `{}`: N = {n}: {median:.3} s per pass ({:.1} ms per view), peak RSS {peak:.0} MiB, device {}", ctx.stage, 1e3 * median / n as f64, device_mib.map_or("-".into(), |m| format!("{m:.0} MiB")));
            rows.push((n, median, peak, base, device_mib));
            bar.inc(1);
        }
        bar.finish_and_clear();
        let cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(
                rows.iter().map(|_| name.as_str()),
            )),
            Arc::new(UInt64Array::from_iter_values(rows.iter().map(|_| params))),
            Arc::new(UInt32Array::from_iter_values(
                rows.iter().map(|r| r.0 as u32),
            )),
            Arc::new(UInt32Array::from_iter_values(rows.iter().map(|_| w as u32))),
            Arc::new(UInt32Array::from_iter_values(rows.iter().map(|_| h as u32))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.1))),
            Arc::new(Float64Array::from_iter_values(
                rows.iter().map(|r| 1e3 * r.1 / r.0 as f64),
            )),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.2))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.3))),
            Arc::new(StringArray::from_iter_values(
                rows.iter().map(|_| run.device.as_str()),
            )),
            Arc::new(StringArray::from_iter_values(
                rows.iter().map(|_| run.precision.as_str()),
            )),
            Arc::new(Float64Array::from_iter(rows.iter().map(|r| r.4))),
        ];
        let b = RecordBatch::try_new(latency_schema(), cols).context("bench table")?;
        let mut out = PartOutput::default();
        out.summary = json!({"model": name, "params": params, "device": run.device, "precision": run.precision.as_str(), "rows": rows.iter().map(|r| json!({"views": r.0, "seconds": r.1, "peak_rss_mib": r.2, "device_peak_mib": r.4})).collect::<Vec<_>>()});
        out.tables.insert("latency".into(), Table::from_batch(b));
        Ok(out)
    }
}
