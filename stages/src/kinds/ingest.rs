//! The `ingest` stage: manifest CSVs (or a stage's manifest-shaped dataset) -> the manifest
//! table. Every row is checked; bad rows are reported with their CSV line.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, RecordBatch, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema};
use indexmap::IndexMap;
use pipeline::dataset::{Dataset, Table};
use pipeline::fingerprint::Digest;
use pipeline::stage::{
    sum_parts, Context, Input, InputSlot, OutputDecl, ParamError, PartInput, PartOutput, Stage,
    StageContext, StageError, StageResult, TypedStage,
};
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::tables::manifest::{self, Intrinsics, ManifestRow, OnError};

/// How far `ingest` checks the files rows name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(untagged)]
pub enum CheckFiles {
    /// `true`: each image exists and its size is read from the header (no decode); `false`:
    /// no file is opened (the CSV gives `width` and `height`).
    Header(bool),
    /// `decode`: each image is decoded once, so a truncated file with a valid header is a
    /// rejected row here rather than a failure of the stage that decodes it.
    Mode(CheckMode),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum CheckMode {
    Decode,
}

fn checks() -> CheckFiles {
    CheckFiles::Header(true)
}

fn default_split() -> String {
    "train".into()
}

/// Params of `ingest`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct IngestParams {
    /// `fail` (default) or `skip` bad rows into `rejected`.
    #[serde(default)]
    pub on_error: OnError,
    /// `true`: check that each image exists and read its size from the file header (no
    /// decode). `decode`: decode every image once (catches truncated files with a valid
    /// header). `false`: the CSV must give `width` and `height` and no file is opened. Default
    /// true.
    #[serde(default = "checks")]
    pub check_files: CheckFiles,
    /// Dataset name for CSVs without a `dataset` column. Default: the column is required.
    #[serde(default)]
    pub dataset: Option<String>,
    /// Split for CSVs without a `split` column. Default `train`.
    #[serde(default = "default_split")]
    pub split: String,
    /// More CSV files, ingested after the `manifest` input (relative to the recipe). Default none.
    #[serde(default)]
    pub also: Vec<String>,
    /// SQL predicate (polars) on the manifest columns keeping a subset, e.g.
    /// `dataset = 'scannet' AND split = 'train'`. Default: keep all.
    #[serde(default, rename = "where")]
    pub where_: Option<String>,
}

pub struct Ingest {
    p: IngestParams,
}

impl TypedStage for Ingest {
    const KIND: &'static str = "ingest";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Reads manifest CSVs (image path, scene, dataset; optional split, frame, width, height, fx, fy, cx, cy or K, depth, pose) into the manifest table, checking every row.";
    const INPUTS: &'static [InputSlot] = &[InputSlot {
        name: "manifest",
        required: true,
        doc: "a manifest CSV, a folder of them, or a stage's dataset with the same columns",
    }];
    type Params = IngestParams;
    fn new(p: IngestParams) -> Result<Self, ParamError> {
        Ok(Ingest { p })
    }
}

/// One bad row.
#[derive(Debug, Clone)]
pub struct Rejected {
    pub source: String,
    pub line: u64,
    pub image: String,
    pub reason: String,
}

/// A raw row: its fields in the order of `columns` (shared by all rows of one file), plus
/// where it came from and how to resolve its paths.
struct RawRow {
    source: Arc<str>,
    line: u64,
    base: Option<Arc<Path>>,
    columns: Arc<[String]>,
    fields: Vec<String>,
    /// Set when the row has another number of fields than the header.
    arity: Option<String>,
}

impl RawRow {
    fn get(&self, col: &str) -> Option<&str> {
        let i = self.columns.iter().position(|c| c == col)?;
        self.fields
            .get(i)
            .map(|s| s.trim())
            .filter(|s| !s.is_empty())
    }
}

const KNOWN: &[&str] = &[
    "image", "scene", "dataset", "split", "frame", "width", "height", "fx", "fy", "cx", "cy", "k",
    "depth", "pose",
];

/// Column aliases users write -> our names.
fn canonical(col: &str) -> String {
    let c = col.trim().to_ascii_lowercase();
    match c.as_str() {
        "image_path" | "path" | "file" | "img" => "image".into(),
        "scene_id" | "sequence" | "seq" => "scene".into(),
        "dataset_name" => "dataset".into(),
        "frame_id" | "frame_index" | "index" => "frame".into(),
        "w" => "width".into(),
        "h" => "height".into(),
        "depth_path" => "depth".into(),
        "pose_c2w" | "cam2world" => "pose".into(),
        _ => c,
    }
}

