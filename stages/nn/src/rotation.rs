//! Nearest rotation to a raw 3×3 matrix (SVD orthogonalisation with the reflection fix) on
//! tensors, for the camera head.
//!
//! The f64 function is `ott3r_geom::rotation_from_9d` (row normalisation, then
//! `ott3r_geom::nearest_rotation`). Here the SVD is done on the host in f64 with nalgebra (N tiny
//! 3×3 problems) and [`nearest_rotation_tensor`] adds the exact derivative back as a tensor
//! expression, so the rotation head (`fc_rot`) gets its gradient while the forward values stay
//! the host's. It keeps its own SVD step because the derivative needs the singular values.

use burn::tensor::{Tensor, TensorData};
use nalgebra::Matrix3;

/// Host SVD of one row-normalised matrix with the reflection fix folded in:
/// `m = U' diag(s') Vᵀ` with `R = U' Vᵀ` a rotation (U' = U with the column of the smallest
/// singular value negated when det(U Vᵀ) < 0, and that singular value negated too).
fn signed_svd(m: &Matrix3<f64>) -> (Matrix3<f64>, [f64; 3], Matrix3<f64>) {
    let svd = m.svd(true, true);
    let (mut u, vt) = (svd.u.expect("U"), svd.v_t.expect("Vt"));
    let mut s = [
        svd.singular_values[0],
        svd.singular_values[1],
        svd.singular_values[2],
    ];
    if (u * vt).determinant() < 0.0 {
        let k = svd.singular_values.imin();
        u.column_mut(k).neg_mut();
        s[k] = -s[k];
    }
    (u, s, vt.transpose())
}

