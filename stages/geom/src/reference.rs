//! Reference-exact variants: where a golden test pins a reference's own arithmetic and that
//! arithmetic differs from the crate's general form, the variant lives here, named after the
//! reference function, so the general code stays single and the quirks stay visible.
//!
//! - [`sim3_umeyama_masked`] (Pi3X `_compute_sim3_umeyama_masked`): a masked Sim(3) whose pair
//!   count is a float32 sum and whose scale has an epsilon in the denominator; the general
//!   similarity fit is [`crate::umeyama`]. With [`sim3_umeyama_masked_batch`],
//!   [`sim3_apply_points`], [`sim3_apply_pose`] on the reference's row-major 4x4 matrices.
//! - [`rotation_error_deg`] (pi3 `relpose`): the geodesic rotation error by quaternions
//!   ([`mat_to_quat`], pytorch3d's branch-free conversion) rather than by the trace.

use nalgebra::{Matrix3, Vector3, SVD};

/// Pairs below which [`sim3_umeyama_masked`] returns the identity (the reference's rule).
pub const SIM3_MIN_PAIRS: usize = 10;
/// The reference's epsilon in the Sim(3) means and scale.
const SIM3_EPS: f64 = 1e-6;
/// Iteration cap for nalgebra's SVD; a finite 3x3 converges in a handful, so this only bounds
/// pathological inputs.
const SVD_MAX_ITER: usize = 10_000;
/// The floor of `1 - dot^2` in [`rotation_error_deg`].
const QUAT_EPS: f64 = 1e-15;

const IDENTITY4: [[f64; 4]; 4] = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];
const NAN4: [[f64; 4]; 4] = [[f64::NAN; 4]; 4];

/// SVD with singular values sorted descending, or `None` for non-finite input or no convergence.
fn svd3(m: Matrix3<f64>) -> Option<(Matrix3<f64>, Vector3<f64>, Matrix3<f64>)> {
    if !m.iter().all(|x| x.is_finite()) {
        return None;
    }
    let svd = SVD::try_new(m, true, true, f64::EPSILON, SVD_MAX_ITER)?;
    Some((svd.u?, svd.singular_values, svd.v_t?))
}

/// Sign of a determinant as the reflection fix uses it (`+1` for a zero determinant, which an
/// orthogonal product cannot have anyway).
fn det_sign(d: f64) -> f64 {
    if d < 0.0 {
        -1.0
    } else {
        1.0
    }
}

/// Masked Sim(3) Umeyama of one batch element (Pi3X `_compute_sim3_umeyama_masked`): the
/// similarity `sim3 = [[s R, t], [0, 0, 0, 1]]` that maps `src` onto `tgt` in least squares
/// over the pairs where both masks are true.
///
/// With `w = src_mask and tgt_mask`, `n = sum w`, `eps = 1e-6`, and `n'` = `n + eps` rounded
/// to f32 (see below):
/// - fewer than [`SIM3_MIN_PAIRS`] (10) pairs: the identity;
/// - `mu_s = sum w src / n'`, `mu_t = sum w tgt / n'`;
/// - `X = (src - mu_s) w`, `Y = (tgt - mu_t) w`, `H = X^T Y` (3x3), `H = U S V^T`;
/// - `d = sign(det(V U^T))`, `R = V diag(1, 1, d) U^T` (a proper rotation even for a
///   mirrored target);
/// - `sigma^2 = sum |X|^2 / n'`, `s = (S_1 + S_2 + d S_3) / (sigma^2 n + eps)`;
/// - `t = mu_t - s R mu_s` (in the target's unit).
///
/// The reference's count is a float32 mask sum even when the points are float64, so its
/// `n + eps` is formed in f32, where it equals `n` from 32 pairs on; `n'` reproduces that (the
/// float64 golden output is matched to ~1e-15 only this way; with an exact `n + eps` the scale
/// is off by `eps / n` relative). The math is otherwise f64. Unlike the reference, pairs with `w` false are skipped rather than
/// multiplied by 0, so non-finite points under a false mask do not poison the result; a
/// non-finite point under a true mask gives an all-NaN matrix. Panics if the four slices differ
/// in length.
pub fn sim3_umeyama_masked(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    src_mask: &[bool],
    tgt_mask: &[bool],
) -> [[f64; 4]; 4] {
    let m = src.len();
    assert!(
        tgt.len() == m && src_mask.len() == m && tgt_mask.len() == m,
        "sim3_umeyama_masked: lengths differ (src {m}, tgt {}, src_mask {}, tgt_mask {})",
        tgt.len(),
        src_mask.len(),
        tgt_mask.len()
    );
    let v3 = |p: &[f32; 3]| Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
    let pairs = || {
        (0..m)
            .filter(|&i| src_mask[i] && tgt_mask[i])
            .map(|i| (v3(&src[i]), v3(&tgt[i])))
    };
    let count = pairs().count();
    if count < SIM3_MIN_PAIRS {
        return IDENTITY4;
    }
    let n = count as f64;
    // The reference's pair count is a float32 mask sum even in a float64 run, so `n + eps` is
    // rounded to f32: it is n + 1 ulp for 10 <= n < 32 and exactly n from 32 on.
    let n_eps = f64::from(count as f32 + SIM3_EPS as f32);
    let (mut mu_s, mut mu_t) = (Vector3::zeros(), Vector3::zeros());
    for (s, t) in pairs() {
        mu_s += s;
        mu_t += t;
    }
    mu_s /= n_eps;
    mu_t /= n_eps;
    let mut hm = Matrix3::zeros();
    let mut sq = 0.0;
    for (s, t) in pairs() {
        let x = s - mu_s;
        hm += x * (t - mu_t).transpose();
        sq += x.norm_squared();
    }
    let Some((u, sv, v_t)) = svd3(hm) else {
        return NAN4;
    };
    let v = v_t.transpose();
    let d = det_sign(v.determinant() * u.determinant());
    let r = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let sigma2 = sq / n_eps;
    let scale = (sv[0] + sv[1] + d * sv[2]) / (sigma2 * n + SIM3_EPS);
    let t = mu_t - r * mu_s * scale;
    let mut out = IDENTITY4;
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = scale * r[(i, j)];
        }
        out[i][3] = t[i];
    }
    out
}

