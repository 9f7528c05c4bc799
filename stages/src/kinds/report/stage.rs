//! The `report` stage: the evaluations of several models side by side, as `report.md` with
//! Markdown tables and PNG figures (plotters), plus a `summary` table (one row per model).
//!
//! Inputs are named by the user: every slot is a label (`trained: student_eval`), in the
//! recipe's order. A slot wired to an `eval` stage is a model; one wired to an `export` stage
//! adds its `preview.png` renders; one wired to a `bench` stage adds its latency and memory
//! against the view count (a table and a figure); one wired to a `train` stage adds its
//! learning curves (training terms, held-out depth and rotation scores against the step).

use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, Float64Array, RecordBatch, StringArray, UInt32Array, UInt64Array,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use pipeline::dataset::Table;
use pipeline::stage::{
    Columns, Context as _, InputSlot, OutputDecl, OutputSlot, ParamError, PartOutput, Stage,
    StageContext, StageError, StageResult, TableDoc, TypedStage,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::model_rows::{ModelRows, METRICS};
use super::plot;

/// Params of `report`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ReportParams {
    /// The report's title. Default `Evaluation`.
    #[serde(default = "d_title")]
    pub title: String,
}

fn d_title() -> String {
    "Evaluation".into()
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
        columns: Columns::Fixed(SUMMARY_TABLE),
    }];
    type Params = ReportParams;
    fn new(p: ReportParams) -> Result<Self, ParamError> {
        Ok(Report { p })
    }
}

fn read_model(label: &str, name: &str, t: &Table) -> StageResult<ModelRows> {
    let what = format!("input `{label}` (`{name}`)");
    let mut scenes = Vec::new();
    let mut values = vec![Vec::new(); METRICS.len()];
    for b in &t.batches {
        let sc = crate::tables::columns::col::<StringArray>(b, "scene", &what)?;
        scenes.extend((0..b.num_rows()).map(|i| sc.value(i).to_string()));
        for (k, (m, _)) in METRICS.iter().enumerate() {
            let c = crate::tables::columns::col::<Float64Array>(b, m, &what)?;
            values[k].extend((0..b.num_rows()).map(|i| {
                if c.is_null(i) {
                    f64::NAN
                } else {
                    c.value(i)
                }
            }));
        }
    }
    Ok(ModelRows {
        label: label.into(),
        stage: name.to_string(),
        scenes,
        values,
    })
}

