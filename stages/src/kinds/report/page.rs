//! `report.md` as it is written, section by section, with the figures it links: the models'
//! tables and figures, learning curves, efficiency, reconstructions, depth and confidence.

use std::collections::{BTreeMap, BTreeSet};

use arrow::array::{Array, Float64Array, StringArray, UInt64Array};
use pipeline::dataset::Table;
use pipeline::stage::{Context as _, StageResult};

use super::inputs::Export;
use super::model_rows::{ModelRows, METRICS};
use super::plot;
use crate::tables::columns::col;
use crate::tables::latency::LatencyRow;
use crate::tables::train_log::LogRow;

/// The page so far and the files it links (relative to the stage's folder), in the order
/// they are written.
pub(super) struct Page {
    md: String,
    files: Vec<(String, bytes::Bytes)>,
}

impl Page {
    pub(super) fn new(title: &str) -> Page {
        Page {
            md: format!("# {title}\n\n"),
            files: Vec::new(),
        }
    }

    /// The files, then `report.md` itself.
    pub(super) fn finish(mut self) -> Vec<(String, bytes::Bytes)> {
        self.files
            .push(("report.md".into(), self.md.into_bytes().into()));
        self.files
    }

    /// The models' list, metric tables and figures (the `eval` inputs). A domain without
    /// ground truth (pi3 labels only) has none: its report is the training's held-out loss,
    /// the reconstruction and the efficiency.
    pub(super) fn models(&mut self, models: &[ModelRows], empty: &[String]) -> StageResult<()> {
        let mut figures = Vec::new();
        if !models.is_empty() {
            self.md += &models_md(models, empty);
            figures = plot::report_figures(models).context("figures")?;
        }
        self.md += "\n## Figures\n\n";
        for (name, caption, png) in figures {
            self.md += &format!("**{caption}**\n\n![{caption}](figures/{name})\n\n");
            self.files.push((format!("figures/{name}"), png.into()));
        }
        Ok(())
    }

    /// One section per training log: its learning-curve figure and what it shows.
    pub(super) fn learning_curves(
        &mut self,
        curves: &[(String, String, Vec<LogRow>)],
    ) -> StageResult<()> {
        for (label, name, log) in curves {
            let (panels, text) = super::curves::learning_panels(log);
            let png = plot::learning_curves(&panels).context("figures")?;
            let file = format!(
                "figures/learning_curves_{}.png",
                crate::io::names::scene_folder("", label)
            );
            self.md += &format!("## Learning curves: {label} (`{name}`)\n\n{text}\n\n![Learning curves of {label}]({file})\n\n");
            self.files.push((file, png.into()));
        }
        Ok(())
    }

    /// Latency and memory against the view count (the `bench` inputs): a table and a figure.
    pub(super) fn efficiency(&mut self, benches: &[(String, Vec<LatencyRow>)]) -> StageResult<()> {
        if benches.is_empty() {
            return Ok(());
        }
        self.md += "## Efficiency\n\nLatency of one forward pass (median of the timed passes, one warm-up pass excluded), the process's peak resident memory and, on a GPU, the peak of the device's memory pool, against the number of views (`bench` stages). The figure plots the device pool on GPUs and the resident set on the CPU.\n\n| benchmark | model | parameters | device | precision | resolution | N | seconds / pass | ms / view | peak RSS MiB | of which before the passes | device peak MiB |\n|---|---|---:|---|---|---|---:|---:|---:|---:|---:|---:|\n";
        for (label, rows) in benches {
            for r in rows {
                let dev = r
                    .device_peak_mib
                    .map_or("-".to_string(), |m| format!("{m:.0}"));
                self.md += &format!("| {label} | {} | {} | {} | {} | {}x{} | {} | {:.3} | {:.1} | {:.0} | {:.0} | {dev} |\n", r.model, r.params, r.device, r.precision, r.width, r.height, r.views, r.seconds, r.ms_per_view, r.peak_rss_mib, r.base_rss_mib);
            }
        }
        let series: Vec<(String, Vec<(usize, f64, f64)>)> = benches
            .iter()
            .map(|(l, rows)| {
                (
                    l.clone(),
                    rows.iter()
                        .map(|r| (r.views as usize, r.seconds, plotted_memory(r)))
                        .collect(),
                )
            })
            .collect();
        let png = plot::latency_memory(&series).context("figures")?;
        self.md += "\n![Latency and memory against views](figures/latency_memory.png)\n\n";
        self.files
            .push(("figures/latency_memory.png".into(), png.into()));
        Ok(())
    }

