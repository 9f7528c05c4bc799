//! The `quantize` stage: teacher views + filter masks -> the compact training cache.
//!
//! One part per teacher part; inside a part, one Parquet row group per sample, and the
//! `index` output says which part and row group hold each sample, so a reader fetches one
//! sample without scanning the cache. Non-finite teacher output is rejected with the sample
//! and view named; nothing is stored silently.

use pipeline::dataset::Table;
use pipeline::stage::{
    part_summaries, Columns, Finished, InputSlot, OutputDecl, OutputSlot, ParamError, PartInput,
    PartOutput, Stage, StageContext, StageError, StageResult, TypedStage,
};
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use ott3r_geom::Intrinsics;

use crate::tables::cache::codec::{self, ViewMaps};
use crate::tables::cache::table::{self, CacheRow, IndexEntry, ViewMeta};
use crate::tables::masks::{self, ViewMask};
use crate::tables::views::{self, TeacherView};

/// Params of `quantize`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct QuantizeParams {
    /// zstd level of the coded maps (1..=19; higher is smaller and slower to write, reading
    /// speed barely changes). Default 3.
    pub level: i32,
}

impl Default for QuantizeParams {
    fn default() -> Self {
        QuantizeParams { level: 3 }
    }
}

pub struct Quantize {
    p: QuantizeParams,
}

impl TypedStage for Quantize {
    const KIND: &'static str = "quantize";
    // 2: `index` no longer stores `part` (its own part is the part of `views`), so a part
    // reused at another position is still right.
    const VERSION: u32 = 2;
    const DOC: &'static str = "The training cache: per view, log-depth, pinhole-residual rays and confidence coded within 5e-4 x depth and 1/1022, the mask, the exact pose and queryable metadata; one row group per sample plus an index for random access.";
    const INPUTS: &'static [InputSlot] = &[
        InputSlot::new("teacher", true, "the teacher's views (`teacher`)"),
        InputSlot::new("filter", true, "the masks of those views (`filter`)"),
    ];
    const OUTPUTS: &'static [OutputSlot] = &[
        OutputSlot {
            name: "views",
            doc: "one row per (sample, view): metadata, exact pose and coded maps",
            columns: Columns::Fixed(crate::tables::cache::table::TABLE),
        },
        OutputSlot {
            name: "index",
            doc: "one row per sample: where `views` holds it (part and row group)",
            columns: Columns::Fixed(crate::tables::cache::table::INDEX_TABLE),
        },
    ];
    type Params = QuantizeParams;
    fn new(p: QuantizeParams) -> Result<Self, ParamError> {
        if !(1..=19).contains(&p.level) {
            return Err(ParamError::at("level", "must be in 1..=19"));
        }
        Ok(Quantize { p })
    }
}

/// Statistics of a view's valid depths: (min, median, max).
fn depth_stats(v: &TeacherView, mask: &[bool]) -> (Option<f64>, Option<f64>, Option<f64>) {
    let mut z: Vec<f32> = v
        .local_points
        .iter()
        .zip(mask)
        .filter(|(_, &m)| m)
        .map(|(p, _)| p[2])
        .collect();
    if z.is_empty() {
        return (None, None, None);
    }
    let n = z.len();
    let (lo, hi) = z
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    // Lower median for even counts: a value that exists in the map.
    let (_, med, _) = z.select_nth_unstable_by((n - 1) / 2, |a, b| a.total_cmp(b));
    (Some(lo as f64), Some(*med as f64), Some(hi as f64))
}

/// Codes one view (`level` = zstd level).
pub fn encode_view(v: &TeacherView, m: &ViewMask, level: i32) -> StageResult<CacheRow> {
    v.check_finite()?;
    if (m.sample_id.as_str(), m.view, m.width, m.height)
        != (v.sample_id.as_str(), v.view, v.width, v.height)
    {
        return Err(StageError::new(format!(
            "{}: the filter's mask is for sample `{}` view {} ({}x{}), not this {}x{} view; rerun `filter`",
            v.label(), m.sample_id, m.view, m.width, m.height, v.width, v.height
        )));
    }
    let maps = ViewMaps {
        width: v.width as usize,
        height: v.height as usize,
        local_points: &v.local_points,
        conf_logits: &v.conf,
        mask: &m.mask,
    };
    let code = codec::encode(&maps, level).map_err(|e| StageError::with_source(v.label(), e))?;
    let (depth_min, depth_median, depth_max) = depth_stats(v, &m.mask);
    let [ax, bx, ay, by] = code.ray_model;
    let intrinsics = (ax != 0.0 && ay != 0.0).then(|| Intrinsics {
        fx: 1.0 / ax,
        fy: 1.0 / ay,
        cx: -bx / ax,
        cy: -by / ay,
    });
    Ok(CacheRow {
        meta: ViewMeta {
            sample_id: v.sample_id.clone(),
            view: v.view,
            dataset: v.dataset.clone(),
            scene: v.scene.clone(),
            split: v.split.clone(),
            strategy: v.strategy.clone(),
            image: v.image.clone(),
            frame: v.frame,
            width: v.width,
            height: v.height,
            image_width: v.image_width,
            image_height: v.image_height,
            pose: v.pose,
            valid_fraction: m.valid_fraction,
            mean_conf: m.mean_conf,
            depth_min,
            depth_median,
            depth_max,
            intrinsics,
            model: v.model.clone(),
        },
        code,
    })
}