fn fmt(v: f64) -> String {
    if !v.is_finite() {
        "–".into()
    } else if v.abs() >= 100.0 {
        format!("{v:.1}")
    } else if v.abs() >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

/// The Markdown tables: means over all samples, then per scene.
pub fn tables_md(models: &[ModelRows]) -> String {
    let mut s = String::from("## Summary (means over samples)\n\n| model | samples |");
    for (_, h) in METRICS {
        s += &format!(" {h} |");
    }
    s += "\n|---|---:|";
    s += &"---:|".repeat(METRICS.len());
    s += "\n";
    for m in models {
        let all: Vec<usize> = (0..m.scenes.len()).collect();
        s += &format!("| {} | {} |", m.label, all.len());
        for k in 0..METRICS.len() {
            s += &format!(" {} |", fmt(m.mean(k, &all)));
        }
        s += "\n";
    }
    let short: Vec<&str> = crate::tables::eval::SUMMARY
        .iter()
        .copied()
        .filter(|k| !k.ends_with("_irls"))
        .collect();
    s += "\n## Per scene\n\n| model | scene | samples |";
    for &m in &short {
        s += &format!(" {} |", METRICS.iter().find(|(n, _)| *n == m).unwrap().1);
    }
    s += "\n|---|---|---:|";
    s += &"---:|".repeat(short.len());
    s += "\n";
    for m in models {
        let mut scenes: Vec<&String> = m.scenes.iter().collect();
        scenes.sort();
        scenes.dedup();
        for sc in scenes {
            let rows: Vec<usize> = (0..m.scenes.len())
                .filter(|&i| &m.scenes[i] == sc)
                .collect();
            s += &format!("| {} | {sc} | {} |", m.label, rows.len());
            for &name in &short {
                let k = METRICS.iter().position(|(n, _)| *n == name).unwrap();
                s += &format!(" {} |", fmt(m.mean(k, &rows)));
            }
            s += "\n";
        }
    }
    s
}

impl Stage for Report {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }
    fn plan(&self, _ctx: &StageContext) -> StageResult<usize> {
        Ok(1)
    }
    fn run_part(&self, ctx: &StageContext, _part: usize, _n: usize) -> StageResult<PartOutput> {
        let mut models = Vec::new();
        let mut previews: Vec<(String, String)> = Vec::new();
        let mut benches: Vec<(String, Vec<BenchRow>)> = Vec::new();
        let mut empty: Vec<String> = Vec::new();
        let mut view_grids: Vec<(String, Vec<u8>)> = Vec::new();
        let mut exports: Vec<(String, String, Table)> = Vec::new();
        let mut curves: Vec<(String, String, Table)> = Vec::new();
        let mut truth: std::collections::HashMap<String, crate::tables::manifest::ManifestRow> =
            std::collections::HashMap::new();
        for label in ctx.inputs.keys() {
            let ds = ctx.dataset(label)?;
            // Read once; what the input is follows from its columns (stage names are the user's).
            let t = ds.read_all()?;
            let has = |cols: &[&str]| {
                ds.num_parts() > 0 && cols.iter().all(|c| t.schema.column_with_name(c).is_some())
            };
            if has(&["folder", "chain_scale", "name"]) {
                // An export: link its scenes' previews (paths relative to this stage's folder).
                let mut folders: Vec<String> = Vec::new();
                for b in &t.batches {
                    let f = crate::tables::columns::col::<StringArray>(b, "folder", &ds.name())?;
                    folders.extend((0..b.num_rows()).map(|i| f.value(i).to_string()));
                }
                folders.sort();
                folders.dedup();
                let stage = ds.stage.clone();
                previews.extend(folders.iter().map(|f| {
                    (
                        format!("{label}: {f}"),
                        format!("../{stage}/{f}/preview.png"),
                    )
                }));
                exports.push((label.clone(), stage, t));
                continue;
            }
            if has(&["image", "depth", "pose", "fx"]) {
                // Ground truth for the depth error maps of export inputs.
                let rows = crate::tables::manifest::from_table(&t)?;
                truth.extend(rows.into_iter().map(|r| (r.image.clone(), r)));
                continue;
            }
            if has(&["step", "lr", "grad_norm", "samples_per_s"]) {
                // A `train` stage's log: learning curves.
                curves.push((label.clone(), ds.name(), t));
                continue;
            }
            if has(&["views", "ms_per_view", "peak_rss_mib"]) {
                benches.push(read_bench(label, &ds.name(), &t)?);
                continue;
            }
            let m = read_model(label, &ds.name(), &t)?;
            if m.scenes.is_empty() {
                // e.g. the COLMAP baseline where COLMAP is not installed.
                empty.push(format!("{label} (`{}`)", ds.name()));
                continue;
            }
            models.push(m);
        }
        for (label, stage, t) in &exports {
            view_grids.push((label.clone(), export_views(ctx, stage, t, &truth)?));
        }
        if models.is_empty() && curves.is_empty() && benches.is_empty() && exports.is_empty() {
            return Err(StageError::new("`report` needs at least one input wired to an `eval`, `train`, `bench` or `export` stage (`inputs: {trained: student_eval, ...}`)"));
        }
        let mut md = format!("# {}\n\n", self.p.title);
        // A domain without ground truth (pi3 labels only) has no eval: its report is the
        // training's held-out loss, the reconstruction and the efficiency.
        let mut figures = Vec::new();
        if !models.is_empty() {
            md += &models_md(&models, &empty);
            figures = plot::report_figures(&models).context("figures")?;
        }
        md += "\n## Figures\n\n";

        let mut out = PartOutput::default();
        for (name, caption, png) in figures {
            md += &format!("**{caption}**\n\n![{caption}](figures/{name})\n\n");
            out.artifacts.push((format!("figures/{name}"), png.into()));
        }
        for (label, name, t) in &curves {
            let (panels, text) = learning_panels(t)
                .map_err(|e| StageError::new(format!("learning curves of `{name}`: {e}")))?;
            let png = plot::learning_curves(&panels).context("figures")?;
            let file = format!(
                "figures/learning_curves_{}.png",
                crate::io::names::scene_folder("", label)
            );
            md += &format!("## Learning curves: {label} (`{name}`)\n\n{text}\n\n![Learning curves of {label}]({file})\n\n");
            out.artifacts.push((file, png.into()));
        }
        if !benches.is_empty() {
            md += "## Efficiency\n\nLatency of one forward pass (median of the timed passes, one warm-up pass excluded), the process's peak resident memory and, on a GPU, the peak of the device's memory pool, against the number of views (`bench` stages). The figure plots the device pool on GPUs and the resident set on the CPU.\n\n| benchmark | model | parameters | device | precision | resolution | N | seconds / pass | ms / view | peak RSS MiB | of which before the passes | device peak MiB |\n|---|---|---:|---|---|---|---:|---:|---:|---:|---:|---:|\n";
            for (label, rows) in &benches {
                for r in rows {
                    let dev = r
                        .device_peak_mib
                        .map_or("-".to_string(), |m| format!("{m:.0}"));
                    md += &format!("| {label} | {} | {} | {} | {} | {}x{} | {} | {:.3} | {:.1} | {:.0} | {:.0} | {dev} |\n", r.model, r.params, r.device, r.precision, r.width, r.height, r.views, r.seconds, r.ms_per_view, r.peak_mib, r.base_mib);
                }
            }
            let series: Vec<(String, Vec<(usize, f64, f64)>)> = benches
                .iter()
                .map(|(l, rows)| {
                    (
                        l.clone(),
                        rows.iter()
                            .map(|r| (r.views as usize, r.seconds, r.memory_mib()))
                            .collect(),
                    )
                })
                .collect();
            let png = plot::latency_memory(&series).context("figures")?;
            md += "\n![Latency and memory against views](figures/latency_memory.png)\n\n";
            out.artifacts
                .push(("figures/latency_memory.png".into(), png.into()));
        }
        if !previews.is_empty() {
            md += "## Reconstructions\n\nThe exported point clouds, rendered from a few of their cameras (pulled back). Per scene: its frames, the kept points (the cloud at `ply_stride: 1`), the chunks chained onto the ones before them (`align: chunks`), the worst link's median residual (distance between the two chunks' points of their shared frames, relative to depth; above 5% the chunks disagree) and the range of the chained scales.\n\n";
            md += &export_chain_table(&exports)?;
            for (caption, path) in &previews {
                md += &format!("**{caption}**\n\n![{caption}]({path})\n\n");
            }
        }
        if !view_grids.is_empty() {
            md += "## Depth and confidence\n\nFour frames of each export: the image, the predicted depth (per frame, blue near to red far between its 2nd and 98th percentile; black where the filter dropped the pixel), the confidence (white = 1) and, with a ground-truth manifest input, the relative depth error after per-frame median scaling (blue 0 to red 0.5 and above; black without ground truth).\n\n";
            for (label, png) in view_grids {
                let name = format!(
                    "figures/{}_views.png",
                    crate::io::names::scene_folder("", &label)
                );
                md += &format!("**{label}**\n\n![{label}: image, depth, confidence]({name})\n\n");
                out.artifacts.push((name, png.into()));
            }
        }
        out.artifacts
            .push(("report.md".into(), md.into_bytes().into()));
        out.tables.insert("summary".into(), summary_table(&models)?);
        out.summary = json!({"models": models.iter().map(|m| &m.label).collect::<Vec<_>>(), "see": ["report.md"]});
        Ok(out)
    }
}

