//! The `filter` stage: which teacher pixels are good enough to train on.
//!
//! Per pixel, keep = `sigmoid(conf) > conf_threshold`, not a depth edge (`edge: depth`, the
//! OTT3R reference: `(max z - min z) / z > rtol` over a k x k window of confident pixels), or
//! not a depth-and-normal edge (`edge: depth_normal`, pi3's newer rule), and a finite point
//! with z > 0. The teacher's maps are not rewritten: the output is a bit-packed mask per view
//! plus its statistics, so changing a threshold reruns this cheap stage and what follows,
//! never the teacher. One part per teacher part. Columns: `crate::tables::masks`;
//! rules: `schemas/filter.md`.

use pipeline::stage::{
    Columns, InputSlot, OutputDecl, OutputSlot, ParamError, PartInput, PartOutput, Stage,
    StageContext, StageResult, TypedStage,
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
    const INPUTS: &'static [InputSlot] = &[InputSlot::new(
        "teacher",
        true,
        "the teacher's views (`teacher`)",
    )];
    const OUTPUTS: &'static [OutputSlot] = &[OutputSlot {
        name: "masks",
        doc: "one row per (sample, view): bit-packed validity mask and counts",
        columns: Columns::Fixed(crate::tables::masks::TABLE),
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

/// Above this share of the confident pixels, the edge rule is removing surfaces, not edges.
const EDGE_SHARE_NOTE: f64 = 0.25;

impl Filter {
    /// The edge test compares depths one pixel apart, so its meaning depends on the resolution:
    /// a plane tilted by `a` from the image plane changes depth by about `tan(a)` times the
    /// window's angle, and at 112 pixels across that angle is 4.6x the reference's at 518
    /// (measured on 7-Scenes at 112x84 with rtol 0.03: 42% of all pixels dropped as edges,
    /// against 7% at rtol 0.14). Says so, as a note, when the rule drops a large share of the
    /// confident pixels: on that data training on the dropped pixels did not change held-out
    /// depth (docs/results/2026-12-18-7scenes.md, "The edge filter drops half the pixels"), so
    /// it is information, not a fault.
    fn edge_note(
        &self,
        s: &serde_json::Map<String, serde_json::Value>,
        width: u64,
    ) -> Option<String> {
        let get = |k: &str| s.get(k).and_then(|v| v.as_u64()).unwrap_or(0);
        let confident = get("pixels").saturating_sub(get("conf_dropped"));
        let share = get("edge_dropped") as f64 / confident.max(1) as f64;
        if self.p.edge == Edge::None || confident == 0 || share <= EDGE_SHARE_NOTE {
            return None;
        }
        let hint = if width > 0 && width < REFERENCE_WIDTH {
            format!(
                "; rtol is per pixel step, and rtol {} on the reference's {REFERENCE_WIDTH}-pixel-wide maps is rtol {:.2} on these {width}-pixel-wide ones",
                self.p.rtol,
                self.p.rtol as f64 * REFERENCE_WIDTH as f64 / width as f64
            )
        } else {
            String::new()
        };
        Some(format!(
            "the edge rule dropped {:.0}% of the confident pixels (rtol {}): at this resolution it removes slanted surfaces, not only depth edges{hint}",
            100.0 * share,
            self.p.rtol
        ))
    }
}

/// The width of the reference's teacher maps (pi3 at 518x224), for which rtol 0.03 was chosen.
const REFERENCE_WIDTH: u64 = 518;

impl Stage for Filter {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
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
            "max_width": masks.iter().map(|m| m.width).max().unwrap_or(0),
        });
        out.tables.insert("masks".into(), to_table(&masks)?);
        Ok(out)
    }
    fn finish(
        &self,
        ctx: &StageContext,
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
        let width = parts
            .iter()
            .filter_map(|p| p.get("max_width").and_then(|w| w.as_u64()))
            .max()
            .unwrap_or(0);
        if let Some(msg) = self.edge_note(&s, width) {
            tracing::info!("filter `{}`: {msg}", ctx.stage);
        }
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

    #[test]
    fn a_rule_that_drops_surfaces_is_named_with_the_rtol_of_the_same_angle() {
        let f = |edge: Edge| Filter {
            p: FilterParams {
                conf_threshold: 0.1,
                edge,
                rtol: 0.03,
                normal_tol_deg: 5.0,
                kernel: 3,
            },
        };
        let stats = |edge_dropped: u64| {
            json!({"pixels": 1000, "conf_dropped": 200, "edge_dropped": edge_dropped})
                .as_object()
                .unwrap()
                .clone()
        };
        // 400 of the 800 confident pixels: half.
        let msg = f(Edge::Depth).edge_note(&stats(400), 112).unwrap();
        assert!(msg.contains("dropped 50% of the confident pixels"), "{msg}");
        assert!(
            msg.contains("is rtol 0.14 on these 112-pixel-wide ones"),
            "{msg}"
        );
        // At the reference's width there is no other rtol to suggest.
        let msg = f(Edge::Depth).edge_note(&stats(400), 518).unwrap();
        assert!(!msg.contains("per pixel step"), "{msg}");
        // A quarter or less is what edges cost; `none` drops nothing by edges.
        assert!(f(Edge::Depth).edge_note(&stats(200), 112).is_none());
        assert!(f(Edge::None).edge_note(&stats(400), 112).is_none());
    }
}
