//! The `eval` stage: the paper's metrics for a set of predictions (a training cache written by
//! `quantize` from any teacher or model) against ground truth from a manifest (depth, poses,
//! intrinsics): per sample, monocular depth (AbsRel, delta < 1.25 after median and after IRLS
//! scale), relative pose over all view pairs (RRA / RTA at 5, 15, 30 degrees, AUC@30, medians)
//! and multi-view reconstruction (Umeyama Sim3 on valid correspondences, point-to-point ICP,
//! accuracy / completion / normal consistency). Output `samples`: one row per sample
//! (`schemas/eval.md`); the stage summary holds the means.

use std::sync::Arc;

use pipeline::dataset::read_commit;
use pipeline::stage::{
    InputSlot, OutputDecl, ParamError, PartOutput, Stage, StageContext, StageError, StageResult,
    TypedStage,
};
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::io::depth::read_depth;
use crate::metrics::{
    frame_depth_metrics, reconstruction_metrics, relpose_metrics, DepthOptions, ScaleAlign,
};
use crate::tables::cache::{CacheReader, CachedSample};
use crate::tables::eval::{samples_table, SampleEval, SUMMARY};
use crate::tables::manifest::{self, PoseC2W};
use crate::tables::manifest_index::{ManifestIndex, RowsByImage};

fn d_split() -> Option<String> {
    Some("test".into())
}
fn d_icp() -> f64 {
    0.1
}
fn d_max_points() -> usize {
    20_000
}

/// Params of `eval`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct EvalParams {
    /// Evaluate the samples of this split (`null` = all). Default `test`.
    #[serde(default = "d_split")]
    pub split: Option<String>,
    /// ICP correspondence threshold in the ground truth's unit (0.1 m; 100 for DTU's mm).
    #[serde(default = "d_icp")]
    pub icp_threshold: f64,
    /// Reconstruction uses at most this many correspondences per sample (every k-th valid
    /// pixel, deterministic), since ICP and normals cost O(n log n). Default 20000.
    #[serde(default = "d_max_points")]
    pub max_points: usize,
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
        InputSlot {
            name: "predictions",
            required: true,
            doc: "a training cache (`quantize`) of the model to evaluate",
        },
        InputSlot {
            name: "ground_truth",
            required: true,
            doc: "a manifest with depth, poses and intrinsics",
        },
    ];
    type Params = EvalParams;
    fn new(p: EvalParams) -> Result<Self, ParamError> {
        if !(p.icp_threshold > 0.0) {
            return Err(ParamError {
                path: vec!["icp_threshold".into()],
                msg: "must be positive".into(),
            });
        }
        if p.max_points < 10 {
            return Err(ParamError {
                path: vec!["max_points".into()],
                msg: "must be at least 10".into(),
            });
        }
        Ok(Eval {
            p,
            by_image: std::sync::OnceLock::new(),
        })
    }
}

fn apply(p: &PoseC2W, x: [f64; 3]) -> [f64; 3] {
    [
        p[0] * x[0] + p[1] * x[1] + p[2] * x[2] + p[3],
        p[4] * x[0] + p[5] * x[1] + p[6] * x[2] + p[7],
        p[8] * x[0] + p[9] * x[1] + p[10] * x[2] + p[11],
    ]
}