/// `ott3r_geom::rotation_from_9d` on a batch `rot9 [B, 9]` (row-major 3×3 each) -> rotations
/// `[B, 3, 3]` that carry gradients.
///
/// Forward: the host result (row normalisation, SVD, reflection fix). Backward: with the
/// row-normalised `M = U' diag(s') Vᵀ` and `R = U' Vᵀ` (see `signed_svd`), the derivative of
/// the (generalised) polar factor is `dR = U' Ω Vᵀ`, `Ω_ij = (F_ij − F_ji) / (s'_i + s'_j)`,
/// `F = U'ᵀ dM V`. It is added as `U' (Ω(M) − detach(Ω(M))) Vᵀ`, which is exactly zero in the
/// forward pass and has that Jacobian; the row normalisation is an ordinary tensor op.
pub fn nearest_rotation_tensor(rot9: Tensor<2>) -> Tensor<3> {
    let [b, _] = rot9.dims();
    let device = rot9.device();
    let dtype = rot9.dtype();
    let m = rot9.reshape([b, 3, 3]);
    let norms = (m.clone() * m.clone()).sum_dim(2).sqrt().clamp_min(1e-12);
    let mn = m / norms;
    let host: Vec<f64> = mn
        .to_data()
        .try_to_vec_as::<f64>()
        .expect("rotation values");
    let (mut uu, mut vv, mut rr, mut inv) = (
        Vec::with_capacity(9 * b),
        Vec::with_capacity(9 * b),
        Vec::with_capacity(9 * b),
        Vec::with_capacity(9 * b),
    );
    for c in host.chunks_exact(9) {
        let (u, s, v) = signed_svd(&Matrix3::from_row_slice(c));
        let r = u * v.transpose();
        for i in 0..3 {
            for j in 0..3 {
                uu.push(u[(i, j)]);
                vv.push(v[(i, j)]);
                rr.push(r[(i, j)]);
                // s'_i + s'_j > 0 except for degenerate inputs; clamp so a near-singular raw
                // matrix gives a large but finite gradient.
                let d = s[i] + s[j];
                inv.push(if i == j {
                    0.0
                } else {
                    1.0 / if d.abs() < 1e-6 {
                        1e-6f64.copysign(d)
                    } else {
                        d
                    }
                });
            }
        }
    }
    let t = |v: Vec<f64>| Tensor::<3>::from_data(TensorData::new(v, [b, 3, 3]), (&device, dtype));
    let (u, v, r, inv) = (t(uu), t(vv), t(rr), t(inv));
    let f = u.clone().swap_dims(1, 2).matmul(mn).matmul(v.clone());
    let omega = (f.clone() - f.swap_dims(1, 2)) * inv;
    let d = u
        .matmul(omega.clone() - omega.detach())
        .matmul(v.swap_dims(1, 2));
    r + d
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The host reference: `ott3r_geom::rotation_from_9d`, flattened row-major.
    fn nearest_rotation(m: [f64; 9]) -> [f64; 9] {
        let r = ott3r_geom::rotation_from_9d(m);
        std::array::from_fn(|k| r[k / 3][k % 3])
    }

    /// The analytic derivative used by `nearest_rotation_tensor` agrees with finite
    /// differences of `nearest_rotation` (including a reflection case).
    #[test]
    fn polar_derivative_matches_finite_differences() {
        for m in [
            [1.0, 0.2, 0.0, -0.3, 1.0, 0.1, 0.0, 0.4, -1.0],
            [0.9, -0.1, 0.3, 0.2, 1.1, -0.2, 0.1, 0.3, 0.8],
        ] {
            // Work on the row-normalised matrix (the normalisation's own derivative is a tensor op).
            let a = Matrix3::from_row_slice(&nearest_rotation_input(m));
            let (u, s, v) = signed_svd(&a);
            for k in 0..9 {
                let mut dm = Matrix3::zeros();
                dm[(k / 3, k % 3)] = 1.0;
                let f = u.transpose() * dm * v;
                let mut om = Matrix3::zeros();
                for i in 0..3 {
                    for j in 0..3 {
                        if i != j {
                            om[(i, j)] = (f[(i, j)] - f[(j, i)]) / (s[i] + s[j]);
                        }
                    }
                }
                let analytic = u * om * v.transpose();
                let h = 1e-6;
                let (mut p, mut q) = (a, a);
                p[(k / 3, k % 3)] += h;
                q[(k / 3, k % 3)] -= h;
                let rot = |x: Matrix3<f64>| {
                    let (u, _, v) = signed_svd(&x);
                    u * v.transpose()
                };
                let numeric = (rot(p) - rot(q)) / (2.0 * h);
                assert!(
                    (analytic - numeric).norm() < 1e-6,
                    "entry {k}: {analytic} vs {numeric}"
                );
            }
        }
    }

    fn nearest_rotation_input(m: [f64; 9]) -> [f64; 9] {
        let mut a = Matrix3::from_row_slice(&m);
        for mut row in a.row_iter_mut() {
            let n = row.norm();
            row /= n;
        }
        let mut o = [0.0; 9];
        for i in 0..9 {
            o[i] = a[(i / 3, i % 3)];
        }
        o
    }

    #[test]
    fn tensor_rotation_equals_host_rotation() {
        let dev = burn::tensor::Device::flex();
        let m = [
            1.0, 0.2, 0.0, -0.3, 1.0, 0.1, 0.0, 0.4, -1.0, 0.9, -0.1, 0.3, 0.2, 1.1, -0.2, 0.1,
            0.3, 0.8,
        ];
        let t = Tensor::<2>::from_data(
            TensorData::new(m.to_vec(), [2, 9]),
            (&dev, burn::tensor::DType::F64),
        );
        let r: Vec<f64> = nearest_rotation_tensor(t)
            .to_data()
            .try_to_vec_as::<f64>()
            .unwrap();
        for b in 0..2 {
            let h = nearest_rotation(m[9 * b..9 * b + 9].try_into().unwrap());
            for i in 0..9 {
                assert!((r[9 * b + i] - h[i]).abs() < 1e-12);
            }
        }
    }
}
