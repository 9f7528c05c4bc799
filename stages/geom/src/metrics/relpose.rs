//! Relative-pose metrics (pi3 `relpose/metric.py`, `relpose/eval_angle.py`): rotation and
//! translation-direction errors over all frame pairs, RRA@t, RTA@t and AUC@t.
//!
//! Poses are world-to-camera ([`WorldToCam`], x_cam = R x_world + t), as pi3's evaluation
//! takes them. Angles are in degrees. The metrics compare relative poses only, so the
//! prediction's world frame, origin and scale never matter.

use crate::error::GeomError;
use crate::pose::{CamToWorld, WorldToCam};
use nalgebra::{Matrix3, Matrix4, Vector3};

use crate::reference::clamp_min;
pub use crate::reference::{mat_to_quat, rotation_error_deg};
use crate::rotation::nearest_rotation;

/// The thresholds pi3 reports, in degrees.
pub const THRESHOLDS_DEG: [u32; 3] = [5, 15, 30];

/// Substitute for a NaN / infinite translation error (degrees), so a broken pose counts as a
/// failure at every threshold instead of poisoning the means.
pub const DEFAULT_ERR_DEG: f64 = 1e6;

const EPS: f64 = 1e-15;

/// Errors of one frame pair (i < j) of one sequence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairError {
    /// Sequence index.
    pub seq: usize,
    /// First frame.
    pub i: usize,
    /// Second frame.
    pub j: usize,
    /// Geodesic angle between the predicted and GT relative rotations, degrees in [0, 180].
    pub rot_err_deg: f64,
    /// Angle between the relative translation directions up to sign, degrees in [0, 90].
    pub trans_err_deg: f64,
}

/// Pooled relative-pose metrics; percentages are in [0, 100].
#[derive(Debug, Clone, PartialEq)]
pub struct RelPoseMetrics {
    /// Per pair, sequences in order, pairs (i, j) with i < j in lexicographic order.
    pub pairs: Vec<PairError>,
    /// RRA@t for t in [`THRESHOLDS_DEG`]: 100 * share of rotation errors < t.
    pub rra: [f64; 3],
    /// RTA@t for t in [`THRESHOLDS_DEG`]: 100 * share of translation errors < t.
    pub rta: [f64; 3],
    /// AUC@t for t in [`THRESHOLDS_DEG`] (see [`auc_np`]).
    pub auc: [f64; 3],
    /// Normalised histograms behind `auc` (t bins of 1 degree each).
    pub auc_hist: [Vec<f64>; 3],
    /// numpy median of the rotation errors, degrees.
    pub median_rot_err_deg: f64,
    /// numpy median of the translation errors, degrees.
    pub median_trans_err_deg: f64,
}

/// `e` with its 3x3 block replaced by the nearest rotation (the polar factor of its SVD) and
/// the bottom row `0 0 0 1`: what [`relpose_metrics`]' callers apply to poses read from files
/// (a no-op, to rounding, on rotations).
pub fn rigid(e: &Matrix4<f64>) -> Matrix4<f64> {
    let r = e.fixed_view::<3, 3>(0, 0).into_owned();
    let bottom = nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0);
    // A rotation to rounding is kept bit for bit (the reference's values on rigid poses).
    if (r.transpose() * r - Matrix3::identity()).amax() <= 1e-12
        && e.fixed_view::<1, 4>(3, 0) == bottom
    {
        return *e;
    }
    let mut out = *e;
    out.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&nearest_rotation(&r));
    out.fixed_view_mut::<1, 4>(3, 0)
        .copy_from(&nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0));
    out
}

impl WorldToCam {
    /// [`rigid`] of the pose: its rotation kept bit for bit when it is one to rounding, else
    /// snapped to the nearest.
    pub fn rigid(&self) -> WorldToCam {
        WorldToCam::from_homogeneous(&rigid(&self.to_homogeneous()))
    }
}

/// The world-to-camera pose the metrics score for a stored camera-to-world pose: the general
/// 4x4 inverse of `[R | t]`, then [`rigid`]. Not [`CamToWorld::inverse`] (a transpose): a
/// stored rotation may be slightly scaled (7-Scenes'), and eval's published numbers invert it
/// as stored. `None` when the matrix is singular.
pub fn scored_world_to_cam(pose: &CamToWorld) -> Option<WorldToCam> {
    let w2c = pose.to_homogeneous().try_inverse()?;
    Some(WorldToCam::from_homogeneous(&rigid(&w2c)))
}