/// Evaluates one cached sample against the manifest rows of its images.
pub fn eval_sample(
    s: &CachedSample,
    by_image: &dyn RowsByImage,
    icp_threshold: f64,
    max_points: usize,
) -> Result<SampleEval, String> {
    let first = s
        .views
        .first()
        .ok_or_else(|| format!("sample `{}` has no views", s.sample_id))?;
    let mut out = SampleEval {
        sample_id: s.sample_id.clone(),
        dataset: first.meta.dataset.clone(),
        scene: first.meta.scene.clone(),
        views: s.views.len() as u32,
        ..Default::default()
    };
    let (mut pred_w2c, mut gt_w2c) = (Vec::new(), Vec::new());
    let (mut pred_pts, mut gt_pts, mut valid) = (Vec::new(), Vec::new(), Vec::new());
    let (mut d_med, mut d_irls, mut d_px) = ([0.0f64; 2], [0.0f64; 2], 0.0f64);
    for v in &s.views {
        let at = format!(
            "sample `{}` view {} (`{}`)",
            s.sample_id, v.meta.view, v.meta.image
        );
        let row = by_image
            .row(&v.meta.image)
            .ok_or_else(|| format!("{at}: not in the ground-truth manifest"))?;
        let k = row
            .intrinsics
            .ok_or_else(|| format!("{at}: ground truth has no intrinsics"))?;
        let gpose = row
            .pose
            .ok_or_else(|| format!("{at}: ground truth has no pose"))?;
        let d = read_depth(
            row.depth
                .as_deref()
                .ok_or_else(|| format!("{at}: ground truth has no depth"))?,
        )
        .map_err(|e| format!("{at}: {e}"))?;
        let (w, h) = (v.maps.width, v.maps.height);
        let (w0, h0) = (d.width as usize, d.height as usize);
        if w0 == 0 || h0 == 0 {
            return Err(format!("{at}: ground-truth depth is empty"));
        }
        // Maps at another resolution (e.g. 518x224 against 7-Scenes' 640x480; the model's resize
        // stretches, no crop): each map pixel takes the ground-truth pixel under its centre
        // (nearest neighbour, as the reference resizes depth), unprojected at that pixel.
        let src = |u: usize, r: usize| crate::io::depth::pixel_under_centre(u, r, (w, h), (w0, h0));
        pred_w2c.push(
            manifest::pose_matrix(&v.meta.pose)
                .try_inverse()
                .ok_or_else(|| format!("{at}: singular predicted pose"))?,
        );
        gt_w2c.push(
            manifest::pose_matrix(&gpose)
                .try_inverse()
                .ok_or_else(|| format!("{at}: singular ground-truth pose"))?,
        );
        let mut pz = vec![0.0f64; w * h];
        let mut gz = vec![0.0f64; w * h];
        for i in 0..w * h {
            let (su, sr) = src(i % w, i / w);
            let z = d.metres[sr * w0 + su] as f64;
            let ok = v.maps.mask[i] && z > 0.0;
            if ok {
                pz[i] = v.maps.local_points[i][2] as f64;
                gz[i] = z;
            }
            let q = v.maps.local_points[i];
            pred_pts.push(apply(&v.meta.pose, [q[0] as f64, q[1] as f64, q[2] as f64]));
            let (u, r) = (su as f64, sr as f64);
            gt_pts.push(apply(
                &gpose,
                [(u - k.cx) / k.fx * z, (r - k.cy) / k.fy * z, z],
            ));
            valid.push(ok);
        }
        for (align, acc) in [
            (ScaleAlign::Median, &mut d_med),
            (ScaleAlign::Irls, &mut d_irls),
        ] {
            let f = frame_depth_metrics(
                &pz,
                &gz,
                &DepthOptions {
                    align,
                    max_depth: None,
                    post_clip_max: None,
                },
            )
            .map_err(|e| format!("{at}: {e}"))?;
            acc[0] += f.abs_rel * f.valid_pixels as f64;
            acc[1] += f.delta[1] * f.valid_pixels as f64; // delta[1]: ratio < 1.25
            if align == ScaleAlign::Median {
                d_px += f.valid_pixels as f64;
            }
        }
    }
    (out.abs_rel_median, out.delta1_median) = (d_med[0] / d_px, d_med[1] / d_px);
    (out.abs_rel_irls, out.delta1_irls) = (d_irls[0] / d_px, d_irls[1] / d_px);
    // Poses from files may be slightly scaled rotations (7-Scenes): see `relpose::rigid`.
    let rigid = |v: Vec<nalgebra::Matrix4<f64>>| {
        v.iter()
            .map(crate::metrics::relpose::rigid)
            .collect::<Vec<_>>()
    };
    let rp = relpose_metrics(&[rigid(pred_w2c)], &[rigid(gt_w2c)])
        .map_err(|e| format!("sample `{}`: {e}", s.sample_id))?;
    (out.rra, out.rta, out.auc30) = (rp.rra, rp.rta, rp.auc[2]);
    (out.rot_err_median, out.trans_err_median) = (rp.median_rot_err_deg, rp.median_trans_err_deg);
    // Thin the correspondences to at most `max_points`, every k-th valid pixel.
    let n_valid = valid.iter().filter(|&&b| b).count();
    let stride = n_valid.div_ceil(max_points).max(1);
    let mut seen = 0usize;
    for v in valid.iter_mut() {
        if *v {
            *v = seen.is_multiple_of(stride);
            seen += 1;
        }
    }
    out.points = valid.iter().filter(|&&b| b).count() as u32;
    let r = reconstruction_metrics(&pred_pts, &gt_pts, &valid, icp_threshold)
        .map_err(|e| format!("sample `{}`: {e}", s.sample_id))?;
    (out.acc, out.comp, out.nc) = (r.metrics.acc, r.metrics.comp, r.metrics.nc);
    Ok(out)
}

