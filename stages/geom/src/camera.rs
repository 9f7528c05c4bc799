//! The camera model and pi3's camera utilities: pinhole [`Intrinsics`], the camera head's 9-D
//! rotation to pose ([`pose_from_9d`]), intrinsics recovered from ray directions
//! ([`recover_intrinsic_from_rays`]).
//!
//! Camera frame x right, y down, z forward. 4x4 matrices here are row-major `[[f32; 4]; 4]`
//! (`m[row][col]`), acting on column vectors: `p' = M [p; 1]`. The math is f64 (nalgebra); f32
//! entry points widen on the way in and round once on the way out, so they are at least as
//! accurate as the float32 reference.

use nalgebra::{Matrix4, Point3};

use crate::pose::se3_inverse;
use crate::rotation::rotation_from_9d;

/// Pinhole intrinsics in pixels: `u = fx * x / z + cx`, `v = fy * y / z + cy`, pixel centres at
/// integer coordinates. The image size is not part of it: a camera that needs one carries it
/// beside (the synthetic renderer's `Camera`, the tables' `width` and `height` columns).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// `(u, v) = (fx x / z + cx, fy y / z + cy)`; meaningful for `z > 0` only.
    pub fn project(&self, p: &Point3<f64>) -> (f64, f64) {
        (self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy)
    }

    /// The camera point at depth `z` (camera-frame z) seen at pixel position `(u, v)`; the
    /// inverse of [`Intrinsics::project`]. Computed as `(u - cx) * z / fx`: the synthetic
    /// scenes' depth and points were rendered with this rounding (the teacher and eval divide
    /// first, `(u - cx) / fx * z`, and keep their own arithmetic).
    pub fn unproject(&self, u: f64, v: f64, z: f64) -> Point3<f64> {
        Point3::new((u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy, z)
    }
}

/// [`se3_inverse`] of an f32 transform (pi3's float32 entry point), computed in f64 and rounded
/// once.
pub fn se3_inverse_f32(t: &[[f32; 4]; 4]) -> [[f32; 4]; 4] {
    let inv = se3_inverse(&Matrix4::from_fn(|i, j| f64::from(t[i][j])));
    std::array::from_fn(|i| std::array::from_fn(|j| inv[(i, j)] as f32))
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::golden::*;
    use nalgebra::Matrix3;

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
            .flat_map(|t| {
                let inv = se3_inverse(&Matrix4::from_fn(|i, j| f64::from(t[i][j])));
                (0..16).map(move |k| inv[(k / 4, k % 4)])
            })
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