/// The models' list and metric tables (the `eval` inputs).
fn models_md(models: &[ModelRows], empty: &[String]) -> String {
    let mut md = String::from(
        "Models (inputs of this stage, each an `eval` stage over the same split):\n\n",
    );
    for m in models {
        md += &format!(
            "- **{}**: `{}`, {} samples\n",
            m.label,
            m.stage,
            m.scenes.len()
        );
    }
    for e in empty {
        md += &format!("- {e}: no samples (not run here; e.g. COLMAP not installed)\n");
    }
    md += "\nDepth: AbsRel and δ<1.25 after per-view median scaling, and after pi3's IRLS scale fit. Pose: RRA / RTA (% of view pairs under the threshold, degrees), AUC@30 (%). Reconstruction: Sim3 + ICP, then accuracy / completion (mean nearest-neighbour distance, ground-truth units) and normal consistency. Definitions: `schemas/eval.md`.\n\n";
    md += &tables_md(models);
    md
}

/// A training log's columns as `(step, value)` points (nulls skipped).
fn log_series(t: &Table, col: &str) -> StageResult<Vec<(f64, f64)>> {
    let mut out = Vec::new();
    for b in &t.batches {
        let Some(c) = b.column_by_name(col) else {
            return Ok(Vec::new());
        };
        let v = c
            .as_any()
            .downcast_ref::<Float64Array>()
            .ok_or_else(|| StageError::new(format!("column `{col}` is not Float64")))?;
        let s = crate::tables::columns::col::<UInt64Array>(b, "step", "train log")?;
        for i in 0..b.num_rows() {
            if v.is_valid(i) {
                out.push((s.value(i) as f64 + 1.0, v.value(i)));
            }
        }
    }
    Ok(out)
}

