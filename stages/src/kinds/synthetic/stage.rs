//! The `synthetic` stage itself (params, parts, artifacts).

use bytes::Bytes;
use pipeline::stage::{
    part_summaries, Columns, Finished, InputSlot, OutputDecl, OutputSlot, ParamError, PartInput,
    PartOutput, Stage, StageContext, StageError, StageResult, TypedStage,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use ott3r_geom::CamToWorld;

use super::render;
use super::scene::{self, SceneKind};
use crate::io::depth::npy_f32;
use crate::rng::derive_seed;
use crate::tables::manifest::{self, ManifestRow};

/// Params of `synthetic`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct SyntheticParams {
    /// Number of scenes (one part each). Default 4.
    pub scenes: usize,
    /// Frames per scene. Default 40.
    pub frames: usize,
    /// Image width in pixels. Default 224.
    pub width: u32,
    /// Image height in pixels. Default 168.
    pub height: u32,
    /// Scene types, used in turn: `room` (walk-through, small baselines) and `object` (orbit,
    /// wide baselines). Default `[room, object]`.
    pub kinds: Vec<SceneKind>,
    /// The last this-many scenes get split `test`, the others `train`. Default 1. Adding
    /// scenes moves the test split; a growing corpus wants `test_every`.
    pub test_scenes: usize,
    /// Instead of `test_scenes`: every k-th scene (indices k-1, 2k-1, ...) is `test`, so
    /// adding scenes never changes an existing scene's split (nor its part). Default: unset.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub test_every: Option<usize>,
    /// Dataset name in the manifest. Default `synthetic`.
    pub dataset: String,
}

impl Default for SyntheticParams {
    fn default() -> Self {
        SyntheticParams {
            scenes: 4,
            frames: 40,
            width: 224,
            height: 168,
            kinds: vec![SceneKind::Room, SceneKind::Object],
            test_scenes: 1,
            test_every: None,
            dataset: "synthetic".into(),
        }
    }
}

pub struct Synthetic {
    p: SyntheticParams,
}

impl TypedStage for Synthetic {
    const KIND: &'static str = "synthetic";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Procedural rooms and object orbits with exact depth, poses and intrinsics; RGB PNGs, float32 depth .npy and manifest rows.";
    const INPUTS: &'static [InputSlot] = &[];
    const USES_SEED: bool = true;
    const OUTPUTS: &'static [OutputSlot] = &[OutputSlot {
        name: "frames",
        doc: "one row per rendered frame, with the manifest columns",
        columns: Columns::Fixed(manifest::TABLE),
    }];
    type Params = SyntheticParams;
    fn new(p: SyntheticParams) -> Result<Self, ParamError> {
        if p.scenes == 0 || p.frames == 0 {
            return Err(ParamError::at(
                "scenes",
                "`scenes` and `frames` must be at least 1",
            ));
        }
        if p.width < 8 || p.height < 8 || p.width > 4096 || p.height > 4096 {
            return Err(ParamError::at(
                "width",
                "`width` and `height` must be in 8..=4096",
            ));
        }
        if p.kinds.is_empty() {
            return Err(ParamError::at("kinds", "name at least one scene kind"));
        }
        if p.test_every == Some(0) {
            return Err(ParamError::at("test_every", "must be at least 1"));
        }
        Ok(Synthetic { p })
    }
}

impl Synthetic {
    fn split(&self, i: usize) -> &'static str {
        let test = match self.p.test_every {
            Some(k) => (i + 1).is_multiple_of(k),
            None => i + self.p.test_scenes >= self.p.scenes,
        };
        if test {
            "test"
        } else {
            "train"
        }
    }
    fn scene_name(&self, i: usize) -> String {
        let kind = self.p.kinds[i % self.p.kinds.len()];
        format!(
            "{}{i:03}",
            match kind {
                SceneKind::Room => "room",
                SceneKind::Object => "object",
            }
        )
    }
}