/// `need_dataset`: the file must have a `dataset` column (no `dataset` param to fill it).
fn read_csv(
    path: &Path,
    display: &str,
    need_dataset: bool,
    rows: &mut Vec<RawRow>,
    unknown: &mut Vec<String>,
) -> StageResult<()> {
    let mut rdr = csv::ReaderBuilder::new()
        .flexible(true)
        .trim(csv::Trim::All)
        .from_path(path)
        .with_context(|| format!("cannot read `{display}`"))?;
    let headers: Vec<String> = rdr
        .headers()
        .with_context(|| format!("`{display}`: cannot read the header line"))?
        .iter()
        .map(canonical)
        .collect();
    // A missing required column is the file's problem, said once (not once per row), in
    // either `on_error` mode.
    for (col, required) in [("image", true), ("scene", true), ("dataset", need_dataset)] {
        if required && !headers.iter().any(|h| h == col) {
            let hint = if col == "dataset" {
                " (add the column or set the `dataset` param)"
            } else {
                ""
            };
            return Err(StageError::new(format!(
                "`{display}`: no `{col}` column{hint} (header: {})",
                headers.join(",")
            )));
        }
    }
    for h in &headers {
        if !KNOWN.contains(&h.as_str()) && !unknown.contains(h) {
            unknown.push(h.clone());
        }
    }
    let base: Option<Arc<Path>> = path.parent().map(Arc::from);
    let columns: Arc<[String]> = headers.clone().into();
    let source: Arc<str> = display.into();
    for rec in rdr.records() {
        let rec = match rec {
            Ok(r) => r,
            Err(e) => {
                let line = e.position().map(|p| p.line()).unwrap_or(0);
                return Err(StageError::new(format!(
                    "{display}:{line}: malformed CSV: {e}"
                )));
            }
        };
        let line = rec.position().map(|p| p.line()).unwrap_or(0);
        if rec.iter().all(|f| f.is_empty()) {
            continue;
        }
        let arity = (rec.len() != headers.len())
            .then(|| format!("{} fields, the header has {}", rec.len(), headers.len()));
        rows.push(RawRow {
            source: source.clone(),
            line,
            base: base.clone(),
            columns: columns.clone(),
            fields: rec.iter().map(str::to_string).collect(),
            arity,
        });
    }
    Ok(())
}

fn dataset_rows(t: &Table, name: &str, rows: &mut Vec<RawRow>) -> StageResult<()> {
    // A manifest-shaped dataset (e.g. `synthetic.frames`): same columns as the CSV.
    let all = t.concat()?;
    let cols: Vec<(String, ArrayRef)> = all
        .schema()
        .fields()
        .iter()
        .zip(all.columns())
        .map(|(f, c)| (canonical(f.name()), c.clone()))
        .collect();
    let mut texts: Vec<(String, Vec<Option<String>>)> = Vec::new();
    for (n, c) in &cols {
        if !KNOWN.contains(&n.as_str()) {
            continue;
        }
        let opts = arrow::util::display::FormatOptions::default();
        let f = arrow::util::display::ArrayFormatter::try_new(c.as_ref(), &opts)
            .with_context(|| format!("dataset `{name}`: column `{n}`"))?;
        let v = (0..all.num_rows())
            .map(|i| {
                if c.is_null(i) {
                    None
                } else {
                    Some(f.value(i).to_string())
                }
            })
            .collect();
        texts.push((n.clone(), v));
    }
    let columns: Arc<[String]> = texts
        .iter()
        .map(|(n, _)| n.clone())
        .collect::<Vec<_>>()
        .into();
    let source: Arc<str> = name.into();
    for i in 0..all.num_rows() {
        // Lists print as `[a, b, ...]`; the CSV form is space-separated numbers.
        let fields = texts
            .iter()
            .map(|(_, v)| {
                v[i].as_deref()
                    .map(|s| {
                        s.trim_start_matches('[')
                            .trim_end_matches(']')
                            .replace(',', " ")
                    })
                    .unwrap_or_default()
            })
            .collect();
        rows.push(RawRow {
            source: source.clone(),
            line: i as u64 + 1,
            base: None,
            columns: columns.clone(),
            fields,
            arity: None,
        });
    }
    Ok(())
}

