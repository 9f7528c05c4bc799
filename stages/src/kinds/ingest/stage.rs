//! The `ingest` stage: manifest CSVs (or a stage's manifest-shaped dataset) -> the manifest
//! table. Every row is checked; bad rows are reported with their CSV line.

use std::collections::HashMap;
use std::path::PathBuf;

use indexmap::IndexMap;
use pipeline::dataset::Dataset;
use pipeline::fingerprint::Digest;
use pipeline::stage::{
    part_summaries, Columns, Finished, Input, InputSlot, OutputDecl, OutputSlot, ParamError,
    PartInput, PartOutput, Stage, StageContext, StageError, StageResult, TypedStage,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::across::across_csvs;
use super::csv::{csvs_in, dataset_rows, read_csv, RawRow};
use super::rows::{rejected_table, Rejected};
use crate::io::video::VideoSampling;
use crate::tables::manifest::{self, ManifestRow, OnError};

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

/// Params of `ingest`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct IngestParams {
    /// `fail` (default) or `skip` bad rows into `rejected`.
    pub on_error: OnError,
    /// `true`: check that each image exists and read its size from the file header (no
    /// decode). `decode`: decode every image once (catches truncated files with a valid
    /// header). `false`: the CSV must give `width` and `height` and no file is opened. Default
    /// true.
    pub check_files: CheckFiles,
    /// Dataset name for CSVs without a `dataset` column. Default: the column is required.
    pub dataset: Option<String>,
    /// Split for CSVs without a `split` column. Default `train`.
    pub split: String,
    /// More CSV files, ingested after the `manifest` input (relative to the recipe). Default none.
    pub also: Vec<String>,
    /// SQL predicate (polars) on the manifest columns keeping a subset, e.g.
    /// `dataset = 'scannet' AND split = 'train'`. Default: keep all.
    #[serde(rename = "where")]
    pub where_: Option<String>,
    /// Rows whose `image` is a video (`.mp4`, `.mov`, `.mkv`, `.webm`): which frames become
    /// rows, e.g. `{every: 10}` (default), `{fps: 2}`, with `max_side: 1024` to shrink large
    /// frames. Frames are decoded by the `ffmpeg` program into this stage's `frames/` folder,
    /// keyed by the video's content. Default `{every: 10}`.
    pub video: VideoSampling,
}

impl Default for IngestParams {
    fn default() -> Self {
        IngestParams {
            on_error: OnError::default(),
            check_files: CheckFiles::Header(true),
            dataset: None,
            split: "train".into(),
            also: Vec::new(),
            where_: None,
            video: VideoSampling::default(),
        }
    }
}

pub struct Ingest {
    pub(super) p: IngestParams,
}

impl TypedStage for Ingest {
    const KIND: &'static str = "ingest";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Reads manifest CSVs (image path, scene, dataset; optional split, frame, width, height, fx, fy, cx, cy or K, depth, pose) into the manifest table, checking every row; a row whose image is a video becomes one row per kept frame (decoded by ffmpeg).";
    const INPUTS: &'static [InputSlot] = &[InputSlot::new(
        "manifest",
        true,
        "a manifest CSV, a folder of them, or a stage's dataset with the same columns",
    )];
    const OUTPUTS: &'static [OutputSlot] = &[
        OutputSlot {
            name: "manifest",
            doc: "one row per image",
            columns: Columns::Fixed(manifest::TABLE),
        },
        OutputSlot {
            name: "rejected",
            doc: "bad rows with their source, line and reason (empty with on_error: fail)",
            columns: Columns::Fixed(super::rows::REJECTED_TABLE),
        },
    ];
    type Params = IngestParams;
    fn new(p: IngestParams) -> Result<Self, ParamError> {
        if let Err(msg) = p.video.tag() {
            return Err(ParamError::at("video", msg));
        }
        Ok(Ingest { p })
    }
}