impl Eval {
    /// The ground truth by image path, read once per process (parts share it).
    fn ground_truth(&self, ctx: &StageContext) -> StageResult<Arc<ManifestIndex>> {
        crate::tables::manifest_index::by_image(ctx, "ground_truth", &self.by_image)
    }
}

impl Stage for Eval {
    fn outputs(&self) -> Vec<OutputDecl> {
        vec![OutputDecl::new(
            "samples",
            "one row per evaluated sample: depth, relative-pose and reconstruction metrics (schemas/eval.md)",
        )]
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
        let cache =
            CacheReader::from_dataset(ctx.dataset("predictions")?).map_err(StageError::new)?;
        let ids: Vec<String> = match &self.p.split {
            Some(s) => cache
                .select(&format!("split = '{}'", s.replace('\'', "''")))
                .map_err(StageError::new)?,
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
            .collect::<Result<_, String>>()
            .map_err(StageError::new)?;
        bar.finish_and_clear();
        let n = evals.len().max(1) as f64;
        let mean = |f: &dyn Fn(&SampleEval) -> f64| evals.iter().map(f).sum::<f64>() / n;
        let mut out = PartOutput::default();
        out.summary = json!({
            "samples": evals.len(),
            "abs_rel_median": mean(&|e| e.abs_rel_median), "delta1_median": mean(&|e| e.delta1_median),
            "abs_rel_irls": mean(&|e| e.abs_rel_irls), "delta1_irls": mean(&|e| e.delta1_irls),
            "rra30": mean(&|e| e.rra[2]), "rta30": mean(&|e| e.rta[2]), "auc30": mean(&|e| e.auc30),
            "acc": mean(&|e| e.acc), "comp": mean(&|e| e.comp), "nc": mean(&|e| e.nc),
        });
        out.tables.insert("samples".into(), samples_table(&evals)?);
        Ok(out)
    }
    /// The means over every evaluated sample: the parts' means weighted by their samples.
    fn finish(
        &self,
        _ctx: &StageContext,
        parts: &[serde_json::Value],
    ) -> StageResult<(Vec<(String, bytes::Bytes)>, serde_json::Value)> {
        let count = |p: &serde_json::Value| p["samples"].as_u64().unwrap_or(0);
        let total: u64 = parts.iter().map(count).sum();
        let mut s = serde_json::Map::new();
        s.insert("samples".into(), json!(total));
        for k in SUMMARY {
            let sum: f64 = parts
                .iter()
                .filter(|p| count(p) > 0)
                .map(|p| p[k].as_f64().unwrap_or(f64::NAN) * count(p) as f64)
                .sum();
            s.insert(k.into(), json!(sum / total.max(1) as f64));
        }
        Ok((Vec::new(), serde_json::Value::Object(s)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tables::cache::codec::DecodedView;
    use crate::tables::cache::table::ViewMeta;
    use crate::tables::cache::CachedView;
    use crate::tables::manifest::Intrinsics;
    use crate::tables::manifest::ManifestRow;
    use std::collections::HashMap;

    /// Predictions at half the ground truth's resolution, made exactly from the ground-truth
    /// pixels under their centres: every metric must be perfect (the resampling is the
    /// documented nearest-neighbour rule, not an approximation the metrics would hide).
    #[test]
    fn predictions_at_another_resolution_meet_the_ground_truth_under_their_pixel_centres() {
        let dir = tempfile::tempdir().unwrap();
        let (w0, h0, w, h) = (80usize, 60usize, 40usize, 30usize);
        let k = Intrinsics {
            fx: 70.0,
            fy: 70.0,
            cx: 39.5,
            cy: 29.5,
        };
        let depth = |u: usize, r: usize, view: usize| {
            2.0 + 0.02 * u as f64
                + 0.03 * r as f64
                + 0.1 * view as f64
                + 0.3 * ((u as f64) * 0.3).sin()
        };
        let mut by_image = HashMap::new();
        let mut views = Vec::new();
        for view in 0..3usize {
            let gt: Vec<f32> = (0..w0 * h0)
                .map(|i| depth(i % w0, i / w0, view) as f32)
                .collect();
            let path = dir.path().join(format!("d{view}.npy"));
            std::fs::write(
                &path,
                crate::io::npz::NpyArray::f32("d", &[h0, w0], &gt).to_npy(),
            )
            .unwrap();
            let a = 0.2 * view as f64;
            let pose: PoseC2W = [
                a.cos(),
                0.0,
                a.sin(),
                0.5 * view as f64,
                0.0,
                1.0,
                0.0,
                0.1,
                -a.sin(),
                0.0,
                a.cos(),
                0.0,
            ];
            let image = format!("img{view}.png");
            by_image.insert(
                image.clone(),
                ManifestRow {
                    image: image.clone(),
                    scene: "s".into(),
                    dataset: "d".into(),
                    split: "test".into(),
                    frame: view as u32,
                    width: w0 as u32,
                    height: h0 as u32,
                    intrinsics: Some(k),
                    depth: Some(path.to_string_lossy().into()),
                    pose: Some(pose),
                    stride: 1,
                    source: "t".into(),
                    line: 0,
                },
            );
            let mut pts = Vec::new();
            for r in 0..h {
                for u in 0..w {
                    let (su, sr) = (2 * u + 1, 2 * r + 1); // floor((u + 0.5) * 2)
                    let z = gt[sr * w0 + su] as f64;
                    pts.push([
                        ((su as f64 - k.cx) / k.fx * z) as f32,
                        ((sr as f64 - k.cy) / k.fy * z) as f32,
                        z as f32,
                    ]);
                }
            }
            views.push(CachedView {
                meta: ViewMeta {
                    sample_id: "d/s/0000".into(),
                    view: view as u32,
                    dataset: "d".into(),
                    scene: "s".into(),
                    split: "test".into(),
                    strategy: "temporal".into(),
                    image,
                    frame: view as u32,
                    width: w as u32,
                    height: h as u32,
                    image_width: w0 as u32,
                    image_height: h0 as u32,
                    pose,
                    valid_fraction: 1.0,
                    mean_conf: 1.0,
                    depth_min: None,
                    depth_median: None,
                    depth_max: None,
                    intrinsics: None,
                    model: "test".into(),
                },
                maps: DecodedView {
                    width: w,
                    height: h,
                    local_points: pts,
                    conf: vec![1.0; w * h],
                    mask: vec![true; w * h],
                },
            });
        }
        let s = CachedSample {
            sample_id: "d/s/0000".into(),
            views,
        };
        let e = eval_sample(&s, &by_image, 0.1, 20_000).unwrap();
        assert!(e.abs_rel_median < 1e-6 && e.delta1_median == 1.0, "{e:?}");
        assert_eq!(e.rra, [100.0; 3]);
        assert!(e.acc < 1e-5 && e.comp < 1e-5, "{e:?}");
        assert_eq!(e.points as usize, 3 * w * h);
    }
}
