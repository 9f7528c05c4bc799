//! One cached sample scored against the manifest rows of its images: depth (median and IRLS
//! scale), relative pose over all view pairs and reconstruction, each map pixel meeting the
//! ground-truth pixel under its centre.

use crate::io::depth::{read_depth, DepthMap};
use crate::tables::cache::CachedSample;
use crate::tables::eval::SampleEval;
use crate::tables::manifest_index::RowsByImage;
use ott3r_geom::metrics::depth::{frame_depth_metrics, DepthOptions, ScaleAlign};
use ott3r_geom::metrics::recon::reconstruction_metrics;
use ott3r_geom::metrics::relpose::relpose_metrics;
use ott3r_geom::metrics::relpose::scored_world_to_cam;
use ott3r_geom::{CamToWorld, Intrinsics};
use pipeline::stage::{StageError, StageResult};

/// Evaluates one cached sample against the manifest rows of its images.
pub fn eval_sample(
    s: &CachedSample,
    by_image: &dyn RowsByImage,
    icp_threshold: f64,
    max_points: usize,
) -> StageResult<SampleEval> {
    let first = s
        .views
        .first()
        .ok_or_else(|| StageError::new(format!("sample `{}` has no views", s.sample_id)))?;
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
        let (k, gpose, d) = view_truth(by_image, &v.meta.image, &at)?;
        let (w, h) = (v.maps.width, v.maps.height);
        let (w0, h0) = (d.width as usize, d.height as usize);
        if w0 == 0 || h0 == 0 {
            return Err(StageError::new(format!(
                "{at}: ground-truth depth is empty"
            )));
        }
        // Maps at another resolution (e.g. 518x224 against 7-Scenes' 640x480; the model's resize
        // stretches, no crop): each map pixel takes the ground-truth pixel under its centre
        // (nearest neighbour, as the reference resizes depth), unprojected at that pixel.
        let src = |u: usize, r: usize| crate::io::depth::pixel_under_centre(u, r, (w, h), (w0, h0));
        // Poses from files may be slightly scaled rotations (7-Scenes): see `relpose::rigid`.
        pred_w2c.push(
            scored_world_to_cam(&v.meta.pose)
                .ok_or_else(|| StageError::new(format!("{at}: singular predicted pose")))?,
        );
        gt_w2c.push(
            scored_world_to_cam(&gpose)
                .ok_or_else(|| StageError::new(format!("{at}: singular ground-truth pose")))?,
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
            pred_pts.push(v.meta.pose.apply(q));
            let (u, r) = (su as f64, sr as f64);
            gt_pts.push(gpose.transform([(u - k.cx) / k.fx * z, (r - k.cy) / k.fy * z, z]));
            valid.push(ok);
        }
        add_depth_sums(&pz, &gz, &at, &mut d_med, &mut d_irls, &mut d_px)?;
    }
    (out.abs_rel_median, out.delta1_median) = (d_med[0] / d_px, d_med[1] / d_px);
    (out.abs_rel_irls, out.delta1_irls) = (d_irls[0] / d_px, d_irls[1] / d_px);
    let rp = relpose_metrics(&[pred_w2c], &[gt_w2c])
        .map_err(|e| StageError::new(format!("sample `{}`: {e}", s.sample_id)))?;
    (out.rra, out.rta, out.auc30) = (rp.rra, rp.rta, rp.auc[2]);
    (out.rot_err_median, out.trans_err_median) = (rp.median_rot_err_deg, rp.median_trans_err_deg);
    out.points = thin(&mut valid, max_points);
    let r = reconstruction_metrics(&pred_pts, &gt_pts, &valid, icp_threshold)
        .map_err(|e| StageError::new(format!("sample `{}`: {e}", s.sample_id)))?;
    (out.acc, out.comp, out.nc) = (r.metrics.acc, r.metrics.comp, r.metrics.nc);
    Ok(out)
}

/// The ground truth of one view's image: intrinsics, camera-to-world pose and metric depth.
fn view_truth(
    by_image: &dyn RowsByImage,
    image: &str,
    at: &str,
) -> StageResult<(Intrinsics, CamToWorld, DepthMap)> {
    let row = by_image
        .row(image)
        .ok_or_else(|| StageError::new(format!("{at}: not in the ground-truth manifest")))?;
    let k = row
        .intrinsics
        .ok_or_else(|| StageError::new(format!("{at}: ground truth has no intrinsics")))?;
    let gpose = row
        .pose
        .ok_or_else(|| StageError::new(format!("{at}: ground truth has no pose")))?;
    let d = read_depth(
        row.depth
            .as_deref()
            .ok_or_else(|| StageError::new(format!("{at}: ground truth has no depth")))?,
    )
    .map_err(|e| StageError::with_source(at, e))?;
    Ok((k, gpose, d))
}

/// Adds one view's AbsRel and delta<1.25 sums, weighted by its valid pixels, under median and
/// IRLS scale alignment; `d_px` counts the valid pixels (the same under both).
fn add_depth_sums(
    pz: &[f64],
    gz: &[f64],
    at: &str,
    d_med: &mut [f64; 2],
    d_irls: &mut [f64; 2],
    d_px: &mut f64,
) -> StageResult<()> {
    for (align, acc) in [(ScaleAlign::Median, d_med), (ScaleAlign::Irls, d_irls)] {
        let f = frame_depth_metrics(
            pz,
            gz,
            &DepthOptions {
                align,
                max_depth: None,
                post_clip_max: None,
            },
        )
        .map_err(|e| StageError::new(format!("{at}: {e}")))?;
        acc[0] += f.abs_rel * f.valid_pixels as f64;
        acc[1] += f.delta[1] * f.valid_pixels as f64; // delta[1]: ratio < 1.25
        if align == ScaleAlign::Median {
            *d_px += f.valid_pixels as f64;
        }
    }
    Ok(())
}

/// Thins the correspondences to at most `max_points`, every k-th valid pixel; the count kept.
fn thin(valid: &mut [bool], max_points: usize) -> u32 {
    let n_valid = valid.iter().filter(|&&b| b).count();
    let stride = n_valid.div_ceil(max_points).max(1);
    let mut seen = 0usize;
    for v in valid.iter_mut() {
        if *v {
            *v = seen.is_multiple_of(stride);
            seen += 1;
        }
    }
    valid.iter().filter(|&&b| b).count() as u32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tables::cache::codec::DecodedView;
    use crate::tables::cache::table::ViewMeta;
    use crate::tables::cache::CachedView;
    use crate::tables::manifest::{CamToWorld, Intrinsics, ManifestRow};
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
            let pose = CamToWorld::from_row(&[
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
            ]);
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