fn numbers(s: &str, col: &str) -> Result<Vec<f64>, String> {
    s.split(|c: char| c.is_whitespace() || c == ';' || c == ',')
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<f64>()
                .map_err(|_| format!("column `{col}`: `{t}` is not a number"))
        })
        .collect()
}

fn resolve(p: &str, base: &Option<Arc<Path>>) -> String {
    if p.contains("://") || Path::new(p).is_absolute() {
        return p.to_string();
    }
    match base {
        Some(b) => b.join(p.trim_start_matches("./")).display().to_string(),
        None => p.to_string(),
    }
}

impl Ingest {
    /// Parses and checks one row (without touching files).
    fn parse_row(&self, r: &RawRow) -> Result<ManifestRow, String> {
        if let Some(a) = &r.arity {
            return Err(format!("wrong number of fields ({a})"));
        }
        let get = |k: &str| r.get(k);
        let image = get("image").ok_or("empty `image`")?;
        let scene = get("scene").ok_or("empty `scene`")?;
        let dataset = match (get("dataset"), &self.p.dataset) {
            (Some(d), _) => d.to_string(),
            (None, Some(d)) => d.clone(),
            (None, None) => {
                return Err("empty `dataset` (add the column or set the `dataset` param)".into())
            }
        };
        let split = get("split")
            .map(str::to_string)
            .unwrap_or_else(|| self.p.split.clone());
        let int = |k: &str| -> Result<Option<u32>, String> {
            get(k)
                .map(|s| {
                    s.parse::<u32>()
                        .map_err(|_| format!("column `{k}`: `{s}` is not a non-negative integer"))
                })
                .transpose()
        };
        let frame = int("frame")?;
        let (width, height) = (int("width")?, int("height")?);
        let one = |k: &str| -> Result<Option<f64>, String> {
            get(k)
                .map(|s| {
                    s.parse::<f64>()
                        .map_err(|_| format!("column `{k}`: `{s}` is not a number"))
                })
                .transpose()
        };
        let mut intrinsics = match (one("fx")?, one("fy")?, one("cx")?, one("cy")?) {
            (Some(fx), Some(fy), Some(cx), Some(cy)) => Some(Intrinsics { fx, fy, cx, cy }),
            (None, None, None, None) => None,
            _ => return Err("intrinsics need all of `fx`, `fy`, `cx`, `cy`".into()),
        };
        if let Some(k) = get("k") {
            let v = numbers(k, "K")?;
            if v.len() != 9 {
                return Err(format!(
                    "column `K`: expected 9 numbers (3x3 row-major), got {}",
                    v.len()
                ));
            }
            intrinsics = Some(Intrinsics {
                fx: v[0],
                fy: v[4],
                cx: v[2],
                cy: v[5],
            });
        }
        if let Some(k) = &intrinsics {
            // `inf > 0` holds: finiteness first.
            if !(k.fx.is_finite()
                && k.fy.is_finite()
                && k.fx > 0.0
                && k.fy > 0.0
                && k.cx.is_finite()
                && k.cy.is_finite())
            {
                return Err(format!("intrinsics: `fx` and `fy` must be finite and positive and `cx`, `cy` finite (fx {}, fy {}, cx {}, cy {})", k.fx, k.fy, k.cx, k.cy));
            }
        }
        let pose = match get("pose") {
            None => None,
            Some(s) => {
                let v = numbers(s, "pose")?;
                if v.iter().any(|x| !x.is_finite()) {
                    return Err("column `pose`: not finite".into());
                }
                match v.len() {
                    12 => {}
                    16 => {
                        if let Some(m) = crate::tables::poses::bottom_row_problem(&v[12..16]) {
                            return Err(format!("column `pose`: {m}"));
                        }
                    }
                    n => {
                        return Err(format!(
                            "column `pose`: expected 12 (3x4) or 16 (4x4) numbers, got {n}"
                        ))
                    }
                }
                // A camera-to-world pose is rigid: a rotation within the dataset adapters'
                // tolerance, taken to the nearest rotation as they do.
                let r: crate::tables::poses::Mat3 =
                    std::array::from_fn(|i| std::array::from_fn(|j| v[4 * i + j]));
                if let Some(m) = crate::tables::poses::rotation_problem(
                    &r,
                    crate::tables::poses::ROTATION_TOLERANCE,
                ) {
                    return Err(format!("column `pose`: {m}"));
                }
                Some(crate::tables::poses::pose(&r, &[v[3], v[7], v[11]]))
            }
        };
        Ok(ManifestRow {
            image: resolve(image, &r.base),
            scene: scene.to_string(),
            dataset,
            split,
            frame: frame.unwrap_or(u32::MAX), // filled from row order below
            width: width.unwrap_or(0),
            height: height.unwrap_or(0),
            intrinsics,
            depth: get("depth").map(|d| resolve(d, &r.base)),
            pose,
            stride: 1,
            source: r.source.to_string(),
            line: r.line,
        })
    }

