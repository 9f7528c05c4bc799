//! Camera and pose utilities of pi3: rigid-transform inverse, the camera head's 9-D rotation to
//! pose, intrinsics recovered from ray directions, and the masked Sim(3) Umeyama alignment of the
//! Pi3X video-odometry chunks.
//!
//! Camera frame x right, y down, z forward. 4x4 matrices are row-major `[[f64; 4]; 4]`
//! (`m[row][col]`), acting on column vectors: `p' = M [p; 1]`. The math is f64 (nalgebra); f32
//! entry points widen on the way in and round once on the way out, so they are at least as
//! accurate as the float32 reference.

use nalgebra::{Matrix3, Vector3, SVD};

/// Pairs below which [`sim3_umeyama_masked`] returns the identity (the reference's rule).
pub const SIM3_MIN_PAIRS: usize = 10;
/// The reference's epsilon in the Sim(3) means and scale.
const SIM3_EPS: f64 = 1e-6;
/// Floor of the row norms in [`rotation_from_9d`].
const ROW_NORM_EPS: f64 = 1e-12;
/// Iteration cap for nalgebra's SVD; a finite 3x3 converges in a handful, so this only bounds
/// pathological inputs.
const SVD_MAX_ITER: usize = 10_000;

const IDENTITY4: [[f64; 4]; 4] = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];
const NAN4: [[f64; 4]; 4] = [[f64::NAN; 4]; 4];

/// Inverse of a rigid transform `T = [[R, t], [0, 0, 0, 1]]` in closed form:
/// `T^-1 = [[R^T, -R^T t], [0, 0, 0, 1]]`, bottom row written exactly.
///
/// Only the top 3x4 block is read and `R` is assumed orthonormal (no general inverse is
/// computed, as in the reference); `t` keeps the input's unit.
pub fn se3_inverse(t: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    let mut out = IDENTITY4;
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = t[j][i];
        }
        out[i][3] = -(t[0][i] * t[0][3] + t[1][i] * t[1][3] + t[2][i] * t[2][3]);
    }
    out
}

/// [`se3_inverse`] of an f32 transform, computed in f64 and rounded once.
pub fn se3_inverse_f32(t: &[[f32; 4]; 4]) -> [[f32; 4]; 4] {
    let inv = se3_inverse(&t.map(|r| r.map(f64::from)));
    inv.map(|r| r.map(|x| x as f32))
}

/// 3x3 row-major array from an nalgebra matrix.
fn to_rows3(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|i| [0, 1, 2].map(|j| m[(i, j)]))
}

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

/// The rotation of the camera head's 9-D output, in f64.
///
/// `rot9` is a row-major 3x3 `M`; each **row** is normalized, `x / max(|x|, 1e-12)`; then the
/// nearest rotation in the Frobenius sense is taken: with `M = U S V^T` (singular values
/// descending), `R = U diag(1, 1, d) V^T`, `d = sign(det(U V^T))`. The fix flips the axis of
/// the smallest singular value, so inputs with `det(M) < 0` still give `det(R) = +1`.
/// (`det(U V^T)` is +-1 up to rounding; the reference multiplies by it directly.)
///
/// Non-finite input gives an all-NaN matrix.
pub fn rotation_from_9d(rot9: [f64; 9]) -> [[f64; 3]; 3] {
    let mut m = Matrix3::from_row_slice(&rot9);
    for mut row in m.row_iter_mut() {
        let n = row.norm().max(ROW_NORM_EPS);
        row /= n;
    }
    let Some((u, _, v_t)) = svd3(m) else {
        return [[f64::NAN; 3]; 3];
    };
    let d = det_sign(u.determinant() * v_t.determinant());
    to_rows3(&(u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t))
}

/// Camera-head pose: `[[R, t], [0, 0, 0, 1]]` with `R = rotation_from_9d(rot9)` (SVD in f64)
/// and `t` passed through (in the model's unit). Non-finite `rot9` gives a NaN rotation block.
pub fn pose_from_9d(rot9: [f32; 9], t: [f32; 3]) -> [[f32; 4]; 4] {
    let r = rotation_from_9d(rot9.map(f64::from));
    let mut out = [[0.0f32, 0.0, 0.0, 1.0]; 4];
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = r[i][j] as f32;
        }
        out[i][3] = t[i];
    }
    out
}