/// Mean over consecutive windows of `k` points (training terms are noisy step to step).
fn windowed(v: &[(f64, f64)], k: usize) -> Vec<(f64, f64)> {
    v.chunks(k.max(1))
        .map(|c| {
            (
                c[c.len() - 1].0,
                c.iter().map(|p| p.1).sum::<f64>() / c.len() as f64,
            )
        })
        .collect()
}

/// The panels of a training log's learning-curve figure and a paragraph naming what they show:
/// training point / camera terms (windowed means), held-out depth AbsRel, held-out RRA@15 and
/// median rotation error beside the trivial baseline (every view at one pose). Steps count
/// updates done (the validation after update k is drawn at k).
fn learning_panels(t: &Table) -> StageResult<(Vec<plot::CurvePanel>, String)> {
    let rows = t.num_rows();
    let k = (rows / 60).max(1);
    let train = |c: &str| log_series(t, c).map(|v| windowed(&v, k));
    let mut panels = vec![plot::CurvePanel {
        title: format!("Training terms (means of {k} steps)"),
        y_desc: "loss".into(),
        lines: vec![
            ("point".into(), train("local_pts_loss")?),
            ("camera".into(), train("camera_loss")?),
            ("rotation (rad)".into(), train("rot_loss")?),
        ],
    }];
    let val = |c: &str| log_series(t, c);
    let mut text = format!("{rows} optimizer steps. Left: the training loss terms");
    if !val("val_abs_rel")?.is_empty() {
        // With `select_split`, the selection samples' curves beside the validation ones (the
        // series are empty, and not drawn, without it).
        let sel = |c: &str| log_series(t, c);
        let mut depth = vec![("student".into(), val("val_abs_rel")?)];
        let mut rotation = vec![
            ("student".into(), val("val_rot_err_median")?),
            (
                "one pose (baseline)".into(),
                val("val_rot_err_median_identity")?,
            ),
        ];
        let selecting = !sel("sel_abs_rel")?.is_empty();
        if selecting {
            depth.push(("student, selection split".into(), sel("sel_abs_rel")?));
            rotation.push((
                "student, selection split".into(),
                sel("sel_rot_err_median")?,
            ));
            rotation.push((
                "one pose, selection split (baseline)".into(),
                sel("sel_rot_err_median_identity")?,
            ));
        }
        panels.push(plot::CurvePanel {
            title: "Held-out depth AbsRel".into(),
            y_desc: "AbsRel".into(),
            lines: depth,
        });
        panels.push(plot::CurvePanel {
            title: "Held-out median rotation error".into(),
            y_desc: "degrees".into(),
            lines: rotation,
        });
        panels.push(plot::CurvePanel {
            title: "Held-out pose accuracy".into(),
            y_desc: "% of view pairs".into(),
            lines: vec![
                ("RRA@5".into(), val("val_rra5")?),
                ("RRA@15".into(), val("val_rra15")?),
                ("RTA@15".into(), val("val_rta15")?),
                (
                    "RRA@5, one pose (baseline)".into(),
                    val("val_rra5_identity")?,
                ),
            ],
        });
        text += "; then the validation samples (`val_split`) scored every `val_every` steps: depth AbsRel after per-view median scaling, the median relative-rotation error, and RRA@5 / RRA@15 / RTA@15 over all view pairs, beside the trivial baseline that puts every view at one pose (thin lines)";
        if selecting {
            text += "; with `select_split`, the same depth and rotation scores on the selection samples (`sel_*` columns), whose best validation gave the output weights (`selected_step` in the train stage's summary)";
        }
    }
    text += ".";
    Ok((panels, text))
}

