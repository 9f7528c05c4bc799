//! Held-out scores of a student during training: what `train` logs beside the validation loss
//! (`val_abs_rel`, `val_rra15`, ...), so a learning curve says whether depth and pose
//! generalise, not only whether the loss falls.
//!
//! The reference is the validation samples' cache at the training resolution (the teacher's
//! labels; for a ground-truth cache, the sensor's depth and poses). Depth: per view, the
//! predicted camera-frame z against the cache's valid z after a median scale fit (pi3's
//! `invariant: scale`), pooled over views weighted by valid pixels (`metrics::depth`).
//! Pose: every pair of views of each sample, the relative rotation error and the angle
//! between relative translation directions (`metrics::relpose`, CO3D's protocol), pooled over
//! samples.

use nalgebra::Matrix4;
use ott3r_geom::{CamToWorld, GeomError, WorldToCam};
use ott3r_nn::train::Batch;
use ott3r_nn::HostOutput;

use ott3r_geom::metrics::depth::{depth_metrics, DepthOptions, ScaleAlign};
use ott3r_geom::metrics::relpose::{relpose_metrics, rigid};

/// Row-major 4x4 poses `[N, 4, 4]` as world-to-camera matrices (they are stored camera-to-world).
fn w2c(poses_c2w: &[f32], n: usize) -> Vec<WorldToCam> {
    // Rigid first (`relpose::rigid`): cached ground-truth poses may be slightly scaled rotations.
    (0..n)
        .map(|k| {
            CamToWorld::from_homogeneous(&rigid(&Matrix4::from_row_slice(
                &poses_c2w[16 * k..16 * k + 16]
                    .iter()
                    .map(|&x| f64::from(x))
                    .collect::<Vec<_>>(),
            )))
            .inverse()
        })
        .collect()
}

/// Why the held-out scores were not computed.
#[derive(Debug, thiserror::Error)]
pub enum HeldoutError {
    /// A prediction whose shape is not its batch's (or a batch of more than one sample).
    #[error("held-out scores: prediction [{}, {}, {}, {}] for a batch [{}, {}, {}, {}]", .pred[0], .pred[1], .pred[2], .pred[3], .batch[0], .batch[1], .batch[2], .batch[3])]
    Shape {
        /// `[batch, views, height, width]` of the prediction.
        pred: [usize; 4],
        /// `[b, n, h, w]` of the batch.
        batch: [usize; 4],
    },
    /// The depth or pose metrics refused their inputs.
    #[error("{0}")]
    Metrics(#[from] GeomError),
}

/// `(name, value)` of the held-out scores of `pred` (one entry per sample) against the
/// batches they were predicted from (`b = 1` each): `abs_rel`, `delta1` (share, 0-1),
/// `rra5`, `rra15`, `rta15`, `auc30` (percent), `rot_err_median`, `trans_err_median` (degrees),
/// and the trivial baseline's `rra5_identity`, `rra15_identity`, `rot_err_median_identity` (all views at one pose).
/// A sample without a valid pixel in some view leaves that view out of the depth scores.
pub fn heldout_scores(
    pred: &[HostOutput],
    batches: &[Batch],
) -> Result<Vec<(String, f64)>, HeldoutError> {
    let (mut p_all, mut g_all) = (Vec::new(), Vec::new());
    let (mut pp, mut gp) = (Vec::new(), Vec::new());
    let mut px = 0;
    for (o, b) in pred.iter().zip(batches) {
        if (o.batch, o.views, o.height, o.width) != (b.b, b.n, b.h, b.w) || b.b != 1 {
            return Err(HeldoutError::Shape {
                pred: [o.batch, o.views, o.height, o.width],
                batch: [b.b, b.n, b.h, b.w],
            });
        }
        px = b.h * b.w;
        for v in 0..b.n {
            let range = v * px..(v + 1) * px;
            if !b.mask[range.clone()].iter().any(|&m| m) {
                continue;
            }
            for i in range {
                let g = if b.mask[i] {
                    f64::from(b.local_points[3 * i + 2])
                } else {
                    0.0
                };
                p_all.push(f64::from(o.local_points[3 * i + 2]));
                g_all.push(if g > 0.0 && g.is_finite() { g } else { 0.0 });
            }
        }
        pp.push(w2c(&o.camera_poses, b.n));
        gp.push(w2c(&b.poses, b.n));
    }
    let opts = DepthOptions {
        align: ScaleAlign::Median,
        max_depth: None,
        post_clip_max: None,
    };
    let d = depth_metrics(&p_all, &g_all, px.max(1), &opts)?;
    let r = relpose_metrics(&pp, &gp)?;
    // The trivial baseline: every view at one pose (relative rotation identity, which is what
    // a camera head that has collapsed predicts). Its translation directions are undefined, so
    // only the rotation scores are given.
    let still: Vec<Vec<WorldToCam>> = gp
        .iter()
        .map(|g| vec![WorldToCam::identity(); g.len()])
        .collect();
    let r0 = relpose_metrics(&still, &gp)?;
    Ok(vec![
        ("abs_rel".into(), d.mean_abs_rel),
        ("delta1".into(), d.mean_delta[1]), // [0] is the share under 1 (exact), [1] under 1.25
        ("rra5".into(), r.rra[0]),
        ("rra15".into(), r.rra[1]),
        ("rta15".into(), r.rta[1]),
        ("auc30".into(), r.auc[2]),
        ("rot_err_median".into(), r.median_rot_err_deg),
        ("trans_err_median".into(), r.median_trans_err_deg),
        ("rra5_identity".into(), r0.rra[0]),
        ("rra15_identity".into(), r0.rra[1]),
        ("rot_err_median_identity".into(), r0.median_rot_err_deg),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn output(views: usize) -> HostOutput {
        HostOutput {
            batch: 1,
            views,
            height: 1,
            width: 1,
            local_points: vec![0.0; 3 * views],
            conf: vec![0.0; views],
            camera_poses: [
                1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
            ]
            .repeat(views),
        }
    }

    fn batch(views: usize) -> Batch {
        Batch {
            b: 1,
            n: views,
            h: 1,
            w: 1,
            imgs: vec![0.0; 3 * views],
            local_points: vec![0.0; 3 * views],
            conf: vec![0.0; views],
            mask: vec![false; views],
            poses: output(views).camera_poses,
        }
    }

    #[test]
    fn a_prediction_of_another_shape_or_no_valid_pixel_is_refused_by_name() {
        let e = heldout_scores(&[output(2)], &[batch(1)]).unwrap_err();
        assert!(matches!(e, HeldoutError::Shape { .. }));
        assert_eq!(
            e.to_string(),
            "held-out scores: prediction [1, 2, 1, 1] for a batch [1, 1, 1, 1]"
        );
        // No valid pixel anywhere: the depth metrics refuse, and their error is the source.
        let e = heldout_scores(&[output(2)], &[batch(2)]).unwrap_err();
        let HeldoutError::Metrics(g) = &e else {
            panic!("{e}")
        };
        assert_eq!(e.to_string(), g.to_string());
        assert!(std::error::Error::source(&e).is_some_and(|s| s.is::<GeomError>()));
    }
}
