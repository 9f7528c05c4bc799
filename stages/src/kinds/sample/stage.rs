//! The `sample` stage: groups of N views per sample from each scene, by the reference's
//! temporal / strided / mixed rules ([`super::sampling`]). Each sample's randomness comes from
//! (recipe seed, dataset/scene, sample index) only, so results do not depend on order,
//! filtering of other scenes, or sharding.

use std::sync::Arc;

use arrow::array::{
    ArrayRef, ListBuilder, RecordBatch, StringArray, StringBuilder, UInt32Array, UInt32Builder,
    UInt64Array,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use indexmap::IndexMap;
use pipeline::dataset::{Dataset, Table};
use pipeline::stage::{
    part_summaries, ColumnDocs, Columns, Finished, InputSlot, OutputDecl, OutputSlot, ParamError,
    PartInput, PartOutput, Stage, StageContext, StageError, StageResult, TableDoc, TypedStage,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::sampling::{self, Strategy};
use crate::rng::{derive_seed, Rng};
use crate::tables::manifest;

/// Which rule picks the views.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// N consecutive frames (small baseline).
    Temporal,
    /// Jittered linspace over the whole scene (wide baseline; what pose learning needs).
    Strided,
    /// Sample i is strided when floor((i+1) r) > floor(i r), temporal otherwise.
    #[default]
    Mixed,
    /// Every frame of the scene, in order, in windows of N frames where each window shares
    /// `overlap` frames with the one before (the last window ends at the last frame). For
    /// inference on long sequences: each window fits in memory, and the shared frames let
    /// `export` chain the windows into one world frame by Sim3. `max_samples` does not apply.
    Chunks,
}

/// Scenes with fewer frames than `views`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum ShortScenes {
    /// Leave them out; their count is in the stage summary (`skipped_short_scenes`).
    #[default]
    Skip,
    /// One sample with all of the scene's frames (fewer than `views`).
    Fewer,
}

/// Params of `sample`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct SampleParams {
    /// Views per sample (N). Default 20 (the reference).
    pub views: usize,
    /// `temporal`, `strided` or `mixed`. Default `mixed`.
    pub strategy: Mode,
    /// Share of strided samples for `mixed` (hard ratio r, 0..1). Default 0.5.
    pub hard_ratio: f64,
    /// Strided jitter as a fraction of the bin width (T-1)/(N-1). Default 0.35.
    pub jitter: f64,
    /// Jitter of the redraws when indices collide. Default 0.40 (the reference).
    pub retry_jitter: f64,
    /// Samples per scene: min(max_samples, passes · floor(T / N)). Default 10.
    pub max_samples: usize,
    /// How many times a scene's frames are sampled: `passes · floor(T / N)` samples before the
    /// `max_samples` cap, each a fresh draw of its own seed (so the first floor(T / N) are the
    /// same with any `passes`). Above 1, frames appear in several samples: more distinct view
    /// sets (and view pairs for the camera loss) from the same frames. Default 1 (the
    /// reference: a scene is not sampled more densely than its frames support).
    pub passes: usize,
    /// Apply `passes` to the scenes of this split only (e.g. `train`: more training samples,
    /// the held-out samples as they are); the others get one pass. Default: every split.
    pub passes_split: Option<String>,
    /// Scenes shorter than `views`: `skip` (default) or `fewer`.
    pub short_scenes: ShortScenes,
    /// `chunks`: frames each window shares with the previous one (at least 1, below `views`).
    /// Default 4.
    pub overlap: usize,
    /// SQL predicate (polars) on the manifest selecting the frames to sample from. Default: all.
    #[serde(rename = "where")]
    pub where_: Option<String>,
    /// Hold out the last fraction of every `holdout_from` scene's frames (0..0.5) as samples of
    /// split `holdout_split`, e.g. a validation set for `train`'s `select_split` that is
    /// neither trained on nor the test set. `views` frames between the two parts are sampled
    /// by neither, so no held-out frame is within one temporal window of a training frame.
    /// Default 0: no holdout.
    pub holdout_tail: f64,
    /// The split whose scenes lose their tail to the holdout. Default `train`.
    pub holdout_from: String,
    /// The held-out samples' split (their ids end `/<split>/NNNN`). Default `val`.
    pub holdout_split: String,
}