/// [`sim3_umeyama_masked`] over a batch: each slice holds `batch` elements of equal length
/// `M` back to back (`(B, M, 3)` / `(B, M)` flattened, e.g. `M = V * H * W`).
///
/// The reference returns the identity for **all** elements when every element has fewer than
/// 10 pairs, and otherwise solves each element and overwrites those with fewer than 10 pairs by
/// the identity. Both branches give the identity exactly for the elements below 10 pairs and
/// the solve for the others, so solving element by element reproduces the batch rule. Panics if
/// the lengths are not `batch` equal parts.
pub fn sim3_umeyama_masked_batch(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    src_mask: &[bool],
    tgt_mask: &[bool],
    batch: usize,
) -> Vec<[[f64; 4]; 4]> {
    if batch == 0 {
        assert!(
            src.is_empty(),
            "sim3_umeyama_masked_batch: batch 0 with data"
        );
        return Vec::new();
    }
    assert_eq!(
        src.len() % batch,
        0,
        "sim3_umeyama_masked_batch: {} points do not split into {batch} elements",
        src.len()
    );
    let m = src.len() / batch;
    for (what, len) in [
        ("tgt", tgt.len()),
        ("src_mask", src_mask.len()),
        ("tgt_mask", tgt_mask.len()),
    ] {
        assert_eq!(len, m * batch, "sim3_umeyama_masked_batch: {what} length");
    }
    (0..batch)
        .map(|b| {
            let r = b * m..(b + 1) * m;
            sim3_umeyama_masked(
                &src[r.clone()],
                &tgt[r.clone()],
                &src_mask[r.clone()],
                &tgt_mask[r],
            )
        })
        .collect()
}

/// `s R p + t` for each point (the top 3x4 block of `sim3` applied to `[p; 1]`), in f64, rounded
/// once to f32.
pub fn sim3_apply_points(sim3: &[[f64; 4]; 4], points: &[[f32; 3]]) -> Vec<[f32; 3]> {
    points
        .iter()
        .map(|p| {
            let p = p.map(f64::from);
            [0, 1, 2].map(|i| {
                let row = &sim3[i];
                (row[0] * p[0] + row[1] * p[1] + row[2] * p[2] + row[3]) as f32
            })
        })
        .collect()
}

/// `sim3 * pose` (4x4 product, f64, rounded once): a camera-to-world pose of the source chunk
/// expressed in the target chunk's world. The rotation block then carries the scale `s`.
pub fn sim3_apply_pose(sim3: &[[f64; 4]; 4], pose: &[[f32; 4]; 4]) -> [[f32; 4]; 4] {
    let mut out = [[0.0f32; 4]; 4];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, o) in row.iter_mut().enumerate() {
            *o = (0..4)
                .map(|k| sim3[i][k] * f64::from(pose[k][j]))
                .sum::<f64>() as f32;
        }
    }
    out
}