impl Stage for Ingest {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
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
                    // Its videos' frames are in its rows: their content and the sampling
                    // are in the key (a CSV of images keeps the key it had).
                    let videos = super::video::videos_named(path, display);
                    if !videos.is_empty() {
                        let tag = self.p.video.tag().unwrap_or_default();
                        d.field("video_sampling", &tag);
                        for v in &videos {
                            let c = pipeline::filehash::hash_named(v)
                                .unwrap_or_else(|e| format!("unreadable: {e}"));
                            d.field("video", v).field("content", &c);
                        }
                    }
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
        // Which CSVs there are is in the parts' digests; each CSV's part keeps its key. The
        // video sampling is in the digest of the CSVs that name videos.
        &["also", "video"]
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
        let (raw, unknown) = self.read_part(ctx, part)?;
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
        let (rows, mut rejected) = self.parse_rows(ctx, &raw);
        let videos = super::video::expand(ctx, &self.p.video, rows)?;
        let rows = videos.rows;
        rejected.extend(videos.rejected);
        let mut kept = self.keep_readable(rows, &mut rejected);
        rejected.sort_by(|a, b| (&a.source, a.line).cmp(&(&b.source, b.line)));
        self.check_rejected(ctx, &rejected, raw.len())?;
        number_frames(&mut kept);
        // Rows arrive grouped by scene in most CSVs: a stable sort on (dataset, scene, frame)
        // is then nearly linear; source order breaks the remaining ties.
        kept.sort_by(|a, b| (&a.dataset, &a.scene, a.frame).cmp(&(&b.dataset, &b.scene, b.frame)));
        let mut table = manifest::to_table(&kept)?;
        let before = kept.len();
        if let Some(w) = &self.p.where_ {
            table = pipeline::query::filter_where(&table, w)?;
        }
        let mut out = PartOutput::default();
        let mut summary = PartSummary {
            rows: table.num_rows() as u64,
            rejected: rejected.len() as u64,
            filtered_out: (before - table.num_rows()) as u64,
            unknown_columns: unknown,
            videos: None,
        };
        if videos.decoded + videos.reused > 0 {
            // Whether frames were decoded now or found is the run's story, not the part's.
            tracing::info!(
                "ingest `{}`: {} video(s) decoded, {} found decoded by an earlier run",
                ctx.stage,
                videos.decoded,
                videos.reused
            );
            summary.videos = Some((videos.decoded + videos.reused) as u64);
        }
        out.set_summary(&summary)?;
        out.stored = videos.stored;
        out.tables.insert("manifest".into(), table);
        out.tables
            .insert("rejected".into(), rejected_table(&rejected)?);
        Ok(out)
    }
    fn finish(&self, _ctx: &StageContext, parts: &[Value]) -> StageResult<Finished> {
        let parts = part_summaries::<PartSummary>(parts)?;
        // One summary for the stage, as when it read every CSV in one part.
        let mut unknown: Vec<String> = Vec::new();
        for c in parts.iter().flat_map(|p| &p.unknown_columns) {
            if !unknown.contains(c) {
                unknown.push(c.clone());
            }
        }
        let sum = |f: fn(&PartSummary) -> u64| parts.iter().map(f).sum();
        let videos: u64 = parts.iter().filter_map(|p| p.videos).sum();
        Finished::summary(&StageSummary {
            rows: sum(|p| p.rows),
            rejected: sum(|p| p.rejected),
            filtered_out: sum(|p| p.filtered_out),
            unknown_columns: unknown,
            csvs: parts.len() as u64,
            videos: (videos > 0).then_some(videos),
        })
    }
}

/// What a part (one CSV) records.
#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct PartSummary {
    pub rows: u64,
    pub rejected: u64,
    pub filtered_out: u64,
    pub unknown_columns: Vec<String>,
    /// Videos whose frames the part's rows use, when there are any.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub videos: Option<u64>,
}

/// The stage's summary in `_stage.json`.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct StageSummary {
    pub rows: u64,
    pub rejected: u64,
    pub filtered_out: u64,
    pub unknown_columns: Vec<String>,
    pub csvs: u64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub videos: Option<u64>,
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
    /// The raw rows of this part's source and the columns it does not know.
    fn read_part(
        &self,
        ctx: &StageContext,
        part: usize,
    ) -> StageResult<(Vec<RawRow>, Vec<String>)> {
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
        Ok((raw, unknown))
    }

    /// Each raw row parsed, or rejected (a bad row, or an image already seen).
    fn parse_rows(&self, ctx: &StageContext, raw: &[RawRow]) -> (Vec<ManifestRow>, Vec<Rejected>) {
        let bar = ctx.bar(raw.len() as u64, "rows");
        let mut rejected: Vec<Rejected> = Vec::new();
        let mut rows: Vec<ManifestRow> = Vec::with_capacity(raw.len());
        let mut seen: HashMap<String, (String, u64)> = HashMap::with_capacity(raw.len());
        for r in raw {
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
                    reason: reason.to_string(),
                }),
            }
            bar.inc(1);
        }
        bar.finish_and_clear();
        (rows, rejected)
    }

    /// The rows whose files pass the checks; the others go to `rejected`.
    fn keep_readable(
        &self,
        mut rows: Vec<ManifestRow>,
        rejected: &mut Vec<Rejected>,
    ) -> Vec<ManifestRow> {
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
        kept
    }

    /// Fails on a rejected row under `on_error: fail`, else warns of them.
    fn check_rejected(
        &self,
        ctx: &StageContext,
        rejected: &[Rejected],
        rows: usize,
    ) -> StageResult<()> {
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
                rows,
                ctx.stage,
                first.join("; ")
            );
        }
        Ok(())
    }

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

/// Frames without a `frame` column take their order of appearance in the scene.
fn number_frames(kept: &mut [ManifestRow]) {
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
}