/// The motion from camera i's frame to camera j's: `x_j = rotation * x_i + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CamToCam {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl CamToCam {
    /// The homogeneous 4x4 `[[R, t], [0, 0, 0, 1]]`.
    pub fn to_homogeneous(&self) -> Matrix4<f64> {
        WorldToCam {
            rotation: self.rotation,
            translation: self.translation,
        }
        .to_homogeneous()
    }
}

/// Relative pose from frame i to frame j: E_j inv(E_i) for world-to-camera E.
pub fn relative_pose(e_i: &WorldToCam, e_j: &WorldToCam) -> CamToCam {
    // A 4x4 product, not R_j R_i^T: the reference's arithmetic, which the golden tests and
    // the published numbers follow.
    let m = e_j.to_homogeneous() * e_i.inverse().to_homogeneous();
    let WorldToCam {
        rotation,
        translation,
    } = WorldToCam::from_homogeneous(&m);
    CamToCam {
        rotation,
        translation,
    }
}

/// Translation-direction error in degrees, sign-agnostic: u = t / (|t| + 1e-15) for both,
/// L = max(1 - (u_pred . u_gt)^2, 1e-15), err = acos(sqrt(1 - L)) in [0, 90]; NaN or infinite
/// (non-finite inputs) gives [`DEFAULT_ERR_DEG`].
pub fn translation_error_deg(t_pred: &Vector3<f64>, t_gt: &Vector3<f64>) -> f64 {
    let u = t_pred / (t_pred.norm() + EPS);
    let v = t_gt / (t_gt.norm() + EPS);
    let l = clamp_min(1.0 - u.dot(&v).powi(2), EPS);
    let err = (1.0 - l).sqrt().acos().to_degrees();
    // min(err, |180 - err|) as in the reference is a no-op here: the squared cosine already
    // folds the angle into [0, 90].
    if err.is_finite() {
        err
    } else {
        DEFAULT_ERR_DEG
    }
}

/// Errors of all pairs i < j (lexicographic) of one sequence of world-to-camera poses:
/// rel = E_j inv(E_i) for prediction and GT, then [`rotation_error_deg`] on the 3x3 blocks and
/// [`translation_error_deg`] on the translation columns. `seq` is recorded in each result.
pub fn sequence_pair_errors(
    seq: usize,
    pred_w2c: &[WorldToCam],
    gt_w2c: &[WorldToCam],
) -> Result<Vec<PairError>, GeomError> {
    if pred_w2c.len() != gt_w2c.len() {
        return Err(GeomError::shape(format!(
            "relpose: sequence {seq} has {} predicted but {} GT poses",
            pred_w2c.len(),
            gt_w2c.len()
        )));
    }
    let n = pred_w2c.len();
    let mut out = Vec::with_capacity(n * n.saturating_sub(1) / 2);
    for i in 0..n {
        for j in i + 1..n {
            let rp = relative_pose(&pred_w2c[i], &pred_w2c[j]);
            let rg = relative_pose(&gt_w2c[i], &gt_w2c[j]);
            out.push(PairError {
                seq,
                i,
                j,
                rot_err_deg: rotation_error_deg(&rp.rotation, &rg.rotation),
                trans_err_deg: translation_error_deg(&rp.translation, &rg.translation),
            });
        }
    }
    Ok(out)
}

/// numpy `calculate_auc_np`-style AUC@t (percent): histogram of `errors_deg` with edges
/// 0, 1, ..., t (bin k = [k, k+1), the last bin closed, values outside [0, t] ignored),
/// normalised by the total count n (ignored values included), then
/// 100 * mean over k = 1..t of the cumulative share. Returns (AUC, normalised histogram);
/// NaN AUC for t = 0 or no errors.
pub fn auc_np(errors_deg: &[f64], t: u32) -> (f64, Vec<f64>) {
    let t_us = t as usize;
    let mut hist = vec![0u64; t_us];
    let top = f64::from(t);
    for &e in errors_deg {
        if (0.0..=top).contains(&e) && t_us > 0 {
            hist[(e.floor() as usize).min(t_us - 1)] += 1;
        }
    }
    let n = errors_deg.len() as f64;
    let norm: Vec<f64> = hist.iter().map(|&h| h as f64 / n).collect();
    let mut cum = 0.0;
    let mut total = 0.0;
    for &h in &norm {
        cum += h;
        total += cum;
    }
    (100.0 * total / f64::from(t), norm)
}

