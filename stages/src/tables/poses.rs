//! The manifest's camera-to-world poses ([`CamToWorld`]) from the rigid
//! transforms dataset files give: the checks a pose must pass (orthonormal rotation within a
//! tolerance, no reflection, a `0 0 0 1` bottom row) and the pose built from the nearest
//! rotation. `ingest` (manifest CSVs) and the `dataset` adapters share them.

use ott3r_geom::CamToWorld;

pub type Mat3 = [[f64; 3]; 3];

/// Orthonormality tolerance of poses in a manifest CSV (printed by whatever wrote it, often to
/// 6-8 digits): it catches a wrong column (scaled, transposed, garbled), not the tracking.
pub const ROTATION_TOLERANCE: f64 = 1e-3;

/// Largest entry of |R Rᵀ - I|.
pub fn orthonormal_error(r: &Mat3) -> f64 {
    let mut worst: f64 = 0.0;
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            let d = (dot - want).abs();
            if d.is_nan() {
                return f64::NAN; // `max` would drop it
            }
            worst = worst.max(d);
        }
    }
    worst
}

pub fn det3(r: &Mat3) -> f64 {
    r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0])
}

/// Why `r` is not a rotation within `tol`, if it is not. A reflection (det -1) is
/// orthonormal but would mirror the scene, so it is refused as well.
pub fn rotation_problem(r: &Mat3, tol: f64) -> Option<String> {
    let e = orthonormal_error(r);
    if e.is_nan() || e > tol {
        return Some(format!(
            "the rotation is not orthonormal (max |R Rᵀ - I| = {e:.2e}, tolerance {tol:.0e})"
        ));
    }
    let d = det3(r);
    if d < 0.0 {
        return Some(format!(
            "the rotation has determinant {d:.4} (a reflection, not a rotation)"
        ));
    }
    None
}

/// Why the bottom row of a 4x4 rigid transform is not `0 0 0 1`, if it is not.
pub fn bottom_row_problem(row: &[f64]) -> Option<String> {
    let ok =
        row.len() == 4 && row[..3].iter().all(|v| v.abs() <= 1e-6) && (row[3] - 1.0).abs() <= 1e-6;
    (!ok).then(|| {
        format!(
            "the last row must be `0 0 0 1` for a rigid transform, found `{}`",
            join(row)
        )
    })
}

fn join(v: &[f64]) -> String {
    v.iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(" ")
}

/// The camera-to-world pose `[R | t]`, `R` made a rotation ([`nearest_rotation`]).
pub fn pose(r: &Mat3, t: &[f64; 3]) -> CamToWorld {
    let r = nearest_rotation(r);
    CamToWorld {
        rotation: nalgebra::Matrix3::from_fn(|i, j| r[i][j]),
        translation: nalgebra::Vector3::from(*t),
    }
}

/// The rotation nearest to `r` ([`ott3r_geom::nearest_rotation`]). Pose files that pass
/// [`rotation_problem`] may still be off by up to its tolerance: 7-Scenes' KinectFusion
/// rotations are scaled by about 0.9999, which would enter every relative pose and world point
/// (and hid rotation errors below 2 degrees in the metrics); the rigid pose the file means is
/// the nearest rotation.
pub fn nearest_rotation(r: &Mat3) -> Mat3 {
    // A rotation to rounding stays bit for bit what the file said.
    if orthonormal_error(r) <= 1e-12 {
        return *r;
    }
    let q = ott3r_geom::nearest_rotation(&nalgebra::Matrix3::from_fn(|i, j| r[i][j]));
    std::array::from_fn(|i| std::array::from_fn(|j| q[(i, j)]))
}

/// The inverse of the rigid transform `x' = R x + t`: `x = Rᵀ x' - Rᵀ t`
/// ([`ott3r_geom::WorldToCam::inverse`]). Used to turn world-to-camera into camera-to-world;
/// exact for a rotation, no general 4x4 inverse needed (and none of its conditioning problems).
pub fn invert_rigid(r: &Mat3, t: &[f64; 3]) -> CamToWorld {
    let r = nearest_rotation(r);
    let w2c = ott3r_geom::WorldToCam {
        rotation: nalgebra::Matrix3::from_fn(|i, j| r[i][j]),
        translation: nalgebra::Vector3::from(*t),
    };
    let c2w = w2c.inverse();
    let rt: Mat3 = std::array::from_fn(|i| std::array::from_fn(|j| c2w.rotation[(i, j)]));
    pose(&rt, &c2w.translation.into())
}