impl Stage for Synthetic {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }
    fn plan(&self, _ctx: &StageContext) -> StageResult<usize> {
        Ok(self.p.scenes)
    }
    /// Scene i depends on its index (name, kind, seed) and its split only; the scene count
    /// decides which parts exist (and, with `test_scenes`, the splits, which are in the key).
    fn part_inputs(&self, _ctx: &StageContext, n: usize) -> StageResult<Option<Vec<PartInput>>> {
        Ok(Some(
            (0..n)
                .map(|i| PartInput {
                    digest: format!("{i}:{}:{}", self.scene_name(i), self.split(i)),
                    label: format!("scene {}", self.scene_name(i)),
                })
                .collect(),
        ))
    }
    fn plan_only_params(&self) -> &'static [&'static str] {
        &["scenes", "test_scenes", "test_every"]
    }
    fn run_part(&self, ctx: &StageContext, part: usize, _n: usize) -> StageResult<PartOutput> {
        let kind = self.p.kinds[part % self.p.kinds.len()];
        let name = self.scene_name(part);
        let seed = derive_seed(ctx.seed.unwrap_or(0), "synthetic", part as u64);
        let sc = scene::generate(kind, seed, self.p.frames, self.p.width, self.p.height);
        let split = self.split(part);
        let mut out = PartOutput::default();
        let mut rows = Vec::with_capacity(sc.cameras.len());
        let mut csv =
            String::from("image,scene,dataset,split,frame,width,height,fx,fy,cx,cy,depth,pose\n");
        let bar = ctx.bar(sc.cameras.len() as u64, "frames");
        for (f, cam) in sc.cameras.iter().enumerate() {
            let frame = render::render(&sc, cam);
            let rgb_key = format!("scenes/{name}/rgb/{f:04}.png");
            let depth_key = format!("scenes/{name}/depth/{f:04}.npy");
            out.artifacts
                .push((rgb_key.clone(), Bytes::from(render::encode_png_rgb(&frame))));
            out.artifacts.push((
                depth_key.clone(),
                Bytes::from(npy_f32(
                    (frame.height as usize, frame.width as usize),
                    &frame.depth,
                )),
            ));
            // Relative to the workdir, so a copied or moved workdir reads its own files.
            let full = |k: &str| pipeline::filehash::table_path(&format!("{}/{k}", ctx.stage));
            let k = &cam.intrinsics;
            let pose = CamToWorld::from_isometry(&cam.cam_to_world);
            let row = pose.to_row();
            if row.iter().any(|v| !v.is_finite()) {
                return Err(StageError::new(format!(
                    "scene `{name}` frame {f}: non-finite pose"
                )));
            }
            let pose_txt: Vec<String> = row.iter().map(|v| format!("{v:.17}")).collect();
            csv.push_str(&format!(
                "../{rgb_key},{name},{},{split},{f},{},{},{},{},{},{},../{depth_key},{}\n",
                self.p.dataset,
                cam.width,
                cam.height,
                k.fx,
                k.fy,
                k.cx,
                k.cy,
                pose_txt.join(" ")
            ));
            rows.push(ManifestRow {
                image: full(&rgb_key),
                scene: name.clone(),
                dataset: self.p.dataset.clone(),
                split: split.into(),
                frame: f as u32,
                width: cam.width,
                height: cam.height,
                intrinsics: Some(*k),
                depth: Some(full(&depth_key)),
                pose: Some(pose),
                stride: 1,
                source: format!("synthetic:{name}"),
                line: f as u64 + 1,
            });
            bar.inc(1);
        }
        bar.finish_and_clear();
        out.artifacts
            .push((format!("manifests/{name}.csv"), Bytes::from(csv)));
        out.set_summary(&PartSummary {
            scene: name,
            kind: Some(kind),
            frames: rows.len() as u64,
        })?;
        out.tables
            .insert("frames".into(), manifest::to_table(&rows)?);
        Ok(out)
    }
    fn finish(&self, _ctx: &StageContext, parts: &[serde_json::Value]) -> StageResult<Finished> {
        let parts = part_summaries::<PartSummary>(parts)?;
        Finished::summary(&StageSummary {
            scenes: parts.len() as u64,
            frames: parts.iter().map(|p| p.frames).sum(),
        })
    }
}

/// What a part (one scene) records.
#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct PartSummary {
    pub scene: String,
    /// `None` only when read from a part that lacks it.
    pub kind: Option<SceneKind>,
    pub frames: u64,
}

/// The stage's summary in `_stage.json`.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct StageSummary {
    pub scenes: u64,
    pub frames: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_header_is_aligned_and_data_follows() {
        let b = npy_f32((2, 3), &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
        let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hl) % 64, 0);
        let h = std::str::from_utf8(&b[10..10 + hl]).unwrap();
        assert!(
            h.starts_with("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }")
                && h.ends_with('\n')
        );
        assert_eq!(&b[10 + hl..10 + hl + 4], &1.0f32.to_le_bytes());
        assert_eq!(b.len(), 10 + hl + 24);
    }
}
