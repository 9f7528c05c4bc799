//! The `eval` stage: the paper's metrics for a set of predictions (a training cache written by
//! `quantize` from any teacher or model) against ground truth from a manifest (depth, poses,
//! intrinsics): per sample, monocular depth (AbsRel, delta < 1.25 after median and after IRLS
//! scale), relative pose over all view pairs (RRA / RTA at 5, 15, 30 degrees, AUC@30, medians)
//! and multi-view reconstruction (Umeyama Sim3 on valid correspondences, point-to-point ICP,
//! accuracy / completion / normal consistency). Output `samples`: one row per sample
//! (`crate::tables::eval`, rendered in `docs/reference/`); the stage summary holds the means.

use std::sync::Arc;

use pipeline::dataset::read_commit;
use pipeline::stage::{
    part_summaries, Columns, Finished, InputSlot, OutputDecl, OutputSlot, ParamError, PartOutput,
    Stage, StageContext, StageError, StageResult, TypedStage,
};
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::score::eval_sample;
use crate::tables::cache::CacheReader;
use crate::tables::eval::{samples_table, SampleEval, SUMMARY};
use crate::tables::manifest_index::ManifestIndex;

/// Params of `eval`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct EvalParams {
    /// Evaluate the samples of this split (`null` = all). Default `test`.
    pub split: Option<String>,
    /// ICP correspondence threshold in the ground truth's unit (0.1 m; 100 for DTU's mm).
    pub icp_threshold: f64,
    /// Reconstruction uses at most this many correspondences per sample (every k-th valid
    /// pixel, deterministic), since ICP and normals cost O(n log n). Default 20000.
    pub max_points: usize,
}

impl Default for EvalParams {
    fn default() -> Self {
        EvalParams {
            split: Some("test".into()),
            icp_threshold: 0.1,
            max_points: 20_000,
        }
    }
}

pub struct Eval {
    p: EvalParams,
    by_image: std::sync::OnceLock<Arc<ManifestIndex>>,
}

impl TypedStage for Eval {
    const KIND: &'static str = "eval";
    // 2: rotation errors from normalised quaternions (errors under 2 degrees read 0 on scaled rotations).
    const VERSION: u32 = 2;
    const DOC: &'static str = "Depth (AbsRel, delta<1.25; median and IRLS scale), relative pose (RRA/RTA/AUC) and reconstruction (Sim3 + ICP, accuracy / completion / normal consistency) of cached predictions against the manifest's ground truth, per sample.";
    const INPUTS: &'static [InputSlot] = &[
        InputSlot::new(
            "predictions",
            true,
            "a training cache (`quantize`) of the model to evaluate",
        ),
        InputSlot::new(
            "ground_truth",
            true,
            "a manifest with depth, poses and intrinsics",
        ),
    ];
    const OUTPUTS: &'static [OutputSlot] = &[OutputSlot {
        name: "samples",
        doc: "one row per evaluated sample: depth, relative-pose and reconstruction metrics",
        columns: Columns::Fixed(crate::tables::eval::TABLE),
    }];
    type Params = EvalParams;
    fn new(p: EvalParams) -> Result<Self, ParamError> {
        if !(p.icp_threshold > 0.0) {
            return Err(ParamError::at("icp_threshold", "must be positive"));
        }
        if p.max_points < 10 {
            return Err(ParamError::at("max_points", "must be at least 10"));
        }
        Ok(Eval {
            p,
            by_image: std::sync::OnceLock::new(),
        })
    }
}

impl Eval {
    /// The ground truth by image path, read once per process (parts share it).
    fn ground_truth(&self, ctx: &StageContext) -> StageResult<Arc<ManifestIndex>> {
        crate::tables::manifest_index::by_image(ctx, "ground_truth", &self.by_image)
    }
}