/// Up to four frames (evenly spread) of an export's first scene as `[image | depth |
/// confidence]` rows, from the files the export wrote.
fn export_views(
    ctx: &StageContext,
    stage: &str,
    t: &Table,
    truth: &std::collections::HashMap<String, crate::tables::manifest::ManifestRow>,
) -> StageResult<Vec<u8>> {
    use crate::tables::columns::col;
    let what = format!("`{stage}.frames`");
    let mut rows: Vec<(String, String, String)> = Vec::new();
    for b in &t.batches {
        let (f, n, im) = (
            col::<StringArray>(b, "folder", &what)?,
            col::<StringArray>(b, "name", &what)?,
            col::<StringArray>(b, "image", &what)?,
        );
        rows.extend((0..b.num_rows()).map(|i| {
            (
                f.value(i).to_string(),
                n.value(i).to_string(),
                im.value(i).to_string(),
            )
        }));
    }
    let Some(first) = rows.first().map(|r| r.0.clone()) else {
        return Err(StageError::new(format!("{what} has no frames")));
    };
    let rows: Vec<&(String, String, String)> = rows.iter().filter(|r| r.0 == first).collect();
    let k = rows.len().min(4);
    let mut tiles = Vec::new();
    for j in 0..k {
        let (folder, name, image) = rows[if k == 1 {
            0
        } else {
            j * (rows.len() - 1) / (k - 1)
        }];
        let get = |rel: String| -> StageResult<bytes::Bytes> {
            let key = format!("{stage}/{folder}/{rel}");
            ctx.store
                .get(&key)?
                .ok_or_else(|| StageError::new(format!("`{}` is missing", ctx.store.display(&key))))
        };
        let d = crate::io::depth::depth_from_bytes(
            &get(format!("depth/{name}.npy"))?,
            &format!("{folder}/depth/{name}.npy"),
        )?;
        let c = crate::io::image::decode_rgb_bytes(
            &get(format!("confidence/{name}.png"))?,
            &format!("{folder}/confidence/{name}.png"),
        )?;
        let (w, h) = (d.width as usize, d.height as usize);
        let rgb: Vec<u8> = match crate::io::image::decode_rgb(image) {
            Ok(im) => (0..w * h)
                .flat_map(|i| im.nearest(i % w, i / w, w, h))
                .collect(),
            Err(_) => vec![128; 3 * w * h],
        };
        let conf: Vec<f32> = c
            .data
            .chunks_exact(3)
            .map(|p| p[0] as f32 / 255.0)
            .collect();
        let error = match truth.get(image).and_then(|r| r.depth.clone()) {
            Some(p) => Some(depth_error(
                &d.metres,
                w,
                h,
                &crate::io::depth::read_depth(&p)?,
            )),
            None => None,
        };
        tiles.push(plot::ViewTiles {
            width: w,
            height: h,
            rgb,
            depth: d.metres,
            conf,
            error,
        });
    }
    plot::views_grid(&tiles).context(what)
}

