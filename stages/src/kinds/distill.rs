//! The `distill` stage (dataset distillation): thins long sequences with a stride that grows
//! with scene length, keeps short scenes whole.

use pipeline::stage::{
    Columns, InputSlot, OutputDecl, OutputSlot, ParamError, PartOutput, Stage, StageContext,
    StageResult, TypedStage,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::tables::manifest;

/// Params of `distill`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct DistillParams {
    /// Frames kept per scene at most: a scene of T frames keeps every `ceil(T / max_frames)`-th
    /// frame starting with the first, so a 1000-frame scene with the default keeps 200 (stride
    /// 5) and a 20-frame scene is kept whole. Default 200.
    pub max_frames: usize,
    /// A fixed stride for every scene instead of the rule above. Default none.
    pub stride: Option<usize>,
    /// SQL predicate (polars) selecting the rows to keep before thinning. Default: all.
    #[serde(rename = "where")]
    pub where_: Option<String>,
}

impl Default for DistillParams {
    fn default() -> Self {
        DistillParams {
            max_frames: 200,
            stride: None,
            where_: None,
        }
    }
}

/// The stride for a scene of `t` frames: `ceil(t / max_frames)`, at least 1.
pub fn stride_for(t: usize, max_frames: usize) -> usize {
    t.div_ceil(max_frames.max(1)).max(1)
}

pub struct Distill {
    p: DistillParams,
}

impl TypedStage for Distill {
    const KIND: &'static str = "distill";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Thins long scenes with a stride that grows with scene length (ceil(T / max_frames)); short scenes stay whole.";
    const INPUTS: &'static [InputSlot] = &[InputSlot::new(
        "manifest",
        true,
        "a manifest table (`ingest`)",
    )];
    const OUTPUTS: &'static [OutputSlot] = &[OutputSlot {
        name: "manifest",
        doc: "the kept rows; `stride` says how many source frames each stands for",
        columns: Columns::Fixed(manifest::TABLE),
    }];
    type Params = DistillParams;
    fn new(p: DistillParams) -> Result<Self, ParamError> {
        if p.max_frames == 0 {
            return Err(ParamError::at("max_frames", "must be at least 1"));
        }
        if p.stride == Some(0) {
            return Err(ParamError::at("stride", "must be at least 1"));
        }
        Ok(Distill { p })
    }
}

impl Stage for Distill {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }
    fn plan(&self, _ctx: &StageContext) -> StageResult<usize> {
        Ok(1)
    }
    fn run_part(&self, ctx: &StageContext, _part: usize, _n: usize) -> StageResult<PartOutput> {
        let rows = manifest::read_input(ctx, "manifest", self.p.where_.as_deref())?;
        let mut kept = Vec::new();
        let (mut scenes, mut thinned) = (0usize, 0usize);
        for scene in manifest::scenes(&rows) {
            scenes += 1;
            let s = self
                .p
                .stride
                .unwrap_or_else(|| stride_for(scene.len(), self.p.max_frames));
            if s > 1 {
                thinned += 1;
            }
            for r in scene.iter().step_by(s) {
                let mut r = (*r).clone();
                r.stride = r.stride.saturating_mul(s as u32);
                kept.push(r);
            }
        }
        let mut out = PartOutput::default();
        out.summary = json!({"scenes": scenes, "scenes_thinned": thinned, "rows_in": rows.len(), "rows_out": kept.len()});
        out.tables
            .insert("manifest".into(), manifest::to_table(&kept)?);
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stride_grows_with_scene_length() {
        assert_eq!(stride_for(20, 200), 1);
        assert_eq!(stride_for(200, 200), 1);
        assert_eq!(stride_for(201, 200), 2);
        assert_eq!(stride_for(1000, 200), 5);
        assert_eq!(stride_for(1001, 200), 6);
        assert_eq!(stride_for(0, 200), 1);
    }
}