    /// Reads the header of every image that needs it, in parallel.
    fn check_files(&self, rows: &mut [ManifestRow]) -> Vec<Option<String>> {
        rows.par_iter_mut()
            .map(|r| {
                if self.p.check_files == CheckFiles::Header(false) {
                    if r.width == 0 || r.height == 0 {
                        return Some(
                            "`width` and `height` are required when `check_files: false`".into(),
                        );
                    }
                    return None;
                }
                let size = if self.p.check_files == CheckFiles::Mode(CheckMode::Decode) {
                    crate::io::image::decode_rgb(&r.image).map(|i| (i.width, i.height))
                } else {
                    crate::io::image::image_size(&r.image)
                };
                match size {
                    Ok((w, h)) => {
                        if (r.width != 0 && r.width != w) || (r.height != 0 && r.height != h) {
                            return Some(format!(
                                "the CSV says {}x{} but `{}` is {w}x{h}",
                                r.width, r.height, r.image
                            ));
                        }
                        r.width = w;
                        r.height = h;
                        None
                    }
                    Err(e) => Some(e),
                }
            })
            .collect()
    }
}

fn rejected_table(rej: &[Rejected]) -> StageResult<Table> {
    let schema = Arc::new(Schema::new(vec![
        Field::new("source", DataType::Utf8, false),
        Field::new("line", DataType::UInt64, false),
        Field::new("image", DataType::Utf8, false),
        Field::new("reason", DataType::Utf8, false),
    ]));
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(
            rej.iter().map(|r| r.source.as_str()),
        )),
        Arc::new(UInt64Array::from_iter_values(rej.iter().map(|r| r.line))),
        Arc::new(StringArray::from_iter_values(
            rej.iter().map(|r| r.image.as_str()),
        )),
        Arc::new(StringArray::from_iter_values(
            rej.iter().map(|r| r.reason.as_str()),
        )),
    ];
    Ok(Table::from_batch(
        RecordBatch::try_new(schema, cols).map_err(|e| StageError::new(e.to_string()))?,
    ))
}

fn csvs_in(dir: &Path) -> StageResult<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| StageError::new(format!("cannot list `{}`: {e}", dir.display())))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|x| x.to_str())
                .map(|x| x.eq_ignore_ascii_case("csv"))
                .unwrap_or(false)
        })
        .collect();
    v.sort();
    if v.is_empty() {
        return Err(StageError::new(format!(
            "`{}` holds no .csv file",
            dir.display()
        )));
    }
    Ok(v)
}