impl Default for SampleParams {
    fn default() -> Self {
        SampleParams {
            views: 20,
            strategy: Mode::default(),
            hard_ratio: 0.5,
            jitter: 0.35,
            retry_jitter: 0.40,
            max_samples: 10,
            passes: 1,
            passes_split: None,
            short_scenes: ShortScenes::default(),
            overlap: 4,
            where_: None,
            holdout_tail: 0.0,
            holdout_from: "train".into(),
            holdout_split: "val".into(),
        }
    }
}

pub struct Sample {
    p: SampleParams,
}

impl TypedStage for Sample {
    const KIND: &'static str = "sample";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Groups of N views per sample from each scene: temporal, strided (jittered linspace) or mixed (Bresenham interleaving at hard ratio r).";
    const INPUTS: &'static [InputSlot] = &[InputSlot::new(
        "manifest",
        true,
        "a manifest table (`ingest` or `distill`)",
    )];
    const USES_SEED: bool = true;
    const OUTPUTS: &'static [OutputSlot] = &[OutputSlot {
        name: "samples",
        doc: "one row per sample: its views, seed and strategy",
        columns: Columns::Fixed(SAMPLES_TABLE),
    }];
    type Params = SampleParams;
    fn new(p: SampleParams) -> Result<Self, ParamError> {
        if p.views == 0 {
            return Err(ParamError::at("views", "must be at least 1"));
        }
        if p.passes == 0 {
            return Err(ParamError::at("passes", "must be at least 1"));
        }
        if p.passes > 1 && p.strategy == Mode::Chunks {
            return Err(ParamError::at("passes", "does not apply to `strategy: chunks` (its windows cover the frames once, in order)"));
        }
        if !(0.0..=1.0).contains(&p.hard_ratio) {
            return Err(ParamError::at("hard_ratio", "must be in [0, 1]"));
        }
        if p.strategy == Mode::Chunks && (p.overlap == 0 || p.overlap >= p.views) {
            return Err(ParamError::at("overlap", "with `strategy: chunks`, overlap must be at least 1 and below `views` (windows are chained by their shared frames)"));
        }
        if !(0.0..0.5).contains(&p.holdout_tail) {
            return Err(ParamError::at(
                "holdout_tail",
                "must be in [0, 0.5) (a fraction of each scene's frames)",
            ));
        }
        if p.holdout_tail > 0.0 && p.holdout_from == p.holdout_split {
            return Err(ParamError::at(
                "holdout_split",
                "must differ from `holdout_from` (the held-out samples need their own split)",
            ));
        }
        if !(0.0..=0.5).contains(&p.jitter) || !(0.0..=0.5).contains(&p.retry_jitter) {
            return Err(ParamError::at(
                "jitter",
                "jitter and retry_jitter must be in [0, 0.5] (a fraction of the bin width)",
            ));
        }
        Ok(Sample { p })
    }
}

/// What each column of [`samples_schema`] means.
pub const SAMPLES_COLUMNS: ColumnDocs = &[
    (&["sample_id"], "`<dataset>/<scene>/<sample_index, 4 digits>` (held-out tail: `<dataset>/<scene>/<holdout_split>/<index>`); unique"),
    (&["dataset", "scene", "split"], "from the manifest (`holdout_split` for a held-out tail's samples)"),
    (&["sample_index"], "index of the sample within its scene (0-based)"),
    (&["strategy"], "`temporal`, `strided`, or `chunk` (`strategy: chunks`: consecutive windows sharing `overlap` frames, for inference on long sequences)"),
    (&["seed"], "the sample's seed: blake3(recipe seed, `dataset/scene`, sample_index), first 8 bytes LE"),
    (&["views"], "number of views (N, fewer only with `short_scenes: fewer`)"),
    (&["positions"], "positions of the views in the scene's frame order (0..T-1), ascending"),
    (&["frames"], "the manifest `frame` values of those views"),
    (&["images"], "their image paths"),
];

/// The `sample.samples` layout.
pub const SAMPLES_TABLE: TableDoc = TableDoc {
    schema: samples_schema,
    columns: &[SAMPLES_COLUMNS],
    notes: Some("schemas/samples.md"),
};