/// numpy median: the middle value, or the mean of the two middle values for an even count.
/// NaN for an empty slice.
pub fn median_np(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    match n {
        0 => f64::NAN,
        _ if n % 2 == 1 => v[n / 2],
        _ => (v[n / 2 - 1] + v[n / 2]) / 2.0,
    }
}

fn percent_below(values: impl Iterator<Item = f64>, t: f64, n: usize) -> f64 {
    100.0 * values.filter(|&x| x < t).count() as f64 / n as f64
}

/// Pooled relative-pose metrics over sequences of world-to-camera poses
/// (`pred[s][f]`, `gt[s][f]`): per-pair errors from [`sequence_pair_errors`], then
/// RRA@t = 100 * share(rot < t), RTA@t = 100 * share(trans < t), AUC@t = [`auc_np`] of
/// max(rot, trans), for t in [`THRESHOLDS_DEG`], and numpy medians. All angles in degrees.
/// Errors: different sequence counts or lengths, or no pairs at all.
pub fn relpose_metrics(
    pred_w2c: &[Vec<WorldToCam>],
    gt_w2c: &[Vec<WorldToCam>],
) -> Result<RelPoseMetrics, GeomError> {
    if pred_w2c.len() != gt_w2c.len() {
        return Err(GeomError::shape(format!(
            "relpose: {} predicted but {} GT sequences",
            pred_w2c.len(),
            gt_w2c.len()
        )));
    }
    let mut pairs = Vec::new();
    for (s, (p, g)) in pred_w2c.iter().zip(gt_w2c).enumerate() {
        pairs.extend(sequence_pair_errors(s, p, g)?);
    }
    let n = pairs.len();
    if n == 0 {
        return Err(GeomError::degenerate(
            "relpose: no frame pairs (every sequence has fewer than 2 frames)",
        ));
    }
    let rot: Vec<f64> = pairs.iter().map(|p| p.rot_err_deg).collect();
    let trans: Vec<f64> = pairs.iter().map(|p| p.trans_err_deg).collect();
    // NaN-propagating max (numpy `max`): a NaN error lands in no histogram bin but counts in n.
    let max_err: Vec<f64> = pairs
        .iter()
        .map(|p| {
            if p.rot_err_deg.is_nan() || p.trans_err_deg.is_nan() {
                f64::NAN
            } else {
                p.rot_err_deg.max(p.trans_err_deg)
            }
        })
        .collect();
    let th = THRESHOLDS_DEG.map(f64::from);
    let rra = th.map(|t| percent_below(rot.iter().copied(), t, n));
    let rta = th.map(|t| percent_below(trans.iter().copied(), t, n));
    let aucs = THRESHOLDS_DEG.map(|t| auc_np(&max_err, t));
    let auc = [aucs[0].0, aucs[1].0, aucs[2].0];
    let [(_, h0), (_, h1), (_, h2)] = aucs;
    Ok(RelPoseMetrics {
        median_rot_err_deg: median_np(&rot),
        median_trans_err_deg: median_np(&trans),
        pairs,
        rra,
        rta,
        auc,
        auc_hist: [h0, h1, h2],
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::golden::golden_file;
    use crate::golden::SafeTensors;

    fn poses(st: &SafeTensors, name: &str) -> Vec<Vec<WorldToCam>> {
        let shape = st.shape(name).unwrap();
        assert_eq!(&shape[2..], &[4, 4]);
        let flat = st.f64s(name).unwrap();
        let pose = |m: &[f64]| {
            let m = Matrix4::from_row_slice(m);
            // The type has no bottom row to carry: the inputs' must be the exact one.
            assert_eq!(m.row(3), nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0));
            WorldToCam::from_homogeneous(&m)
        };
        flat.chunks_exact(16 * shape[1])
            .map(|seq| seq.chunks_exact(16).map(pose).collect())
            .collect()
    }

    use crate::golden::max_diff;

    #[test]
    fn golden_relpose() {
        let st = SafeTensors::open(golden_file("eval/relpose.safetensors")).unwrap();
        let pred = poses(&st, "input.pred_w2c");
        let gt = poses(&st, "input.gt_w2c");
        let m = relpose_metrics(&pred, &gt).unwrap();

        let n_frames = pred[0].len();
        let pi = st.i64s("output.pair_i").unwrap();
        let pj = st.i64s("output.pair_j").unwrap();
        let per_seq = pi.len();
        assert_eq!(per_seq, n_frames * (n_frames - 1) / 2);
        for (k, p) in m.pairs.iter().enumerate() {
            assert_eq!(
                (p.seq, p.i as i64, p.j as i64),
                (k / per_seq, pi[k % per_seq], pj[k % per_seq])
            );
        }

        // Relative poses and quaternions against the float64 reference.
        let mut rel_p = Vec::new();
        let mut rel_g = Vec::new();
        let mut q_p = Vec::new();
        let mut q_g = Vec::new();
        for p in &m.pairs {
            for (poses, rel, q) in [(&pred, &mut rel_p, &mut q_p), (&gt, &mut rel_g, &mut q_g)] {
                let r = relative_pose(&poses[p.seq][p.i], &poses[p.seq][p.j]);
                rel.extend(r.to_homogeneous().transpose().iter().copied()); // row-major
                q.extend(mat_to_quat(&r.rotation));
            }
        }
        for (name, ours) in [
            ("rel_pred", &rel_p),
            ("rel_gt", &rel_g),
            ("quat_pred", &q_p),
            ("quat_gt", &q_g),
        ] {
            let d = max_diff(ours, &st.f64s(&format!("output_fp64.{name}")).unwrap());
            eprintln!("relpose {name} vs output_fp64: {d:e}");
            assert!(d <= 1e-12, "{name}: {d:e}");
        }

        let rot: Vec<f64> = m.pairs.iter().map(|p| p.rot_err_deg).collect();
        let trans: Vec<f64> = m.pairs.iter().map(|p| p.trans_err_deg).collect();
        for (prefix, tol) in [("output_fp64", 1e-9), ("output", 5e-3)] {
            let dr = max_diff(&rot, &st.f64s(&format!("{prefix}.rot_err_deg")).unwrap());
            let dt = max_diff(
                &trans,
                &st.f64s(&format!("{prefix}.trans_err_deg")).unwrap(),
            );
            eprintln!("relpose errors vs {prefix}: rot {dr:e} deg, trans {dt:e} deg");
            assert!(dr <= tol && dt <= tol, "{prefix}: rot {dr:e} trans {dt:e}");
            for (k, t) in THRESHOLDS_DEG.iter().enumerate() {
                // Percentages are count ratios: equal counts give equal values to rounding.
                let close = |ours: f64, key: &str| {
                    let want = st.scalar(&format!("{prefix}.{key}_{t}")).unwrap();
                    assert!(
                        (ours - want).abs() <= 1e-12 * want.abs().max(1.0),
                        "{prefix}.{key}_{t}: {ours} vs {want}"
                    );
                };
                close(m.rra[k], "RRA");
                close(m.rta[k], "RTA");
                close(m.auc[k], "AUC");
                // Histograms are stored for some thresholds only; compare those present.
                let hname = format!("{prefix}.AUC_{t}_hist");
                if st.names().contains(&hname.as_str()) {
                    assert_eq!(st.shape(&hname).unwrap(), vec![*t as usize]);
                    let d = max_diff(&m.auc_hist[k], &st.f64s(&hname).unwrap());
                    assert!(d <= 1e-15, "{hname}: {d:e}");
                }
            }
        }
        let dm =
            (m.median_rot_err_deg - st.scalar("output_fp64.median_rot_err_deg").unwrap()).abs();
        let dmt =
            (m.median_trans_err_deg - st.scalar("output_fp64.median_trans_err_deg").unwrap()).abs();
        assert!(dm <= 1e-9 && dmt <= 1e-9, "medians {dm:e} {dmt:e}");
        let dm = (m.median_rot_err_deg - st.scalar("output.median_rot_err_deg").unwrap()).abs();
        let dmt =
            (m.median_trans_err_deg - st.scalar("output.median_trans_err_deg").unwrap()).abs();
        assert!(dm <= 5e-3 && dmt <= 5e-3, "float32 medians {dm:e} {dmt:e}");
    }

    #[test]
    fn auc_and_median_follow_numpy() {
        // 3.0 lands in bin 3, 5.0 (== t) in the closed last bin, 7.0 is ignored but counted in n.
        let (auc, h) = auc_np(&[0.5, 3.0, 5.0, 7.0], 5);
        assert_eq!(h, vec![0.25, 0.0, 0.0, 0.25, 0.25]);
        assert!((auc - 100.0 * (0.25 + 0.25 + 0.25 + 0.5 + 0.75) / 5.0).abs() < 1e-12);
        assert_eq!(median_np(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median_np(&[4.0, 1.0, 2.0, 3.0]), 2.5);
    }

    #[test]
    fn invariant_to_world_similarity_and_nan_guard() {
        let cam = |a: f64, t: [f64; 3]| WorldToCam {
            rotation: nalgebra::Rotation3::from_euler_angles(0.1 * a, a, -0.3 * a).into_inner(),
            translation: Vector3::from(t),
        };
        let gt: Vec<_> = (0..4)
            .map(|k| cam(k as f64 * 0.4, [k as f64, 0.5, -1.0 - k as f64]))
            .collect();
        // Same cameras in another world x_w' = Q x_w + d, E' = E [Q^T, -Q^T d; 0, 1], with every
        // camera translation then scaled by s: a global similarity the metrics must not see.
        let q = nalgebra::Rotation3::from_euler_angles(0.7, -0.2, 1.3).into_inner();
        let (s, d) = (3.0, Vector3::new(2.0, -1.0, 4.0));
        let mut w = Matrix4::identity();
        w.fixed_view_mut::<3, 3>(0, 0).copy_from(&q.transpose());
        w.fixed_view_mut::<3, 1>(0, 3)
            .copy_from(&(-(q.transpose() * d)));
        let pred: Vec<_> = gt
            .iter()
            .map(|e| {
                let mut p = WorldToCam::from_homogeneous(&(e.to_homogeneous() * w));
                p.translation *= s;
                p
            })
            .collect();
        let m = relpose_metrics(&[pred], &[gt]).unwrap();
        assert_eq!(m.pairs.len(), 6);
        for p in &m.pairs {
            assert!(p.rot_err_deg < 1e-5 && p.trans_err_deg < 1e-5, "{p:?}");
        }
        assert_eq!(m.rra, [100.0; 3]);
        let bad = Vector3::new(f64::NAN, 0.0, 1.0);
        assert_eq!(translation_error_deg(&bad, &Vector3::z()), DEFAULT_ERR_DEG);
    }

    /// A ground-truth rotation scaled by 0.9999 (as 7-Scenes' pose files are) against the
    /// same rotation turned by 1 degree: the raw formula is off (1.41 degrees here; on
    /// 7-Scenes' files errors read 0), through [`rigid`] it is 1 degree.
    #[test]
    fn slightly_scaled_rotations_keep_small_errors_through_rigid() {
        let r = |deg: f64| {
            nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), deg.to_radians())
                .to_homogeneous()
        };
        let scaled = |deg: f64| {
            let mut m = r(deg);
            m.fixed_view_mut::<3, 3>(0, 0).scale_mut(0.9999);
            m
        };
        let block = |m: &Matrix4<f64>| m.fixed_view::<3, 3>(0, 0).into_owned();
        for base in [0.0, 10.0, 40.0] {
            if base == 0.0 {
                let raw = rotation_error_deg(&block(&r(base + 1.0)), &block(&scaled(base)));
                assert!(
                    (raw - 1.0).abs() > 0.1,
                    "the raw formula on a scaled rotation gives {raw}"
                );
            }
            let e = rotation_error_deg(
                &block(&rigid(&r(base + 1.0))),
                &block(&rigid(&scaled(base))),
            );
            assert!((e - 1.0).abs() < 1e-6, "{base}: {e}");
            assert!((rigid(&r(base)) - r(base)).norm() < 1e-14);
        }
    }
}