/// Pinhole intrinsics that best explain one view's ray directions `rays` (`(H, W, 3)`, any
/// positive scale per ray).
///
/// Pixel coordinates are the **integer** indices `u = 0..W-1` (column) and `v = 0..H-1` (row),
/// or with `ndc` their map to [-1, 1], `u * 2 / (W - 1) - 1` (likewise v). The projections are
/// `x = r_x / (|r_z| + 1e-10)` and `y = r_y / (|r_z| + 1e-10)`.
///
/// - Default: ordinary least squares `u ~ f_x x + c_x` over all pixels,
///   `f_x = sum (x - mean x)(u - mean u) / sum (x - mean x)^2`, `c_x = mean u - f_x mean x`;
///   the same in y gives `f_y, c_y`.
/// - `force_center`: `c_x = (W - 1) / 2`, `c_y = (H - 1) / 2` (both 0 with `ndc`), and
///   `f_x = sum x (u - c_x) / sum x^2`, likewise `f_y`.
///
/// Returns `K = [[f_x, 0, c_x], [0, f_y, c_y], [0, 0, 1]]` in pixels of the index grid (so a
/// principal point at the image centre reads `(W - 1) / 2`, half a pixel less than with
/// pixel-centre coordinates), or in NDC units with `ndc`. Degenerate input (a constant
/// projection, or `ndc` with `W` or `H` equal to 1) gives NaN or infinite entries, as the
/// reference does. Panics if `rays.len() != h * w`.
pub fn recover_intrinsic_from_rays(
    rays: &[[f32; 3]],
    h: usize,
    w: usize,
    ndc: bool,
    force_center: bool,
) -> [[f64; 3]; 3] {
    assert_eq!(
        rays.len(),
        h * w,
        "recover_intrinsic_from_rays: {} rays for a {h} x {w} image",
        rays.len()
    );
    let coord = |i: usize, n: usize| {
        let x = i as f64;
        if ndc {
            x * (2.0 / (n as f64 - 1.0)) - 1.0
        } else {
            x
        }
    };
    // Rows of (x, u) and (y, v) pairs, pixel by pixel in row-major order.
    let pairs = || {
        rays.iter().enumerate().map(move |(i, r)| {
            let z = f64::from(r[2]).abs() + 1e-10;
            let (row, col) = (i / w, i % w);
            (
                (f64::from(r[0]) / z, coord(col, w)),
                (f64::from(r[1]) / z, coord(row, h)),
            )
        })
    };
    let (fx, cx, fy, cy);
    if force_center {
        let (cx0, cy0) = if ndc {
            (0.0, 0.0)
        } else {
            ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0)
        };
        let (mut sxu, mut sxx, mut syv, mut syy) = (0.0, 0.0, 0.0, 0.0);
        for ((x, u), (y, v)) in pairs() {
            sxu += x * (u - cx0);
            sxx += x * x;
            syv += y * (v - cy0);
            syy += y * y;
        }
        (fx, cx, fy, cy) = (sxu / sxx, cx0, syv / syy, cy0);
    } else {
        let n = (h * w) as f64;
        let (mut mx, mut mu, mut my, mut mv) = (0.0, 0.0, 0.0, 0.0);
        for ((x, u), (y, v)) in pairs() {
            mx += x;
            mu += u;
            my += y;
            mv += v;
        }
        (mx, mu, my, mv) = (mx / n, mu / n, my / n, mv / n);
        // Centred sums in a second pass, as the reference does, rather than raw moments that
        // cancel catastrophically when the means are large.
        let (mut sxu, mut sxx, mut syv, mut syy) = (0.0, 0.0, 0.0, 0.0);
        for ((x, u), (y, v)) in pairs() {
            sxu += (x - mx) * (u - mu);
            sxx += (x - mx) * (x - mx);
            syv += (y - my) * (v - mv);
            syy += (y - my) * (y - my);
        }
        fx = sxu / sxx;
        fy = syv / syy;
        (cx, cy) = (mu - fx * mx, mv - fy * my);
    }
    [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::test_support::*;

    fn mat4s_f32(v: &[f32]) -> Vec<[[f32; 4]; 4]> {
        assert_eq!(v.len() % 16, 0);
        v.chunks_exact(16)
            .map(|c| [0, 1, 2, 3].map(|i| [0, 1, 2, 3].map(|j| c[i * 4 + j])))
            .collect()
    }

    fn flat4(m: &[[f64; 4]; 4]) -> impl Iterator<Item = f64> + '_ {
        m.iter().flat_map(|r| r.iter().copied())
    }

    /// Largest |a - b| / max(1, |b|): absolute for entries of order one, relative beyond.
    fn max_scaled_diff(got: &[f64], want: &[f64], what: &str) -> f64 {
        assert_eq!(got.len(), want.len(), "{what}: length");
        got.iter()
            .zip(want)
            .map(|(g, w)| (g - w).abs() / w.abs().max(1.0))
            .fold(0.0, f64::max)
    }

    #[test]
    fn golden_se3_inverse() {
        let st = open("se3_inverse");
        let s = shape(&st, "input.T");
        assert_eq!(&s[s.len() - 2..], &[4, 4]);
        let ts = mat4s_f32(&f32s(&st, "input.T"));
        let got: Vec<f64> = ts
            .iter()
            .flat_map(se3_inverse_f32)
            .flatten()
            .map(f64::from)
            .collect();
        let got64: Vec<f64> = ts
            .iter()
            .flat_map(|t| se3_inverse(&t.map(|r| r.map(f64::from))))
            .flatten()
            .collect();
        // The float32 reference rounds a 3-term dot product (values of order 1): a few f32 ulp,
        // ~1e-6; our f64 result rounded once is the more accurate of the two.
        let d32 = max_scaled_diff(&got, &f64s(&st, "output.T_inv"), "T_inv");
        // Same formula on the same (widened) inputs in f64: only rounding-order differences.
        let d64 = max_abs_diff(&got64, &f64s(&st, "output_fp64.T_inv"), "T_inv fp64");
        println!("se3_inverse: f32 {d32:e}, f64 {d64:e}");
        assert!(d32 <= 2e-6 && d64 <= 1e-12, "f32 {d32:e}, f64 {d64:e}");
    }

    #[test]
    fn golden_pose_from_9d() {
        let st = open("pose_from_9d");
        let n = shape(&st, "input.rot9")[0];
        assert_eq!(shape(&st, "input.rot9"), vec![n, 9]);
        let rot9 = f32s(&st, "input.rot9");
        let t = f32s(&st, "input.t");
        let mut got = Vec::new();
        let mut got64 = Vec::new();
        for i in 0..n {
            let r9: [f32; 9] = std::array::from_fn(|k| rot9[i * 9 + k]);
            let ti = [t[i * 3], t[i * 3 + 1], t[i * 3 + 2]];
            got.extend(pose_from_9d(r9, ti).iter().flatten().map(|&x| f64::from(x)));
            let r = rotation_from_9d(r9.map(f64::from));
            let rm = Matrix3::from_fn(|a, b| r[a][b]);
            assert!((rm.determinant() - 1.0).abs() < 1e-12, "det {i}");
            assert!(
                (rm.transpose() * rm - Matrix3::identity()).amax() < 1e-12,
                "orth {i}"
            );
            for a in 0..3 {
                got64.extend(r[a]);
                got64.push(f64::from(ti[a]));
            }
            got64.extend([0.0, 0.0, 0.0, 1.0]);
        }
        // README: float32 vs float64 reference differ by up to 3.3e-6 ("a bit looser for inputs
        // with a small singular value"); our f64 SVD rounded once sits near the fp64 output.
        let d32 = max_abs_diff(&got, &f64s(&st, "output.pose"), "pose");
        // Two f64 SVDs of the same input (LAPACK vs nalgebra): rounding only (~1e-14 seen),
        // amplified for near-degenerate inputs; 1e-12 leaves margin.
        let d64 = max_abs_diff(&got64, &f64s(&st, "output_fp64.pose"), "pose fp64");
        println!("pose_from_9d: f32 {d32:e}, f64 {d64:e}");
        assert!(d32 <= 1e-5 && d64 <= 1e-12, "f32 {d32:e}, f64 {d64:e}");
    }

    #[test]
    fn golden_recover_intrinsic_from_rays() {
        let st = open("recover_intrinsic_from_rays_d");
        let s = shape(&st, "input.rays_d");
        assert_eq!(s.len(), 4, "rays shape {s:?}");
        let (v, h, w) = (s[0], s[1], s[2]);
        let rays = vec3s(&st, "input.rays_d");
        for (name, ndc, center) in [
            ("K", false, false),
            ("K_ndc", true, false),
            ("K_center", false, true),
            ("K_center_ndc", true, true),
        ] {
            let got: Vec<f64> = (0..v)
                .flat_map(|i| {
                    recover_intrinsic_from_rays(
                        &rays[i * h * w..(i + 1) * h * w],
                        h,
                        w,
                        ndc,
                        center,
                    )
                })
                .flatten()
                .collect();
            let want32 = f64s(&st, &format!("output.{name}"));
            let want64 = f64s(&st, &format!("output_fp64.{name}"));
            let d64 = max_scaled_diff(&got, &want64, name);
            let ref_gap = max_scaled_diff(&want32, &want64, name);
            let d32 = max_scaled_diff(&got, &want32, name);
            println!("{name}: vs fp64 {d64:e}, vs f32 {d32:e} (reference f32 vs f64 {ref_gap:e})");
            // f64 sums over H*W pixels in another order than torch's: ~3e-15 relative seen.
            assert!(d64 <= 1e-12, "{name}: vs fp64 {d64:e}");
            // f32 reference: its own f32-vs-f64 gap bounds how far it can be from us, with
            // margin for one extra rounding (f ~ 29, c ~ 15 in index units).
            assert!(d32 <= ref_gap + 1e-6, "{name}: vs f32 {d32:e}");
            // Whatever camera the golden set holds: a real one (positive, finite focal).
            assert!(
                got.chunks_exact(9)
                    .all(|k| k[0].is_finite() && k[0] > 0.0 && k[4].is_finite() && k[4] > 0.0),
                "{name}: {got:?}"
            );
        }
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

    /// Rotation about a unit axis by `angle` radians (Rodrigues).
    fn rot(axis: [f64; 3], angle: f64) -> Matrix3<f64> {
        nalgebra::Rotation3::from_axis_angle(
            &nalgebra::Unit::new_normalize(Vector3::from(axis)),
            angle,
        )
        .into_inner()
    }

    #[test]
    fn pose_from_9d_returns_rotations_and_fixes_reflections() {
        let r = rot([0.3, -1.0, 0.5], 2.1);
        let r9: [f32; 9] = std::array::from_fn(|k| r[(k / 3, k % 3)] as f32);
        let p = pose_from_9d(r9, [1.0, -2.0, 3.0]);
        for i in 0..3 {
            for j in 0..3 {
                assert!((f64::from(p[i][j]) - r[(i, j)]).abs() < 1e-6);
            }
        }
        assert_eq!(p[3], [0.0, 0.0, 0.0, 1.0]);
        assert_eq!([p[0][3], p[1][3], p[2][3]], [1.0, -2.0, 3.0]);
        // Row scaling does not matter; a reflection comes back as a proper rotation.
        let mut scaled = r9;
        scaled[3..6].iter_mut().for_each(|x| *x *= 7.0);
        let q = rotation_from_9d(scaled.map(f64::from));
        assert!((Matrix3::from_fn(|a, b| q[a][b]) - r).amax() < 1e-6);
        let mirrored: [f64; 9] =
            std::array::from_fn(|k| f64::from(r9[k]) * if k >= 6 { -1.0 } else { 1.0 });
        let q = rotation_from_9d(mirrored);
        assert!((Matrix3::from_fn(|a, b| q[a][b]).determinant() - 1.0).abs() < 1e-12);
        assert!(rotation_from_9d([f64::NAN; 9])[0][0].is_nan());
    }

    #[test]
    fn se3_inverse_inverts() {
        let r = rot([1.0, 2.0, -0.5], 0.7);
        let mut t = IDENTITY4;
        for i in 0..3 {
            for j in 0..3 {
                t[i][j] = r[(i, j)];
            }
        }
        (t[0][3], t[1][3], t[2][3]) = (0.5, -1.5, 4.0);
        let inv = se3_inverse(&t);
        for i in 0..4 {
            for j in 0..4 {
                let p: f64 = (0..4).map(|k| inv[i][k] * t[k][j]).sum();
                assert!((p - IDENTITY4[i][j]).abs() < 1e-14);
            }
        }
        assert_eq!(inv[3], [0.0, 0.0, 0.0, 1.0]);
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

    #[test]
    fn intrinsics_of_exact_rays() {
        // Rays of K = [[30, 0, 10], [0, 25, 7], [0, 0, 1]] on the index grid, random-ish scale.
        let (h, w) = (15, 21);
        let rays: Vec<[f32; 3]> = (0..h * w)
            .map(|i| {
                let (v, u) = ((i / w) as f32, (i % w) as f32);
                let s = 1.0 + (i % 7) as f32 * 0.25;
                [s * (u - 10.0) / 30.0, s * (v - 7.0) / 25.0, s]
            })
            .collect();
        let k = recover_intrinsic_from_rays(&rays, h, w, false, false);
        let want = [[30.0, 0.0, 10.0], [0.0, 25.0, 7.0], [0.0, 0.0, 1.0]];
        for i in 0..3 {
            for j in 0..3 {
                assert!(
                    (k[i][j] - want[i][j]).abs() < 1e-4,
                    "K[{i}][{j}] = {}",
                    k[i][j]
                );
            }
        }
        // Centre forced to the true centre gives the same focal lengths.
        let kc = recover_intrinsic_from_rays(&rays, h, w, false, true);
        assert!((kc[0][0] - 30.0).abs() < 1e-4 && (kc[1][1] - 25.0).abs() < 1e-4);
        assert_eq!((kc[0][2], kc[1][2]), (10.0, 7.0));
    }
}