/// torch `clamp_min`: unlike `f64::max`, a NaN stays NaN, so a broken pose cannot pass for a
/// perfect one.
pub(crate) fn clamp_min(x: f64, lo: f64) -> f64 {
    if x < lo {
        lo
    } else {
        x
    }
}

/// Unit quaternion (x, y, z, w) with w >= 0 of a rotation matrix, by the branch-free method
/// (pytorch3d `matrix_to_quaternion`): the candidate from the largest of the four
/// |q_k| = sqrt(max(0, 1 +- m00 +- m11 +- m22)), each row divided by 2 max(|q_k|, 0.1). Picking
/// the largest denominator keeps it well-conditioned for every rotation angle.
pub fn mat_to_quat(m: &Matrix3<f64>) -> [f64; 4] {
    let (m00, m01, m02) = (m[(0, 0)], m[(0, 1)], m[(0, 2)]);
    let (m10, m11, m12) = (m[(1, 0)], m[(1, 1)], m[(1, 2)]);
    let (m20, m21, m22) = (m[(2, 0)], m[(2, 1)], m[(2, 2)]);
    let q_abs = [
        1.0 + m00 + m11 + m22,
        1.0 + m00 - m11 - m22,
        1.0 - m00 + m11 - m22,
        1.0 - m00 - m11 + m22,
    ]
    .map(|x: f64| x.max(0.0).sqrt());
    // Rows in (r, i, j, k) order; the squares of q_abs are kept as squares of the roots to
    // follow the reference's rounding.
    let rows = [
        [q_abs[0] * q_abs[0], m21 - m12, m02 - m20, m10 - m01],
        [m21 - m12, q_abs[1] * q_abs[1], m10 + m01, m02 + m20],
        [m02 - m20, m10 + m01, q_abs[2] * q_abs[2], m12 + m21],
        [m10 - m01, m20 + m02, m21 + m12, q_abs[3] * q_abs[3]],
    ];
    // First maximum wins on ties, like torch's argmax.
    let mut k = 0;
    for c in 1..4 {
        if q_abs[c] > q_abs[k] {
            k = c;
        }
    }
    let d = 2.0 * q_abs[k].max(0.1);
    let r = rows[k].map(|x| x / d);
    let q = [r[1], r[2], r[3], r[0]];
    if q[3] < 0.0 {
        q.map(|x| -x)
    } else {
        q
    }
}

