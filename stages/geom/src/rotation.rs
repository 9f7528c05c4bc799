//! The nearest rotation (SVD polar factor with the reflection fix), once for the project: the
//! camera head's 9-D output, poses read from files and the exports all snap through
//! [`nearest_rotation`]. (`ott3r_nn` keeps a tensor version for training, whose derivative
//! needs the singular values; its forward values agree with this one.)

use nalgebra::Matrix3;

/// Floor of the row norms in [`rotation_from_9d`].
const ROW_NORM_EPS: f64 = 1e-12;

/// `U V^T` of the SVD `m = U S V^T` (singular values descending), with the sign of the last
/// singular direction flipped when that would be a reflection (det -1): the rotation nearest
/// to `m` in the Frobenius sense. A matrix whose SVD yields no singular vectors comes back
/// unchanged.
pub fn nearest_rotation(m: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = m.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return *m;
    };
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        let mut u2 = u;
        u2.column_mut(2).neg_mut();
        r = u2 * vt;
    }
    r
}

/// The rotation of the camera head's 9-D output, in f64.
///
/// `rot9` is a row-major 3x3 `M`; each **row** is normalized, `x / max(|x|, 1e-12)`; then
/// [`nearest_rotation`]: with `M = U S V^T`, `R = U diag(1, 1, d) V^T`, `d = sign(det(U V^T))`.
/// The fix flips the axis of the smallest singular value, so inputs with `det(M) < 0` still
/// give `det(R) = +1`.
///
/// Non-finite input gives an all-NaN matrix.
pub fn rotation_from_9d(rot9: [f64; 9]) -> [[f64; 3]; 3] {
    let mut m = Matrix3::from_row_slice(&rot9);
    for mut row in m.row_iter_mut() {
        let n = row.norm().max(ROW_NORM_EPS);
        row /= n;
    }
    // Checked here: an SVD of non-finite values need not terminate.
    if !m.iter().all(|x| x.is_finite()) {
        return [[f64::NAN; 3]; 3];
    }
    let r = nearest_rotation(&m);
    [0, 1, 2].map(|i| [0, 1, 2].map(|j| r[(i, j)]))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `rotation_from_9d` flattened row-major.
    fn rot9(m: [f64; 9]) -> [f64; 9] {
        let r = rotation_from_9d(m);
        std::array::from_fn(|k| r[k / 3][k % 3])
    }

    #[test]
    fn rotation_is_orthonormal_with_det_one() {
        for m in [
            [1.0, 0.2, 0.0, -0.3, 1.0, 0.1, 0.0, 0.4, -1.0], // reflection-like (det < 0)
            [0.9, -0.1, 0.3, 0.2, 1.1, -0.2, 0.1, 0.3, 0.8],
        ] {
            let r = Matrix3::from_row_slice(&rot9(m));
            assert!((r.determinant() - 1.0).abs() < 1e-12);
            assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-12);
        }
    }

    #[test]
    fn rotation_is_fixed_point() {
        let c = 0.3f64.cos();
        let s = 0.3f64.sin();
        let m = [c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0];
        let r = rot9(m);
        for i in 0..9 {
            assert!((r[i] - m[i]).abs() < 1e-12);
        }
    }
}
