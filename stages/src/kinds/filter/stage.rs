//! The `filter` stage: which teacher pixels are good enough to train on.
//!
//! Per pixel, keep = `sigmoid(conf) > conf_threshold`, not a depth edge (`edge: depth`, the
//! OTT3R reference: `(max z - min z) / z > rtol` over a k x k window of confident pixels), or
//! not a depth-and-normal edge (`edge: depth_normal`, pi3's newer rule), and a finite point
//! with z > 0. The teacher's maps are not rewritten: the output is a bit-packed mask per view
//! plus its statistics, so changing a threshold reruns this cheap stage and what follows,
//! never the teacher. One part per teacher part. Schema: `schemas/filter.md`.

use pipeline::stage::{
    InputSlot, OutputDecl, ParamError, PartInput, PartOutput, Stage, StageContext, StageResult,
    TypedStage,
};
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::tables::masks::{to_table, MaskStats, ViewMask};
use crate::tables::views;

/// Which edges are removed from the confident pixels.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Edge {
    /// `(max z - min z) / z > rtol` over the window (the OTT3R reference).
    #[default]
    Depth,
    /// Depth edges that are also normal edges (> `normal_tol_deg`): pi3's `depth_normal_edge`.
    DepthNormal,
    /// Confidence only.
    None,
}

fn d_thr() -> f32 {
    0.1
}
fn d_rtol() -> f32 {
    0.03
}
fn d_ntol() -> f32 {
    5.0
}
fn d_k() -> usize {
    3
}

/// Params of `filter`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FilterParams {
    /// Keep pixels with sigmoid(conf) above this (0..1). Default 0.1.
    #[serde(default = "d_thr")]
    pub conf_threshold: f32,
    /// `depth` (default), `depth_normal` or `none`.
    #[serde(default)]
    pub edge: Edge,
    /// Relative depth tolerance of the edge test. Default 0.03.
    #[serde(default = "d_rtol")]
    pub rtol: f32,
    /// Normal-angle tolerance in degrees (`depth_normal` only). Default 5.
    #[serde(default = "d_ntol")]
    pub normal_tol_deg: f32,
    /// Odd window size of the edge test. Default 3.
    #[serde(default = "d_k")]
    pub kernel: usize,
}

pub struct Filter {
    pub(super) p: FilterParams,
}

impl TypedStage for Filter {
    const KIND: &'static str = "filter";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Per-pixel validity of the teacher's labels (confidence threshold and depth / depth-normal edges) as bit-packed masks with per-view statistics.";
    const INPUTS: &'static [InputSlot] = &[InputSlot {
        name: "teacher",
        required: true,
        doc: "the teacher's views (`teacher`)",
    }];
    type Params = FilterParams;
    fn new(p: FilterParams) -> Result<Self, ParamError> {
        let bad = |k: &str, m: &str| {
            Err(ParamError {
                path: vec![k.into()],
                msg: m.into(),
            })
        };
        if !(0.0..1.0).contains(&p.conf_threshold) {
            return bad("conf_threshold", "must be in [0, 1)");
        }
        if !(p.rtol > 0.0 && p.rtol.is_finite()) {
            return bad("rtol", "must be a positive number");
        }
        if !(p.normal_tol_deg > 0.0 && p.normal_tol_deg < 180.0) {
            return bad("normal_tol_deg", "must be in (0, 180) degrees");
        }
        if p.kernel.is_multiple_of(2) || p.kernel > 15 {
            return bad("kernel", "must be odd and at most 15");
        }
        Ok(Filter { p })
    }
}

impl Stage for Filter {
    fn outputs(&self) -> Vec<OutputDecl> {
        vec![OutputDecl::new(
            "masks",
            "one row per (sample, view): bit-packed validity mask and counts (schemas/filter.md)",
        )]
    }
    fn plan(&self, ctx: &StageContext) -> StageResult<usize> {
        Ok(ctx.dataset("teacher")?.num_parts().max(1))
    }
    /// Part i masks the views of teacher part i and nothing else.
    fn part_inputs(&self, ctx: &StageContext, n: usize) -> StageResult<Option<Vec<PartInput>>> {
        let ds = ctx.dataset("teacher")?;
        Ok(Some(
            (0..n)
                .map(|i| PartInput {
                    digest: ds
                        .record
                        .parts
                        .get(i)
                        .map_or_else(String::new, |f| f.blake3.clone()),
                    label: format!("teacher part {i}"),
                })
                .collect(),
        ))
    }
    fn run_part(&self, ctx: &StageContext, part: usize, _n: usize) -> StageResult<PartOutput> {
        let ds = ctx.dataset("teacher")?;
        let views = if part < ds.num_parts() {
            views::from_table(&ds.read_part(part)?)?
        } else {
            Vec::new()
        };
        let masks: Vec<ViewMask> = views
            .par_iter()
            .map(|v| self.view_mask(v))
            .collect::<Result<_, _>>()?;
        let total = |f: &dyn Fn(&MaskStats) -> u64| masks.iter().map(|m| f(&m.stats)).sum::<u64>();
        let mut out = PartOutput::default();
        out.summary = json!({
            "views": masks.len(),
            "pixels": masks.iter().map(|m| m.mask.len() as u64).sum::<u64>(),
            "valid": total(&|s| s.valid),
            "conf_dropped": total(&|s| s.conf_dropped),
            "edge_dropped": total(&|s| s.edge_dropped),
            "depth_dropped": total(&|s| s.depth_dropped),
        });
        out.tables.insert("masks".into(), to_table(&masks)?);
        Ok(out)
    }
    fn finish(
        &self,
        _ctx: &StageContext,
        parts: &[serde_json::Value],
    ) -> StageResult<(Vec<(String, bytes::Bytes)>, serde_json::Value)> {
        let keys = [
            "views",
            "pixels",
            "valid",
            "conf_dropped",
            "edge_dropped",
            "depth_dropped",
        ];
        let mut s = serde_json::Map::new();
        for k in keys {
            s.insert(k.into(), json!(pipeline::stage::sum_parts(parts, k)));
        }
        let px = s["pixels"].as_u64().unwrap_or(0).max(1) as f64;
        s.insert(
            "valid_fraction".into(),
            json!(s["valid"].as_u64().unwrap_or(0) as f64 / px),
        );
        Ok((Vec::new(), serde_json::Value::Object(s)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn params_are_checked() {
        let p = |k: usize, thr: f32| {
            Filter::new(FilterParams {
                conf_threshold: thr,
                edge: Edge::Depth,
                rtol: 0.03,
                normal_tol_deg: 5.0,
                kernel: k,
            })
        };
        assert_eq!(p(4, 0.1).err().unwrap().path, vec!["kernel"]);
        assert_eq!(p(3, 1.5).err().unwrap().path, vec!["conf_threshold"]);
        assert!(p(5, 0.0).is_ok());
    }
}