    /// The exports' previews (caption, path) and, per exported scene, its chain.
    pub(super) fn reconstructions(
        &mut self,
        previews: &[(String, String)],
        exports: &[Export],
    ) -> StageResult<()> {
        if previews.is_empty() {
            return Ok(());
        }
        self.md += "## Reconstructions\n\nThe exported point clouds, rendered from a few of their cameras (pulled back). Per scene: its frames, the kept points (the cloud at `ply_stride: 1`), the chunks chained onto the ones before them (`align: chunks`), the worst link's median residual (distance between the two chunks' points of their shared frames, relative to depth; above 5% the chunks disagree) and the range of the chained scales.\n\n";
        self.md += &export_chain_table(exports)?;
        for (caption, path) in previews {
            self.md += &format!("**{caption}**\n\n![{caption}]({path})\n\n");
        }
        Ok(())
    }

    /// The exports' depth and confidence grids (label, PNG).
    pub(super) fn depth_and_confidence(&mut self, grids: Vec<(String, Vec<u8>)>) {
        if grids.is_empty() {
            return;
        }
        self.md += "## Depth and confidence\n\nFour frames of each export: the image, the predicted depth (per frame, blue near to red far between its 2nd and 98th percentile; black where the filter dropped the pixel), the confidence (white = 1) and, with a ground-truth manifest input, the relative depth error after per-frame median scaling (blue 0 to red 0.5 and above; black without ground truth).\n\n";
        for (label, png) in grids {
            let name = format!(
                "figures/{}_views.png",
                crate::io::names::scene_folder("", &label)
            );
            self.md += &format!("**{label}**\n\n![{label}: image, depth, confidence]({name})\n\n");
            self.files.push((name, png.into()));
        }
    }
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
fn tables_md(models: &[ModelRows]) -> String {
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

/// The memory the figure plots: the device pool's peak on a GPU, the resident set on the CPU.
fn plotted_memory(r: &LatencyRow) -> f64 {
    r.device_peak_mib.unwrap_or(r.peak_rss_mib)
}

/// One exported scene's chain, over its frames.
#[derive(Default)]
struct Scene {
    frames: u64,
    points: u64,
    links: BTreeSet<String>,
    worst: Option<f64>,
    scales: Option<(f64, f64)>,
}

/// One row per exported scene: frames, points, chain links and their worst residual.
fn export_chain_table(exports: &[Export]) -> StageResult<String> {
    let mut md = String::from("| export | scene | frames | points | chained chunks | worst link residual | chain scale |\n|---|---|---:|---:|---:|---:|---|\n");
    for Export { label, frames, .. } in exports {
        for (folder, e) in chain_scenes(label, frames)? {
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

/// An export's frames summed up per scene folder.
fn chain_scenes(label: &str, t: &Table) -> StageResult<BTreeMap<String, Scene>> {
    let mut scenes: BTreeMap<String, Scene> = BTreeMap::new();
    for b in &t.batches {
        let what = format!("export input `{label}`");
        let folder = col::<StringArray>(b, "folder", &what)?;
        let sample = col::<StringArray>(b, "sample_id", &what)?;
        let points = col::<UInt64Array>(b, "points", &what)?;
        let scale = col::<Float64Array>(b, "chain_scale", &what)?;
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
    Ok(scenes)
}