/// Rotation error in degrees: with L = max(1 - (q_pred . q_gt)^2, 1e-15), err = acos(1 - 2L),
/// the geodesic angle of R_pred R_gt^T. Non-finite inputs give NaN (the reference has no guard
/// here), which fails every threshold. The quaternion form (not the trace formula) is used
/// because it is what the reference evaluates; they differ slightly for non-orthonormal inputs.
///
/// The formula assumes rotations: a slightly scaled one (7-Scenes' KinectFusion poses have
/// singular values of 0.9999) gives `|q| != 1`, and every error below about 2 degrees comes
/// out as 0 (`1 - dot^2` at its floor). Callers with poses from files pass them through
/// [`rigid`](crate::metrics::relpose::rigid) first.
pub fn rotation_error_deg(r_pred: &Matrix3<f64>, r_gt: &Matrix3<f64>) -> f64 {
    let (a, b) = (mat_to_quat(r_pred), mat_to_quat(r_gt));
    let dot: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
    let l = clamp_min(1.0 - dot * dot, QUAT_EPS);
    (1.0 - 2.0 * l).acos().to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::golden::*;

    fn flat4(m: &[[f64; 4]; 4]) -> impl Iterator<Item = f64> + '_ {
        m.iter().flat_map(|r| r.iter().copied())
    }

    #[test]
    fn golden_sim3_umeyama_masked() {
        let st = open("sim3_umeyama_masked");
        let s = shape(&st, "input.src_points");
        let b = s[0];
        let src = vec3s(&st, "input.src_points");
        let tgt = vec3s(&st, "input.tgt_points");
        let sm = bools(&st, "input.src_mask");
        let tm = bools(&st, "input.tgt_mask");
        let sims = sim3_umeyama_masked_batch(&src, &tgt, &sm, &tm, b);
        let got: Vec<f64> = sims.iter().flat_map(flat4).collect();
        // README: float32 vs float64 reference differ by 1.5e-6; 5e-6 gives margin. Against
        // fp64 (same formula, f32-rounded n + eps): two f64 SVDs, rounding only (~2e-15 seen).
        let d32 = max_abs_diff(&got, &f64s(&st, "output.sim3"), "sim3");
        let d64 = max_abs_diff(&got, &f64s(&st, "output_fp64.sim3"), "sim3 fp64");
        println!("sim3: f32 {d32:e}, f64 {d64:e}");
        assert!(d32 <= 5e-6 && d64 <= 1e-12, "f32 {d32:e}, f64 {d64:e}");
        // Element 3 has only 6 pairs: identity, exactly.
        assert_eq!(sims[3], IDENTITY4);

        let m = src.len() / b;
        let aligned: Vec<f64> = (0..b)
            .flat_map(|i| sim3_apply_points(&sims[i], &src[i * m..(i + 1) * m]))
            .flat_map(|p| p.map(f64::from))
            .collect();
        // sim3 error (~1.5e-6 in the f32 reference) times coordinates of order a few, plus f32
        // rounding of the products: scaled tolerance 1e-5.
        let dp = max_scaled_diff(
            &aligned,
            &f64s(&st, "output.points_aligned"),
            "points_aligned",
        );
        let poses = mat4s_f32(&f32s(&st, "input.poses"));
        let np = poses.len() / b;
        let pa: Vec<f64> = poses
            .iter()
            .enumerate()
            .flat_map(|(i, p)| sim3_apply_pose(&sims[i / np], p))
            .flatten()
            .map(f64::from)
            .collect();
        let dq = max_scaled_diff(&pa, &f64s(&st, "output.poses_aligned"), "poses_aligned");
        println!("points_aligned {dp:e}, poses_aligned {dq:e}");
        assert!(dp <= 1e-5 && dq <= 1e-5, "points {dp:e}, poses {dq:e}");
    }

    #[test]
    fn sim3_recovers_a_known_similarity() {
        let r = rot([0.2, 0.9, -0.4], 1.3);
        let (s, t) = (2.5, Vector3::new(0.3, -1.0, 2.0));
        // 27 points on a non-planar grid; values exact in f32.
        let src: Vec<[f32; 3]> = (0..27)
            .map(|i| {
                [
                    (i % 3) as f32 - 1.0,
                    ((i / 3) % 3) as f32,
                    (i / 9) as f32 * 0.5 + 1.0,
                ]
            })
            .collect();
        let tgt: Vec<[f32; 3]> = src
            .iter()
            .map(|p| {
                let q = r * Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])) * s + t;
                [q.x as f32, q.y as f32, q.z as f32]
            })
            .collect();
        let all = vec![true; src.len()];
        let m = sim3_umeyama_masked(&src, &tgt, &all, &all);
        // eps = 1e-6 in the means and scale, and tgt rounded to f32, bound the error.
        for i in 0..3 {
            for j in 0..3 {
                assert!((m[i][j] - s * r[(i, j)]).abs() < 1e-5, "sR[{i}][{j}]");
            }
            assert!((m[i][3] - t[i]).abs() < 1e-5, "t[{i}]");
        }
        // A masked-out garbage pair changes nothing; too few pairs give the identity.
        let mut src2 = src.clone();
        src2[0] = [f32::NAN; 3];
        let mut mask = all.clone();
        mask[0] = false;
        let m2 = sim3_umeyama_masked(&src2, &tgt, &mask, &all);
        assert!(flat4(&m2).all(|x| x.is_finite()));
        let few: Vec<bool> = (0..src.len()).map(|i| i < SIM3_MIN_PAIRS - 1).collect();
        assert_eq!(sim3_umeyama_masked(&src, &tgt, &few, &all), IDENTITY4);
        // Batch: the element below 10 pairs is the identity, the other solved.
        let src_b = [src.clone(), src.clone()].concat();
        let tgt_b = [tgt.clone(), tgt.clone()].concat();
        let mask_b = [all.clone(), few].concat();
        let all_b = [all.clone(), all].concat();
        let sims = sim3_umeyama_masked_batch(&src_b, &tgt_b, &mask_b, &all_b, 2);
        assert_eq!(sims[0], m);
        assert_eq!(sims[1], IDENTITY4);
        // Applying it maps src onto tgt.
        for (p, q) in sim3_apply_points(&m, &src).iter().zip(&tgt) {
            assert!((0..3).all(|k| (p[k] - q[k]).abs() < 1e-4));
        }
    }
}