impl Stage for Eval {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }
    /// One part per part of the predictions cache (a teacher part: samples of one scene), so a
    /// grown corpus scores only its new samples.
    fn plan(&self, ctx: &StageContext) -> StageResult<usize> {
        Ok(ctx.dataset("predictions")?.num_parts().max(1))
    }
    /// Part i reads cache part i (views and index) and, for the images it names, their
    /// ground-truth rows and full-resolution depth maps.
    fn part_inputs(
        &self,
        ctx: &StageContext,
        n: usize,
    ) -> StageResult<Option<Vec<pipeline::stage::PartInput>>> {
        let views = ctx.dataset("predictions")?;
        let index = read_commit(ctx.store, &views.stage)?
            .and_then(|c| c.outputs.get("index").cloned())
            .ok_or_else(|| {
                StageError::new(format!(
                    "`{}` is not a cache (`quantize`) commit with an `index` output",
                    views.stage
                ))
            })?;
        let gt = self.ground_truth(ctx)?;
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            let mut d = pipeline::fingerprint::Digest::new();
            d.field(
                "views",
                views.record.parts.get(i).map_or("", |f| f.blake3.as_str()),
            );
            d.field(
                "index",
                index.parts.get(i).map_or("", |f| f.blake3.as_str()),
            );
            let mut depth = Vec::new();
            if i < views.num_parts() {
                let mut images = crate::filedeps::text_column(views, i, "image")?;
                images.sort();
                images.dedup();
                for img in &images {
                    match gt.digest_row(img, &mut d) {
                        Some(dp) => depth.extend(dp.map(str::to_string)),
                        None => {
                            d.field("row", &format!("{img}: missing"));
                        }
                    }
                }
            }
            crate::filedeps::digest(&mut d, "depth", depth.iter().map(String::as_str));
            out.push(pipeline::stage::PartInput {
                digest: d.finish(),
                label: format!("cache part {i}"),
            });
        }
        Ok(Some(out))
    }
    fn run_part(&self, ctx: &StageContext, part: usize, _n: usize) -> StageResult<PartOutput> {
        let cache = CacheReader::from_dataset(ctx.dataset("predictions")?)?;
        let ids: Vec<String> = match &self.p.split {
            Some(s) => cache.select(&format!("split = '{}'", s.replace('\'', "''")))?,
            None => cache.sample_ids().map(str::to_string).collect(),
        };
        let ids: Vec<String> = ids
            .into_iter()
            .filter(|id| cache.entry(id).is_some_and(|e| e.part as usize == part))
            .collect();
        let by_image = self.ground_truth(ctx)?;
        let bar = ctx.bar(ids.len() as u64, "samples");
        let evals: Vec<SampleEval> = ids
            .par_iter()
            .map(|id| {
                let s = cache.read_sample(id)?;
                let e = eval_sample(
                    &s,
                    by_image.as_ref(),
                    self.p.icp_threshold,
                    self.p.max_points,
                );
                bar.inc(1);
                e
            })
            .collect::<StageResult<_>>()?;
        bar.finish_and_clear();
        let n = evals.len().max(1) as f64;
        let mean = |f: &dyn Fn(&SampleEval) -> f64| evals.iter().map(f).sum::<f64>() / n;
        let mut out = PartOutput::default();
        out.set_summary(&Means {
            samples: evals.len() as u64,
            abs_rel_median: mean(&|e| e.abs_rel_median),
            delta1_median: mean(&|e| e.delta1_median),
            abs_rel_irls: mean(&|e| e.abs_rel_irls),
            delta1_irls: mean(&|e| e.delta1_irls),
            rra30: mean(&|e| e.rra[2]),
            rta30: mean(&|e| e.rta[2]),
            auc30: mean(&|e| e.auc30),
            acc: mean(&|e| e.acc),
            comp: mean(&|e| e.comp),
            nc: mean(&|e| e.nc),
        })?;
        out.tables.insert("samples".into(), samples_table(&evals)?);
        Ok(out)
    }
    /// The means over every evaluated sample: the parts' means weighted by their samples.
    fn finish(&self, _ctx: &StageContext, parts: &[serde_json::Value]) -> StageResult<Finished> {
        let parts = part_summaries::<Means>(parts)?;
        let total: u64 = parts.iter().map(|p| p.samples).sum();
        let mut means = [0.0; SUMMARY.len()];
        for (k, m) in means.iter_mut().enumerate() {
            let sum: f64 = parts
                .iter()
                .filter(|p| p.samples > 0)
                .map(|p| p.metrics()[k] * p.samples as f64)
                .sum();
            *m = sum / total.max(1) as f64;
        }
        Finished::summary(&Means::from_metrics(total, means))
    }
}

/// A part's means over its samples and, weighted by the parts' samples, the stage's summary
/// in `_stage.json`. A mean over no finite value is NaN, which JSON records as `null`.
#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct Means {
    pub samples: u64,
    #[serde(deserialize_with = "nan_if_null")]
    pub abs_rel_median: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub delta1_median: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub abs_rel_irls: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub delta1_irls: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub rra30: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub rta30: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub auc30: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub acc: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub comp: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub nc: f64,
}

impl Means {
    /// The means in [`SUMMARY`] order.
    fn metrics(&self) -> [f64; SUMMARY.len()] {
        [
            self.abs_rel_median,
            self.delta1_median,
            self.abs_rel_irls,
            self.delta1_irls,
            self.rra30,
            self.rta30,
            self.auc30,
            self.acc,
            self.comp,
            self.nc,
        ]
    }
    fn from_metrics(samples: u64, m: [f64; SUMMARY.len()]) -> Means {
        let [abs_rel_median, delta1_median, abs_rel_irls, delta1_irls, rra30, rta30, auc30, acc, comp, nc] =
            m;
        Means {
            samples,
            abs_rel_median,
            delta1_median,
            abs_rel_irls,
            delta1_irls,
            rra30,
            rta30,
            auc30,
            acc,
            comp,
            nc,
        }
    }
}

/// Serializing NaN gives `null`; reading it back gives NaN again.
fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}