pub fn samples_schema() -> SchemaRef {
    let list = |t: DataType| DataType::List(Arc::new(Field::new("item", t, true)));
    Arc::new(Schema::new(vec![
        Field::new("sample_id", DataType::Utf8, false),
        Field::new("dataset", DataType::Utf8, false),
        Field::new("scene", DataType::Utf8, false),
        Field::new("split", DataType::Utf8, false),
        Field::new("sample_index", DataType::UInt32, false),
        Field::new("strategy", DataType::Utf8, false),
        Field::new("seed", DataType::UInt64, false),
        Field::new("views", DataType::UInt32, false),
        Field::new("positions", list(DataType::UInt32), false),
        Field::new("frames", list(DataType::UInt32), false),
        Field::new("images", list(DataType::Utf8), false),
    ]))
}

impl Stage for Sample {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }
    /// One part per part of the manifest (`ingest` writes one per CSV, each holding whole
    /// scenes; sampling is per scene), so a new CSV samples only its own scenes.
    fn plan(&self, ctx: &StageContext) -> StageResult<usize> {
        Ok(ctx.dataset("manifest")?.num_parts().max(1))
    }
    fn part_inputs(&self, ctx: &StageContext, n: usize) -> StageResult<Option<Vec<PartInput>>> {
        let ds = ctx.dataset("manifest")?;
        Ok(Some(
            (0..n)
                .map(|i| {
                    let content = ds.record.parts.get(i).map_or("", |f| f.blake3.as_str());
                    PartInput {
                        digest: pipeline::fingerprint::Digest::new()
                            .field("manifest part", content)
                            .finish(),
                        label: format!("manifest part {i}"),
                    }
                })
                .collect(),
        ))
    }
    fn check_parts(
        &self,
        _ctx: &StageContext,
        outputs: &IndexMap<String, Dataset>,
    ) -> StageResult<()> {
        match outputs.get("samples") {
            Some(d) if d.num_parts() > 1 => scenes_in_one_part(d),
            _ => Ok(()),
        }
    }
    fn finish(&self, _ctx: &StageContext, parts: &[Value]) -> StageResult<Finished> {
        let parts = part_summaries::<Counts>(parts)?;
        let sum = |f: fn(&Counts) -> u64| parts.iter().map(f).sum();
        Finished::summary(&Counts {
            samples: sum(|c| c.samples),
            strided: sum(|c| c.strided),
            temporal: sum(|c| c.temporal),
            scenes: sum(|c| c.scenes),
            skipped_short_scenes: sum(|c| c.skipped_short_scenes),
        })
    }
    fn run_part(&self, ctx: &StageContext, part: usize, _n: usize) -> StageResult<PartOutput> {
        let rows = manifest::read_input_part(ctx, "manifest", part, self.p.where_.as_deref())?;
        let ratio = match self.p.strategy {
            Mode::Temporal => 0.0,
            Mode::Strided => 1.0,
            Mode::Mixed => self.p.hard_ratio,
            Mode::Chunks => 0.0,
        };
        let seed = ctx.seed.unwrap_or(0);
        let n = self.p.views;
        let mut columns = SampleColumns::default();
        let (mut skipped, mut scenes, mut strided) = (0usize, 0usize, 0usize);
        let mut segments = Vec::new();
        for scene in manifest::scenes(&rows) {
            scenes += 1;
            let key = format!("{}/{}", scene[0].dataset, scene[0].scene);
            segments.extend(self.holdout(ctx.stage, &key, scene)?);
        }
        for segment in &segments {
            let (scene, split, key, _) = segment;
            let t = scene.len();
            let windows =
                (self.p.strategy == Mode::Chunks).then(|| sampling::chunks(t, n, self.p.overlap));
            let count = match &windows {
                Some(w) => w.len(),
                None => self.samples_in(t, split, &mut skipped),
            };
            for i in 0..count {
                let s = derive_seed(seed, key, i as u64);
                let (strategy, picked) = match &windows {
                    Some(w) => ("chunk", w[i].clone()),
                    None => self.pick(t, i, ratio, s),
                };
                if strategy == Strategy::Strided.as_str() {
                    strided += 1;
                }
                columns.push(segment, i, strategy, s, &picked);
            }
        }
        let b = columns.finish()?;
        let mut out = PartOutput::default();
        out.set_summary(&Counts {
            samples: b.num_rows() as u64,
            strided: strided as u64,
            temporal: if self.p.strategy == Mode::Chunks {
                0
            } else {
                (b.num_rows() - strided) as u64
            },
            scenes: scenes as u64,
            skipped_short_scenes: skipped as u64,
        })?;
        if skipped > 0 {
            tracing::info!("sample `{}`: skipped {skipped} scenes shorter than {n} frames (short_scenes: skip)", ctx.stage);
        }
        out.tables.insert("samples".into(), Table::from_batch(b));
        Ok(out)
    }
}