/// |s d - g| / g per map pixel, with g the ground-truth pixel under the map pixel's centre (as
/// `eval` samples it) and s = median(g) / median(d) over pixels with both (eval's median
/// scaling); NaN where either is missing.
fn depth_error(pred: &[f32], w: usize, h: usize, gt: &crate::io::depth::DepthMap) -> Vec<f32> {
    let (w0, h0) = (gt.width as usize, gt.height as usize);
    let g: Vec<f32> = (0..w * h)
        .map(|i| {
            let (su, sr) = crate::io::depth::pixel_under_centre(i % w, i / w, (w, h), (w0, h0));
            gt.metres[sr * w0 + su]
        })
        .collect();
    let both: Vec<usize> = (0..w * h)
        .filter(|&i| pred[i] > 0.0 && g[i] > 0.0)
        .collect();
    if both.is_empty() {
        return vec![f32::NAN; w * h];
    }
    let median = |mut v: Vec<f32>| {
        let m = v.len() / 2;
        *v.select_nth_unstable_by(m, f32::total_cmp).1
    };
    let s = median(both.iter().map(|&i| g[i]).collect())
        / median(both.iter().map(|&i| pred[i]).collect());
    (0..w * h)
        .map(|i| {
            if pred[i] > 0.0 && g[i] > 0.0 {
                (s * pred[i] - g[i]).abs() / g[i]
            } else {
                f32::NAN
            }
        })
        .collect()
}

/// One row of a `bench` stage's `latency` table.
struct BenchRow {
    model: String,
    params: u64,
    views: u32,
    width: u32,
    height: u32,
    seconds: f64,
    ms_per_view: f64,
    peak_mib: f64,
    base_mib: f64,
    device: String,
    precision: String,
    /// The device pool's peak (GPU); None on the CPU.
    device_peak_mib: Option<f64>,
}

impl BenchRow {
    /// The memory the figure plots: the device pool's peak on a GPU, the resident set on the CPU.
    fn memory_mib(&self) -> f64 {
        self.device_peak_mib.unwrap_or(self.peak_mib)
    }
}

