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
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::models::Model;
use crate::placement::Precision;

fn d_views() -> Vec<usize> {
    vec![2, 8, 32]
}
fn d_res() -> String {
    "518x224".into()
}
fn d_repeats() -> usize {
    3
}

/// Params of `bench`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BenchParams {
    /// `student` (the `student` input, a `checkpoint`, or an untrained `preset`) or `pi3`
    /// (`weights`, optional `config`). Default `student`.
    #[serde(default = "d_model")]
    pub model: Model,
    /// Untrained student preset (`tiny`, `ott3r_small`, `ott3r_base`) when there is no
    /// `student` input or `checkpoint`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<String>,
    /// A `student.safetensors` (its JSON beside it or at `config`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint: Option<String>,
    /// pi3: the released `model.safetensors`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<String>,
    /// pi3: a model config JSON; student: the checkpoint's JSON.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config: Option<String>,
    /// View counts N. Default [2, 8, 32] (the paper adds 64 and 128 on a GPU).
    #[serde(default = "d_views")]
    pub views: Vec<usize>,
    /// Input `WxH`, multiples of 14. Default `518x224`.
    #[serde(default = "d_res")]
    pub resolution: String,
    /// Timed passes per N (after one warm-up pass). Default 3.
    #[serde(default = "d_repeats")]
    pub repeats: usize,
    /// The device the model runs on (`cpu`, or `wgpu`, `wgpu:N`, ... in `--features wgpu`
    /// builds, `cuda`, `cuda:N` in `--features cuda` builds). Default `cpu`.
    #[serde(
        default = "crate::placement::cpu",
        skip_serializing_if = "crate::placement::is_cpu"
    )]
    pub device: String,
    /// `f32`, `bf16` or `f16` weights and activations. Default `f32`.
    #[serde(default, skip_serializing_if = "Precision::is_f32")]
    pub precision: Precision,
}

fn d_model() -> Model {
    Model::Student
}

pub struct Bench {
    p: BenchParams,
    size: (usize, usize),
}

impl TypedStage for Bench {
    const KIND: &'static str = "bench";
    // 2: base_rss_mib. 3: device, precision, device_peak_mib.
    const VERSION: u32 = 3;
    const DOC: &'static str = "Latency and peak memory of a model (a student or pi3) against the number of views, warm-up excluded: the paper's efficiency table, as a `latency` table for `report`.";
    const INPUTS: &'static [InputSlot] =
        &[
            InputSlot::new("student", false, "a `train` stage (model `student`)").reading(
                pipeline::stage::Reads::Artifacts(&["student.safetensors", "student.json"]),
            ),
        ];
    const USES_SEED: bool = true;
    const OUTPUTS: &'static [OutputSlot] = &[OutputSlot {
        name: "latency",
        doc: "one row per view count: median seconds per pass, per view, peak resident memory",
        columns: Columns::Fixed(LATENCY_TABLE),
    }];
    type Params = BenchParams;
    fn new(p: BenchParams) -> Result<Self, ParamError> {
        let bad = |k: &str, m: String| {
            Err(ParamError {
                path: vec![k.into()],
                msg: m,
            })
        };
        if p.views.is_empty() || p.views.contains(&0) {
            return bad(
                "views",
                "give at least one view count, each at least 1".into(),
            );
        }
        if p.repeats == 0 {
            return bad("repeats", "must be at least 1".into());
        }
        let size = match crate::models::pi3::parse_resolution(&p.resolution) {
            Ok(crate::io::preprocess::Resolution::Fixed { width, height }) => (width as usize, height as usize),
            Ok(_) => return bad("resolution", "a fixed `WxH` (the pixel budget depends on images, which a benchmark does not have)".into()),
            Err(e) => return bad("resolution", e.to_string()),
        };
        if let Err(e) = crate::placement::check_device_name(&p.device) {
            return bad("device", e.to_string());
        }
        match p.model {
            Model::Pi3 if p.weights.is_none() => {
                return bad(
                    "weights",
                    "model `pi3` needs `weights:` (nothing is downloaded)".into(),
                )
            }
            Model::GroundTruth => {
                return bad(
                    "model",
                    "`ground_truth` is not a network: `student` or `pi3`".into(),
                )
            }
            _ => {}
        }
        Ok(Bench { p, size })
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
        let f = |label: &str, p: &Option<String>| {
            p.as_ref().map(|p| ExternalFile {
                label: label.into(),
                path: p.clone(),
                optional: false,
            })
        };
        f("weights", &self.p.weights)
            .into_iter()
            .chain(f("config", &self.p.config))
            .chain(f("checkpoint", &self.p.checkpoint))
            .collect()
    }
    fn plan(&self, _ctx: &StageContext) -> StageResult<usize> {
        Ok(1)
    }
    fn run_part(&self, ctx: &StageContext, _part: usize, _n: usize) -> StageResult<PartOutput> {
        let device = crate::placement::open(&self.p.device, self.p.precision)?;
        let net = match self.p.model {
            Model::Pi3 => crate::models::pi3::load(
                self.p.config.as_deref().map(|c| ctx.resolve(c)).as_deref(),
                &ctx.resolve(self.p.weights.as_deref().unwrap_or_default()),
                &device,
                self.p.precision.dtype(),
            ),
            _ => crate::models::load_student_network(
                ctx,
                self.p.checkpoint.as_deref(),
                self.p.config.as_deref(),
                self.p.preset.as_deref(),
                &device,
                self.p.precision,
            ),
        }?;
        let (w, h) = self.size;
        let params = net.config.param_count() as u64;
        let name = match self.p.model {
            Model::Pi3 => "pi3".to_string(),
            _ => self
                .p
                .preset
                .clone()
                .filter(|_| !ctx.inputs.contains_key("student") && self.p.checkpoint.is_none())
                .map_or("student".into(), |p| format!("{p} (untrained)")),
        };
        let mut rng =
            crate::rng::Rng::new(crate::rng::derive_seed(ctx.seed.unwrap_or(0), "bench", 0));
        let mut rows = Vec::new();
        let bar = ctx.bar(self.p.views.len() as u64, "view counts");
        for &n in &self.p.views {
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
                ott3r_nn::device::time_passes(&device, 1, self.p.repeats, pass)?;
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
                rows.iter().map(|_| self.p.device.as_str()),
            )),
            Arc::new(StringArray::from_iter_values(
                rows.iter().map(|_| self.p.precision.as_str()),
            )),
            Arc::new(Float64Array::from_iter(rows.iter().map(|r| r.4))),
        ];
        let b = RecordBatch::try_new(latency_schema(), cols).context("bench table")?;
        let mut out = PartOutput::default();
        out.summary = json!({"model": name, "params": params, "device": self.p.device, "precision": self.p.precision.as_str(), "rows": rows.iter().map(|r| json!({"views": r.0, "seconds": r.1, "peak_rss_mib": r.2, "device_peak_mib": r.4})).collect::<Vec<_>>()});
        out.tables.insert("latency".into(), Table::from_batch(b));
        Ok(out)
    }
}
