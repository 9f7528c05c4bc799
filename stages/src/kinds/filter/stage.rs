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
    part_summaries, Columns, Finished, InputSlot, OutputDecl, OutputSlot, ParamError, PartInput,
    PartOutput, Stage, StageContext, StageResult, TypedStage,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::params::FilterParams;
use crate::tables::masks::{to_table, MaskStats, ViewMask};
use crate::tables::views;

pub struct Filter {
    pub(super) p: FilterParams,
}

impl TypedStage for Filter {
    const KIND: &'static str = "filter";
    // 2: `edge` read as a tagged rule (a tolerance of another rule is an error), resolved params
    // recorded in that form; same masks.
    const VERSION: u32 = 2;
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
    fn parse_params(v: serde_json::Value) -> Result<FilterParams, ParamError> {
        FilterParams::parse(v)
    }
    fn new(p: FilterParams) -> Result<Self, ParamError> {
        p.check()?;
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
    fn edge_note(&self, s: &StageSummary, width: u64) -> Option<String> {
        let confident = s.pixels.saturating_sub(s.conf_dropped);
        let share = s.edge_dropped as f64 / confident.max(1) as f64;
        let rtol = self.p.rtol()?;
        if confident == 0 || share <= EDGE_SHARE_NOTE {
            return None;
        }
        let hint = if width > 0 && width < REFERENCE_WIDTH {
            format!(
                "; rtol is per pixel step, and rtol {} on the reference's {REFERENCE_WIDTH}-pixel-wide maps is rtol {:.2} on these {width}-pixel-wide ones",
                rtol,
                rtol as f64 * REFERENCE_WIDTH as f64 / width as f64
            )
        } else {
            String::new()
        };
        Some(format!(
            "the edge rule dropped {:.0}% of the confident pixels (rtol {}): at this resolution it removes slanted surfaces, not only depth edges{hint}",
            100.0 * share,
            rtol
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
        out.set_summary(&PartSummary {
            views: masks.len() as u64,
            pixels: masks.iter().map(|m| m.mask.len() as u64).sum(),
            valid: total(&|s| s.valid),
            conf_dropped: total(&|s| s.conf_dropped),
            edge_dropped: total(&|s| s.edge_dropped),
            depth_dropped: total(&|s| s.depth_dropped),
            max_width: masks.iter().map(|m| m.width as u64).max().unwrap_or(0),
        })?;
        out.tables.insert("masks".into(), to_table(&masks)?);
        Ok(out)
    }
    fn finish(&self, ctx: &StageContext, parts: &[serde_json::Value]) -> StageResult<Finished> {
        let parts = part_summaries::<PartSummary>(parts)?;
        let sum = |f: fn(&PartSummary) -> u64| parts.iter().map(f).sum();
        let mut s = StageSummary {
            views: sum(|p| p.views),
            pixels: sum(|p| p.pixels),
            valid: sum(|p| p.valid),
            conf_dropped: sum(|p| p.conf_dropped),
            edge_dropped: sum(|p| p.edge_dropped),
            depth_dropped: sum(|p| p.depth_dropped),
            valid_fraction: 0.0,
        };
        let width = parts.iter().map(|p| p.max_width).max().unwrap_or(0);
        if let Some(msg) = self.edge_note(&s, width) {
            tracing::info!("filter `{}`: {msg}", ctx.stage);
        }
        s.valid_fraction = s.valid as f64 / s.pixels.max(1) as f64;
        Finished::summary(&s)
    }
}

/// What a part records: pixel counts and the widest view's width.
#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct PartSummary {
    pub views: u64,
    pub pixels: u64,
    pub valid: u64,
    pub conf_dropped: u64,
    pub edge_dropped: u64,
    pub depth_dropped: u64,
    pub max_width: u64,
}

/// The stage's summary in `_stage.json`: the parts' counts summed.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct StageSummary {
    pub views: u64,
    pub pixels: u64,
    pub valid: u64,
    pub conf_dropped: u64,
    pub edge_dropped: u64,
    pub depth_dropped: u64,
    pub valid_fraction: f64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinds::filter::params::Edge;
    use ott3r_geom::edges::EdgeRule;
    use serde_json::json;

    #[test]
    fn params_are_checked() {
        let p = |k: usize, thr: f32| {
            <Filter as TypedStage>::parse_params(
                json!({"conf_threshold": thr, "edge": "depth", "rtol": 0.03, "kernel": k}),
            )
            .and_then(Filter::new)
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
                edge: match edge {
                    Edge::None => EdgeRule::None,
                    _ => EdgeRule::Depth { rtol: 0.03 },
                },
                kernel: 3,
            },
        };
        let stats = |edge_dropped: u64| StageSummary {
            pixels: 1000,
            conf_dropped: 200,
            edge_dropped,
            ..Default::default()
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