/// The `samples` table's columns, a sample at a time.
#[derive(Default)]
struct SampleColumns {
    ids: Vec<String>,
    ds: Vec<String>,
    sc: Vec<String>,
    sp: Vec<String>,
    idx: Vec<u32>,
    strat: Vec<&'static str>,
    seeds: Vec<u64>,
    views: Vec<u32>,
    positions: ListBuilder<UInt32Builder>,
    frames: ListBuilder<UInt32Builder>,
    images: ListBuilder<StringBuilder>,
}

impl SampleColumns {
    /// Sample `i` of a segment, its frames `picked` from the segment's.
    fn push(
        &mut self,
        segment: &Segment,
        i: usize,
        strategy: &'static str,
        seed: u64,
        picked: &[usize],
    ) {
        let (scene, split, key, offset) = segment;
        self.ids.push(format!("{key}/{i:04}"));
        self.ds.push(scene[0].dataset.clone());
        self.sc.push(scene[0].scene.clone());
        self.sp.push(split.clone());
        self.idx.push(i as u32);
        self.strat.push(strategy);
        self.seeds.push(seed);
        self.views.push(picked.len() as u32);
        for &f in picked {
            self.positions.values().append_value((offset + f) as u32);
            self.frames.values().append_value(scene[f].frame);
            self.images.values().append_value(&scene[f].image);
        }
        self.positions.append(true);
        self.frames.append(true);
        self.images.append(true);
    }

    fn finish(mut self) -> StageResult<RecordBatch> {
        let cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(self.ids)),
            Arc::new(StringArray::from(self.ds)),
            Arc::new(StringArray::from(self.sc)),
            Arc::new(StringArray::from(self.sp)),
            Arc::new(UInt32Array::from(self.idx)),
            Arc::new(StringArray::from(self.strat)),
            Arc::new(UInt64Array::from(self.seeds)),
            Arc::new(UInt32Array::from(self.views)),
            Arc::new(self.positions.finish()),
            Arc::new(self.frames.finish()),
            Arc::new(self.images.finish()),
        ];
        let schema = samples_schema();
        // The list builders name their item field `item` and make it nullable, like the schema.
        RecordBatch::try_new(schema, cols).map_err(|e| StageError::new(e.to_string()))
    }
}

/// What a part records and, summed over the parts, the stage's summary in `_stage.json`.
#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct Counts {
    pub samples: u64,
    pub strided: u64,
    pub temporal: u64,
    pub scenes: u64,
    pub skipped_short_scenes: u64,
}

/// Frames sampled as one scene: rows, split, sample-id prefix, position of the first row in
/// the scene.
type Segment<'r> = (Vec<&'r manifest::ManifestRow>, String, String, usize);

impl Sample {
    /// How many samples a scene of `t` frames (not in chunks) gives; a short scene skipped
    /// counts in `skipped`.
    fn samples_in(&self, t: usize, split: &str, skipped: &mut usize) -> usize {
        let n = self.p.views;
        if t < n {
            match self.p.short_scenes {
                ShortScenes::Skip => {
                    *skipped += 1;
                    0
                }
                ShortScenes::Fewer => 1,
            }
        } else {
            let passes = match &self.p.passes_split {
                Some(only) if *only != split => 1,
                _ => self.p.passes,
            };
            sampling::samples_per_scene(t, n, passes, self.p.max_samples)
        }
    }

    /// Sample `i` of a scene of `t` frames, drawn from its own seed `s`.
    fn pick(&self, t: usize, i: usize, ratio: f64, s: u64) -> (&'static str, Vec<usize>) {
        let mut rng = Rng::new(s);
        let spec = sampling::sample(
            t,
            self.p.views,
            i,
            ratio,
            self.p.jitter,
            self.p.retry_jitter,
            &mut rng,
        );
        (spec.strategy.as_str(), spec.frames)
    }