impl Stage for Ingest {
    fn outputs(&self) -> Vec<OutputDecl> {
        vec![
            OutputDecl::new("manifest", "one row per image (schemas/manifest.md)"),
            OutputDecl::new(
                "rejected",
                "bad rows with their source, line and reason (empty with on_error: fail)",
            ),
        ]
    }
    fn plan(&self, ctx: &StageContext) -> StageResult<usize> {
        Ok(self.sources(ctx)?.len())
    }
    fn part_inputs(&self, ctx: &StageContext, _n: usize) -> StageResult<Option<Vec<PartInput>>> {
        let sources = self.sources(ctx)?;
        let mut out = Vec::with_capacity(sources.len());
        for src in &sources {
            let mut d = Digest::new();
            let label = match src {
                Source::Csv { path, display } => {
                    // The name is in the rows (`source`), so it is in the key with the content.
                    let content = pipeline::filehash::hash_file(path)
                        .unwrap_or_else(|e| format!("unreadable: {e}"));
                    d.field("csv", display).field("content", &content);
                    format!("CSV {display}")
                }
                Source::Dataset => {
                    d.field("dataset", &ctx.input_content("manifest")?);
                    format!("the dataset {}", ctx.dataset("manifest")?.name())
                }
            };
            out.push(PartInput {
                digest: d.finish(),
                label,
            });
        }
        Ok(Some(out))
    }
    fn plan_only_params(&self) -> &'static [&'static str] {
        // Which CSVs there are is in the parts' digests; each CSV's part keeps its key.
        &["also"]
    }
    fn check_parts(
        &self,
        _ctx: &StageContext,
        outputs: &IndexMap<String, Dataset>,
    ) -> StageResult<()> {
        let Some(m) = outputs.get("manifest") else {
            return Ok(());
        };
        if m.num_parts() < 2 {
            return Ok(());
        }
        across_csvs(m)
    }
    fn run_part(&self, ctx: &StageContext, part: usize, _n: usize) -> StageResult<PartOutput> {
        let mut raw = Vec::new();
        let mut unknown = Vec::new();
        let need_dataset = self.p.dataset.is_none();
        let sources = self.sources(ctx)?;
        match sources.get(part) {
            Some(Source::Csv { path, display }) => {
                read_csv(path, display, need_dataset, &mut raw, &mut unknown)?
            }
            Some(Source::Dataset) => {
                let d = ctx.dataset("manifest")?;
                dataset_rows(&d.read_all()?, &d.name(), &mut raw)?
            }
            None => {
                return Err(StageError::new(format!(
                    "part {part} of {} sources (this is a bug)",
                    sources.len()
                )))
            }
        }
        if !unknown.is_empty() {
            tracing::warn!(
                "ingest `{}`: ignoring unknown columns {}",
                ctx.stage,
                unknown
                    .iter()
                    .map(|c| format!("`{c}`"))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        let bar = ctx.bar(raw.len() as u64, "rows");
        let mut rejected: Vec<Rejected> = Vec::new();
        let mut rows: Vec<ManifestRow> = Vec::with_capacity(raw.len());
        let mut seen: HashMap<String, (String, u64)> = HashMap::with_capacity(raw.len());
        for r in &raw {
            match self.parse_row(r) {
                Ok(m) => {
                    if let Some((src, line)) = seen.get(&m.image) {
                        let at = if *src == m.source {
                            format!("line {line}")
                        } else {
                            format!("{src}:{line}")
                        };
                        rejected.push(Rejected {
                            source: m.source.clone(),
                            line: m.line,
                            image: m.image.clone(),
                            reason: format!("duplicate image `{}` (already at {at})", m.image),
                        });
                    } else {
                        seen.insert(m.image.clone(), (m.source.clone(), m.line));
                        rows.push(m);
                    }
                }
                Err(reason) => rejected.push(Rejected {
                    source: r.source.to_string(),
                    line: r.line,
                    image: r.get("image").unwrap_or_default().to_string(),
                    reason,
                }),
            }
            bar.inc(1);
        }
        bar.finish_and_clear();
        let file_errors = self.check_files(&mut rows);
        let mut kept = Vec::with_capacity(rows.len());
        for (r, e) in rows.into_iter().zip(file_errors) {
            match e {
                None => kept.push(r),
                Some(reason) => rejected.push(Rejected {
                    source: r.source.clone(),
                    line: r.line,
                    image: r.image.clone(),
                    reason,
                }),
            }
        }
        rejected.sort_by(|a, b| (&a.source, a.line).cmp(&(&b.source, b.line)));
        if !rejected.is_empty() && self.p.on_error == OnError::Fail {
            let mut msg = format!(
                "{} bad rows (set `on_error: skip` to ingest the rest):",
                rejected.len()
            );
            for r in rejected.iter().take(20) {
                msg.push_str(&format!("\n  {}:{}: {}", r.source, r.line, r.reason));
            }
            if rejected.len() > 20 {
                msg.push_str(&format!("\n  ... and {} more", rejected.len() - 20));
            }
            return Err(StageError::new(msg));
        }
        if !rejected.is_empty() {
            let first: Vec<String> = rejected
                .iter()
                .take(3)
                .map(|r| format!("{}:{}: {}", r.source, r.line, r.reason))
                .collect();
            tracing::warn!(
                "ingest `{}`: rejected {} of {} rows (`on_error: skip`; all in `{}.rejected`), e.g. {}",
                ctx.stage,
                rejected.len(),
                raw.len(),
                ctx.stage,
                first.join("; ")
            );
        }
        // Frames without a `frame` column take their order of appearance in the scene.
        let mut next: HashMap<(&str, &str), u32> = HashMap::new();
        let mut frames = Vec::with_capacity(kept.len());
        for r in kept.iter() {
            let n = next
                .entry((r.dataset.as_str(), r.scene.as_str()))
                .or_insert(0);
            let f = if r.frame == u32::MAX { *n } else { r.frame };
            *n = (*n).max(f.saturating_add(1));
            frames.push(f);
        }
        drop(next);
        for (r, f) in kept.iter_mut().zip(frames) {
            r.frame = f;
        }
        // Rows arrive grouped by scene in most CSVs: a stable sort on (dataset, scene, frame)
        // is then nearly linear; source order breaks the remaining ties.
        kept.sort_by(|a, b| (&a.dataset, &a.scene, a.frame).cmp(&(&b.dataset, &b.scene, b.frame)));
        let mut table = manifest::to_table(&kept)?;
        let before = kept.len();
        if let Some(w) = &self.p.where_ {
            table = pipeline::query::filter_where(&table, w)?;
        }
        let mut out = PartOutput::default();
        out.summary = json!({
            "rows": table.num_rows(), "rejected": rejected.len(),
            "filtered_out": before - table.num_rows(), "unknown_columns": unknown,
        });
        out.tables.insert("manifest".into(), table);
        out.tables
            .insert("rejected".into(), rejected_table(&rejected)?);
        Ok(out)
    }
    fn finish(
        &self,
        _ctx: &StageContext,
        parts: &[Value],
    ) -> StageResult<(Vec<(String, bytes::Bytes)>, Value)> {
        // One summary for the stage, as when it read every CSV in one part.
        let mut unknown: Vec<Value> = Vec::new();
        for p in parts {
            for c in p["unknown_columns"].as_array().into_iter().flatten() {
                if !unknown.contains(c) {
                    unknown.push(c.clone());
                }
            }
        }
        let summary = json!({
            "rows": sum_parts(parts, "rows"), "rejected": sum_parts(parts, "rejected"),
            "filtered_out": sum_parts(parts, "filtered_out"), "unknown_columns": unknown,
            "csvs": parts.len(),
        });
        Ok((Vec::new(), summary))
    }
}

/// What ingest reads as one part: each CSV is parsed, checked and reused on its own, so a new
/// dataset's CSV in the manifest folder leaves the other CSVs' parts as they were.
#[derive(Debug, Clone)]
enum Source {
    Csv {
        path: PathBuf,
        display: String,
    },
    /// A stage's manifest-shaped dataset (one part).
    Dataset,
}

impl Ingest {
    /// The `manifest` input's CSVs (a folder's in name order), then the `also` files.
    fn sources(&self, ctx: &StageContext) -> StageResult<Vec<Source>> {
        let mut v = match ctx.inputs.get("manifest") {
            Some(Input::Path(p)) if p.is_dir() => csvs_in(p)?
                .into_iter()
                .map(|f| Source::Csv {
                    display: f.display().to_string(),
                    path: f,
                })
                .collect(),
            Some(Input::Path(p)) => vec![Source::Csv {
                path: p.clone(),
                display: p.display().to_string(),
            }],
            Some(Input::Dataset(_)) => vec![Source::Dataset],
            None => return Err(StageError::new("input `manifest` is not connected")),
        };
        for a in &self.p.also {
            v.push(Source::Csv {
                path: ctx.resolve(a),
                display: a.clone(),
            });
        }
        Ok(v)
    }
}

/// The rules across CSVs that no CSV's part can check alone: an image is listed once, and a
/// scene's rows are in one CSV (frames without a `frame` column are numbered within their
/// CSV). Both are errors in either `on_error` mode: which of two files keeps a row is not a
/// choice a row-level `skip` can make.
fn across_csvs(m: &Dataset) -> StageResult<()> {
    let what = m.name();
    // Pass 1 over three columns, keyed by 64-bit hashes (a 667K-row manifest: no string
    // copies); a hash seen twice is confirmed on the strings in pass 2, which also reads
    // where the rows came from for the message.
    use std::hash::BuildHasher;
    let rs = std::hash::RandomState::new();
    let mut images: HashMap<u64, usize> = HashMap::with_capacity(m.num_rows() as usize);
    let mut scenes: HashMap<u64, usize> = HashMap::new();
    let mut suspects: Vec<usize> = Vec::new();
    for part in 0..m.num_parts() {
        let t = m.read_part_columns(part, &["image", "scene", "dataset"])?;
        let mut seen_here: std::collections::HashSet<u64> = std::collections::HashSet::new();
        for b in &t.batches {
            let image = crate::tables::columns::col::<StringArray>(b, "image", &what)?;
            let scene = crate::tables::columns::col::<StringArray>(b, "scene", &what)?;
            let dataset = crate::tables::columns::col::<StringArray>(b, "dataset", &what)?;
            for i in 0..b.num_rows() {
                let hi = rs.hash_one(image.value(i));
                if images.insert(hi, part).is_some() {
                    suspects.push(part);
                }
                let hs = rs.hash_one((dataset.value(i), scene.value(i)));
                if seen_here.insert(hs) {
                    if let Some(p0) = scenes.insert(hs, part) {
                        if p0 != part {
                            suspects.push(part);
                        }
                    }
                }
            }
        }
    }
    if suspects.is_empty() {
        return Ok(());
    }
    // Pass 2 (only when something looks wrong): every row with its strings.
    let mut images: HashMap<String, (String, u64)> = HashMap::new();
    let mut scenes: HashMap<(String, String), (usize, String)> = HashMap::new();
    let mut problems: Vec<String> = Vec::new();
    let mut count = 0usize;
    for part in 0..m.num_parts() {
        let t = m.read_part_columns(part, &["image", "scene", "dataset", "source", "line"])?;
        for b in &t.batches {
            let image = crate::tables::columns::col::<StringArray>(b, "image", &what)?;
            let scene = crate::tables::columns::col::<StringArray>(b, "scene", &what)?;
            let dataset = crate::tables::columns::col::<StringArray>(b, "dataset", &what)?;
            let source = crate::tables::columns::col::<StringArray>(b, "source", &what)?;
            let line = crate::tables::columns::col::<UInt64Array>(b, "line", &what)?;
            for i in 0..b.num_rows() {
                let (img, src, ln) = (image.value(i), source.value(i), line.value(i));
                if let Some((s0, l0)) = images.get(img) {
                    count += 1;
                    if problems.len() < 20 {
                        problems.push(format!(
                            "{src}:{ln}: image `{img}` is also listed at {s0}:{l0}"
                        ));
                    }
                } else {
                    images.insert(img.to_string(), (src.to_string(), ln));
                }
                let key = (dataset.value(i).to_string(), scene.value(i).to_string());
                match scenes.get(&key) {
                    Some((p0, s0)) if *p0 != part => {
                        count += 1;
                        if problems.len() < 20 {
                            problems.push(format!(
                                "{src}:{ln}: scene `{}` of dataset `{}` also has rows in {s0}",
                                key.1, key.0
                            ));
                        }
                        // Said once per pair of files.
                        scenes.insert(key, (part, src.to_string()));
                    }
                    Some(_) => {}
                    None => {
                        scenes.insert(key, (part, src.to_string()));
                    }
                }
            }
        }
    }
    if problems.is_empty() {
        return Ok(());
    }
    let mut msg = format!(
        "{count} rows break the rules across CSVs (an image is listed once; a scene's rows are \
         in one CSV; `on_error: skip` does not apply: fix the CSVs):"
    );
    for p in &problems {
        msg.push_str(&format!("\n  {p}"));
    }
    if count > problems.len() {
        msg.push_str(&format!("\n  ... and {} more", count - problems.len()));
    }
    Err(StageError::new(msg))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_csv_keeps_the_io_error_in_the_chain_and_the_message_as_it_was() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("nope.csv");
        let (mut rows, mut unknown) = (Vec::new(), Vec::new());
        let e = read_csv(&p, "nope.csv", true, &mut rows, &mut unknown).unwrap_err();
        assert!(e.to_string().starts_with("cannot read `nope.csv`: "), "{e}");
        // StageError -> csv::Error -> io::Error (NotFound), by type, not by text.
        let mut cause: Option<&(dyn std::error::Error + 'static)> = std::error::Error::source(&e);
        let mut found = None;
        while let Some(c) = cause {
            if let Some(io) = c.downcast_ref::<std::io::Error>() {
                found = Some(io.kind());
            }
            if let Some(csv) = c.downcast_ref::<csv::Error>() {
                if let csv::ErrorKind::Io(io) = csv.kind() {
                    found = Some(io.kind());
                }
            }
            cause = c.source();
        }
        assert_eq!(found, Some(std::io::ErrorKind::NotFound));
    }
}