/// Groups consecutive rows of one sample (the teacher writes a sample's views together).
pub fn group_by_sample(rows: Vec<CacheRow>) -> Vec<Vec<CacheRow>> {
    let mut out: Vec<Vec<CacheRow>> = Vec::new();
    for r in rows {
        match out.last_mut() {
            Some(g) if g[0].meta.sample_id == r.meta.sample_id => g.push(r),
            _ => out.push(vec![r]),
        }
    }
    out
}

impl Stage for Quantize {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }
    fn plan(&self, ctx: &StageContext) -> StageResult<usize> {
        let (t, f) = (ctx.dataset("teacher")?, ctx.dataset("filter")?);
        if t.num_parts() != f.num_parts() {
            return Err(StageError::new(format!(
                "`{}` has {} parts but `{}` has {}: the filter must run on this teacher output",
                t.name(),
                t.num_parts(),
                f.name(),
                f.num_parts()
            )));
        }
        Ok(t.num_parts().max(1))
    }
    /// Part i codes teacher part i with filter part i, and nothing in it names its position.
    fn part_inputs(&self, ctx: &StageContext, n: usize) -> StageResult<Option<Vec<PartInput>>> {
        let (t, f) = (ctx.dataset("teacher")?, ctx.dataset("filter")?);
        let h = |d: &pipeline::dataset::Dataset, i: usize| {
            d.record
                .parts
                .get(i)
                .map_or_else(String::new, |f| f.blake3.clone())
        };
        Ok(Some(
            (0..n)
                .map(|i| PartInput {
                    digest: format!("{}:{}", h(t, i), h(f, i)),
                    label: format!("teacher part {i}"),
                })
                .collect(),
        ))
    }
    fn run_part(&self, ctx: &StageContext, part: usize, _n: usize) -> StageResult<PartOutput> {
        let (t, f) = (ctx.dataset("teacher")?, ctx.dataset("filter")?);
        let (views, masks) = if part < t.num_parts() {
            (
                views::from_table(&t.read_part(part)?)?,
                masks::from_table(&f.read_part(part)?)?,
            )
        } else {
            (Vec::new(), Vec::new())
        };
        if views.len() != masks.len() {
            return Err(StageError::new(format!(
                "part {part}: {} teacher views but {} masks; rerun `filter`",
                views.len(),
                masks.len()
            )));
        }
        let bar = ctx.bar(views.len() as u64, "views");
        let rows: Vec<CacheRow> = views
            .par_iter()
            .zip(masks.par_iter())
            .map(|(v, m)| {
                let r = encode_view(v, m, self.p.level);
                bar.inc(1);
                r
            })
            .collect::<StageResult<_>>()?;
        bar.finish_and_clear();
        let groups = group_by_sample(rows);
        let mut batches = Vec::with_capacity(groups.len());
        let mut index = Vec::with_capacity(groups.len());
        let mut coded = 0u64;
        for (rg, g) in groups.iter().enumerate() {
            let bytes: u64 = g.iter().map(|r| r.code.bytes() as u64).sum();
            coded += bytes;
            index.push(IndexEntry {
                sample_id: g[0].meta.sample_id.clone(),
                part: part as u32,
                row_group: rg as u32,
                views: g.len() as u32,
                bytes,
            });
            batches.push(table::to_batch(g)?);
        }
        let mut cache = Table::new(table::schema(), batches);
        cache.props = Some(table::writer_props());
        cache.row_group_per_batch = true;
        let mut out = PartOutput::default();
        out.set_summary(&PartSummary {
            samples: groups.len() as u64,
            views: views.len() as u64,
            coded_bytes: coded,
            pixels: views.iter().map(|v| v.pixels() as u64).sum(),
        })?;
        out.tables.insert("views".into(), cache);
        out.tables.insert(
            "index".into(),
            Table::from_batch(table::index_batch(&index)?),
        );
        Ok(out)
    }
    fn finish(&self, _ctx: &StageContext, parts: &[serde_json::Value]) -> StageResult<Finished> {
        let parts = part_summaries::<PartSummary>(parts)?;
        let sum = |f: fn(&PartSummary) -> u64| parts.iter().map(f).sum::<u64>();
        let (views, bytes, px) = (sum(|p| p.views), sum(|p| p.coded_bytes), sum(|p| p.pixels));
        Finished::summary(&StageSummary {
            samples: sum(|p| p.samples),
            views,
            coded_bytes: bytes,
            bytes_per_view: if views > 0 {
                bytes as f64 / views as f64
            } else {
                0.0
            },
            bits_per_pixel: if px > 0 {
                8.0 * bytes as f64 / px as f64
            } else {
                0.0
            },
        })
    }
}

/// What a part records.
#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct PartSummary {
    pub samples: u64,
    pub views: u64,
    pub coded_bytes: u64,
    pub pixels: u64,
}

/// The stage's summary in `_stage.json`.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct StageSummary {
    pub samples: u64,
    pub views: u64,
    pub coded_bytes: u64,
    pub bytes_per_view: f64,
    pub bits_per_pixel: f64,
}