    /// A scene's frames as sampled: the whole scene under its own split and key, or, with
    /// `holdout_tail` on a `holdout_from` scene, its head (same key) and its tail (split
    /// `holdout_split`, key `<scene>/<split>`), `views` frames apart.
    fn holdout<'r>(
        &self,
        stage: &str,
        key: &str,
        scene: Vec<&'r manifest::ManifestRow>,
    ) -> StageResult<Vec<Segment<'r>>> {
        let split = scene[0].split.clone();
        if self.p.holdout_tail <= 0.0 || split != self.p.holdout_from {
            return Ok(vec![(scene, split, key.to_string(), 0)]);
        }
        let t = scene.len();
        let tail = ((t as f64 * self.p.holdout_tail).round() as usize).max(1);
        let gap = self.p.views;
        if tail + gap >= t {
            return Err(StageError::new(format!(
                "sample `{stage}`: scene `{key}` has {t} frames: a held-out tail of {tail} \
                 (holdout_tail {}) and a gap of {gap} (views) leave none to train on",
                self.p.holdout_tail
            )));
        }
        let head = scene[..t - tail - gap].to_vec();
        let held = scene[t - tail..].to_vec();
        let hs = self.p.holdout_split.clone();
        Ok(vec![
            (head, split, key.to_string(), 0),
            (held, hs.clone(), format!("{key}/{hs}"), t - tail),
        ])
    }
}

/// A scene whose manifest rows sit in two parts of the manifest would be sampled twice, each
/// time from part of its frames: refused, naming the scene and the parts.
fn scenes_in_one_part(d: &Dataset) -> StageResult<()> {
    let what = d.name();
    let mut at: std::collections::HashMap<(String, String), usize> = Default::default();
    for part in 0..d.num_parts() {
        let t = d.read_part_columns(part, &["dataset", "scene"])?;
        for b in &t.batches {
            let ds = crate::tables::columns::col::<StringArray>(b, "dataset", &what)?;
            let sc = crate::tables::columns::col::<StringArray>(b, "scene", &what)?;
            for i in 0..b.num_rows() {
                let key = (ds.value(i).to_string(), sc.value(i).to_string());
                if let Some(p0) = at.insert(key.clone(), part) {
                    if p0 != part {
                        return Err(StageError::new(format!(
                            "scene `{}` of dataset `{}` has rows in parts {p0} and {part} of the \
                             manifest input: `sample` reads each part on its own (`ingest` keeps \
                             a scene in one part; run the manifest through `ingest`)",
                            key.1, key.0
                        )));
                    }
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use pipeline::dataset::{encode_parquet, FileRecord, OutputRecord};
    use pipeline::store::Store;

    /// A dataset of `dataset`/`scene` rows, one part per slice.
    fn parts(dir: &std::path::Path, slices: &[&[(&str, &str)]]) -> Dataset {
        let store = Store::open(&dir.display().to_string()).unwrap();
        let schema = Arc::new(Schema::new(vec![
            Field::new("dataset", DataType::Utf8, false),
            Field::new("scene", DataType::Utf8, false),
        ]));
        let mut files = Vec::new();
        for (i, rows) in slices.iter().enumerate() {
            let cols: Vec<ArrayRef> = vec![
                Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.0))),
                Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.1))),
            ];
            let t = Table::from_batch(RecordBatch::try_new(schema.clone(), cols).unwrap());
            let bytes = encode_parquet(&t, &[]).unwrap();
            let key = format!("s/part-{i}.parquet");
            let blake3 = pipeline::fingerprint::hash_bytes(&bytes);
            let len = bytes.len() as u64;
            let e_tag = store.put(&key, bytes).unwrap();
            files.push(FileRecord {
                key,
                rows: rows.len() as u64,
                bytes: len,
                blake3,
                e_tag,
            });
        }
        let record = OutputRecord {
            rows: files.iter().map(|f| f.rows).sum(),
            content: String::new(),
            parts: files,
        };
        Dataset::new(&store, "s", "samples", record)
    }

    #[test]
    fn a_scene_in_two_parts_is_refused_naming_it_and_the_parts() {
        let dir = tempfile::tempdir().unwrap();
        let ok = parts(
            dir.path(),
            &[&[("a", "s0"), ("a", "s0")], &[("a", "s1"), ("b", "s0")]],
        );
        scenes_in_one_part(&ok).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let bad = parts(dir.path(), &[&[("a", "s0")], &[("b", "s1"), ("a", "s0")]]);
        let e = scenes_in_one_part(&bad).unwrap_err().to_string();
        assert!(
            e.contains("scene `s0` of dataset `a` has rows in parts 0 and 1"),
            "{e}"
        );
    }
}
