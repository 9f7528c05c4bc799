//! Nearest rotation to a raw 3×3 matrix (SVD orthogonalisation with the reflection fix).
//!
//! Done on the host in f64 with nalgebra: it is N tiny 3×3 problems. Consequence for training:
//! no gradient flows through the rotation (the translation keeps its gradient).

use nalgebra::Matrix3;

/// Row-normalise `m` (each row divided by max(‖row‖, 1e-12)), then return the rotation closest
/// to it: with `m = U S Vᵀ`, `R = U · diag(1, 1, det(U Vᵀ)) · Vᵀ`, the sign flip applied to the
/// singular direction of the smallest singular value. `m` is row-major.
pub fn nearest_rotation(m: [f64; 9]) -> [f64; 9] {
    let mut a = Matrix3::from_row_slice(&m);
    for mut row in a.row_iter_mut() {
        let n = row.norm().max(1e-12);
        row /= n;
    }
    let svd = a.svd(true, true);
    let (u, vt) = (svd.u.expect("U"), svd.v_t.expect("Vt"));
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        // Flip the direction of the smallest singular value: R = U V^T − 2 u_k v_kᵀ.
        let k = svd.singular_values.imin();
        r -= 2.0 * u.column(k) * vt.row(k);
    }
    let mut out = [0.0; 9];
    for i in 0..3 {
        for j in 0..3 {
            out[i * 3 + j] = r[(i, j)];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_is_orthonormal_with_det_one() {
        for m in [
            [1.0, 0.2, 0.0, -0.3, 1.0, 0.1, 0.0, 0.4, -1.0], // reflection-like (det < 0)
            [0.9, -0.1, 0.3, 0.2, 1.1, -0.2, 0.1, 0.3, 0.8],
        ] {
            let r = Matrix3::from_row_slice(&nearest_rotation(m));
            assert!((r.determinant() - 1.0).abs() < 1e-12);
            assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-12);
        }
    }

    #[test]
    fn rotation_is_fixed_point() {
        let c = 0.3f64.cos();
        let s = 0.3f64.sin();
        let m = [c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0];
        let r = nearest_rotation(m);
        for i in 0..9 {
            assert!((r[i] - m[i]).abs() < 1e-12);
        }
    }
}
