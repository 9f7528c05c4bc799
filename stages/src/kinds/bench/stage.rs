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
use std::time::Instant;

use ott3r_nn::memory::{self, Resident};
use pipeline::stage::{
    Columns, ExternalFile, InputSlot, OutputDecl, OutputSlot, ParamError, PartOutput, Stage,
    StageContext, StageResult, TypedStage,
};
use serde_json::json;

use super::params::BenchParams;
use crate::models::spec::Network;
use crate::tables::latency::{self, LatencyRow};

pub struct Bench {
    p: BenchParams,
}

impl TypedStage for Bench {
    const KIND: &'static str = "bench";
    // 2: base_rss_mib. 3: device, precision, device_peak_mib. 4: params read as types (a
    // model takes only its own keys).
    const VERSION: u32 = 4;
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
        columns: Columns::Fixed(latency::TABLE),
    }];
    type Params = BenchParams;
    fn parse_params(v: serde_json::Value) -> Result<BenchParams, ParamError> {
        BenchParams::parse(v)
    }
    fn new(p: BenchParams) -> Result<Self, ParamError> {
        Ok(Bench { p })
    }
}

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
        let latency: Vec<LatencyRow> = rows
            .iter()
            .map(|r| LatencyRow {
                model: name.clone(),
                params,
                views: r.0 as u32,
                width: w as u32,
                height: h as u32,
                seconds: r.1,
                ms_per_view: 1e3 * r.1 / r.0 as f64,
                peak_rss_mib: r.2,
                base_rss_mib: r.3,
                device: run.device.clone(),
                precision: run.precision.as_str().into(),
                device_peak_mib: r.4,
            })
            .collect();
        let mut out = PartOutput::default();
        out.summary = json!({"model": name, "params": params, "device": run.device, "precision": run.precision.as_str(), "rows": rows.iter().map(|r| json!({"views": r.0, "seconds": r.1, "peak_rss_mib": r.2, "device_peak_mib": r.4})).collect::<Vec<_>>()});
        out.tables
            .insert("latency".into(), latency::table(&latency)?);
        Ok(out)
    }
}