fn read_bench(label: &str, name: &str, t: &Table) -> StageResult<(String, Vec<BenchRow>)> {
    use crate::tables::columns::col;
    let what = format!("input `{label}` (`{name}`)");
    let mut rows = Vec::new();
    for b in &t.batches {
        let (m, p) = (
            col::<StringArray>(b, "model", &what)?,
            col::<UInt64Array>(b, "params", &what)?,
        );
        let (v, w, h) = (
            col::<UInt32Array>(b, "views", &what)?,
            col::<UInt32Array>(b, "width", &what)?,
            col::<UInt32Array>(b, "height", &what)?,
        );
        let (s, ms, mib) = (
            col::<Float64Array>(b, "seconds", &what)?,
            col::<Float64Array>(b, "ms_per_view", &what)?,
            col::<Float64Array>(b, "peak_rss_mib", &what)?,
        );
        let base = col::<Float64Array>(b, "base_rss_mib", &what)?;
        let (dev, prec, dpeak) = (
            col::<StringArray>(b, "device", &what)?,
            col::<StringArray>(b, "precision", &what)?,
            col::<Float64Array>(b, "device_peak_mib", &what)?,
        );
        for i in 0..b.num_rows() {
            rows.push(BenchRow {
                model: m.value(i).into(),
                params: p.value(i),
                views: v.value(i),
                width: w.value(i),
                height: h.value(i),
                seconds: s.value(i),
                ms_per_view: ms.value(i),
                peak_mib: mib.value(i),
                base_mib: base.value(i),
                device: dev.value(i).into(),
                precision: prec.value(i).into(),
                device_peak_mib: dpeak.is_valid(i).then(|| dpeak.value(i)),
            });
        }
    }
    Ok((label.to_string(), rows))
}

/// `report.summary`: one row per model, the mean of every metric ([`METRICS`]).
fn summary_schema() -> SchemaRef {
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
const SUMMARY_TABLE: TableDoc = TableDoc {
    schema: summary_schema,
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

fn summary_table(models: &[ModelRows]) -> StageResult<Table> {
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
    let b = RecordBatch::try_new(summary_schema(), cols)
        .map_err(|e| StageError::new(format!("report summary table: {e}")))?;
    Ok(Table::from_batch(b))
}

/// One row per exported scene: frames, points, chain links and their worst residual.
fn export_chain_table(exports: &[(String, String, Table)]) -> StageResult<String> {
    use std::collections::{BTreeMap, BTreeSet};
    #[derive(Default)]
    struct Scene {
        frames: u64,
        points: u64,
        links: BTreeSet<String>,
        worst: Option<f64>,
        scales: Option<(f64, f64)>,
    }
    let mut md = String::from("| export | scene | frames | points | chained chunks | worst link residual | chain scale |\n|---|---|---:|---:|---:|---:|---|\n");
    for (label, _, t) in exports {
        let mut scenes: BTreeMap<String, Scene> = BTreeMap::new();
        for b in &t.batches {
            let what = format!("export input `{label}`");
            let folder = crate::tables::columns::col::<StringArray>(b, "folder", &what)?;
            let sample = crate::tables::columns::col::<StringArray>(b, "sample_id", &what)?;
            let points = crate::tables::columns::col::<UInt64Array>(b, "points", &what)?;
            let scale = crate::tables::columns::col::<Float64Array>(b, "chain_scale", &what)?;
            // Exports written before the robust chain have no residual column.
            let residual = b
                .column_by_name("chain_residual")
                .and_then(|c| c.as_any().downcast_ref::<Float64Array>());
            for i in 0..b.num_rows() {
                let e = scenes.entry(folder.value(i).to_string()).or_default();
                e.frames += 1;
                e.points += points.value(i);
                let k = scale.value(i);
                e.scales = Some(e.scales.map_or((k, k), |(lo, hi)| (lo.min(k), hi.max(k))));
                if let Some(r) = residual.filter(|r| r.is_valid(i)).map(|r| r.value(i)) {
                    e.links.insert(sample.value(i).to_string());
                    e.worst = Some(e.worst.map_or(r, |w: f64| w.max(r)));
                }
            }
        }
        for (folder, e) in scenes {
            let worst = e
                .worst
                .map_or("–".to_string(), |w| format!("{:.2}%", 100.0 * w));
            let scales = e
                .scales
                .map_or("–".to_string(), |(lo, hi)| format!("{lo:.3} – {hi:.3}"));
            md += &format!(
                "| {label} | {folder} | {} | {} | {} | {worst} | {scales} |\n",
                e.frames,
                e.points,
                e.links.len()
            );
        }
    }
    md.push('\n');
    Ok(md)
}
