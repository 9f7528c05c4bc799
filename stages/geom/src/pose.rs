//! Rigid camera poses. [`CamToWorld`] is the pose type: `x_world = rotation * x_cam +
//! translation`, OpenCV camera axes (x right, y down, z forward), translation in the scene's
//! unit. Its inverse is a [`WorldToCam`] (what COLMAP's `images.txt` and the relative-pose
//! metrics use), a type of its own so the two directions cannot be mixed up.

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::rotation::nearest_rotation;

/// Camera-to-world pose as the row-major 3x4 matrix `[R | t]` of the tables' `pose` columns:
/// `world = R * camera + t`, OpenCV camera axes. Metres when the source is metric.
pub type PoseC2W = [f64; 12];

/// A [`PoseC2W`] as the homogeneous 4x4 camera-to-world matrix.
pub fn pose_matrix(p: &PoseC2W) -> Matrix4<f64> {
    Matrix4::new(
        p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8], p[9], p[10], p[11], 0.0, 0.0, 0.0,
        1.0,
    )
}

/// Camera-to-world rigid transform in f64: `x_world = rotation * x_cam + translation`
/// (OpenCV camera axes: x right, y down, z forward).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CamToWorld {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

/// World-to-camera rigid transform: `x_cam = rotation * x_world + translation`; the inverse of
/// a [`CamToWorld`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldToCam {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl CamToWorld {
    /// From the row-major `[R | t]` of the teacher's and the manifest's pose columns. The
    /// rotation is snapped to the nearest proper rotation (SVD, f64): a network's f32 rotation
    /// is orthonormal only to ~1e-7, and exports (quaternions, inverses) need an exact one.
    pub fn from_pose(p: &PoseC2W) -> Self {
        let m = Matrix3::from_fn(|i, j| p[4 * i + j]);
        CamToWorld {
            rotation: nearest_rotation(&m),
            translation: Vector3::new(p[3], p[7], p[11]),
        }
    }

    /// As an isometry (camera to world), for composing relative motions. The rotation is
    /// taken as it is: it must already be a rotation.
    pub fn to_isometry(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(self.translation),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(self.rotation)),
        )
    }

    /// From an isometry that maps camera coordinates to the world.
    pub fn from_isometry(m: &Isometry3<f64>) -> Self {
        CamToWorld {
            rotation: *m.rotation.to_rotation_matrix().matrix(),
            translation: m.translation.vector,
        }
    }

    /// The row-major `[R | t]` of the tables.
    pub fn to_pose(&self) -> PoseC2W {
        let m = self.matrix();
        std::array::from_fn(|k| m[k / 4][k % 4])
    }

    /// A camera-frame point in the world, in f64.
    pub fn apply(&self, p: [f32; 3]) -> [f64; 3] {
        let q = self.rotation * Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
            + self.translation;
        [q.x, q.y, q.z]
    }

    /// `[R | t]` as a 4x4 row-major matrix.
    pub fn matrix(&self) -> [[f64; 4]; 4] {
        let (r, t) = (&self.rotation, &self.translation);
        [
            [r[(0, 0)], r[(0, 1)], r[(0, 2)], t.x],
            [r[(1, 0)], r[(1, 1)], r[(1, 2)], t.y],
            [r[(2, 0)], r[(2, 1)], r[(2, 2)], t.z],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }

    /// The world-to-camera transform: `[R^T | -R^T t]` (exact for a rotation; no general
    /// inverse and none of its conditioning).
    pub fn inverse(&self) -> WorldToCam {
        let (rotation, translation) = rigid_inverse(&self.rotation, &self.translation);
        WorldToCam {
            rotation,
            translation,
        }
    }
}

impl WorldToCam {
    /// The camera-to-world transform: `[R^T | -R^T t]`, as [`CamToWorld::inverse`].
    pub fn inverse(&self) -> CamToWorld {
        let (rotation, translation) = rigid_inverse(&self.rotation, &self.translation);
        CamToWorld {
            rotation,
            translation,
        }
    }
}

/// `(R^T, -R^T t)`: the inverse of `x' = R x + t` for a rotation `R`, the one formula behind
/// both poses' `inverse` and [`se3_inverse`].
fn rigid_inverse(r: &Matrix3<f64>, t: &Vector3<f64>) -> (Matrix3<f64>, Vector3<f64>) {
    let rt = r.transpose();
    let t = -(rt * t);
    (rt, t)
}

/// Rigid inverse of a homogeneous SE(3) matrix (camera-to-world or world-to-camera alike):
/// `[[R, t], [0, 1]]^-1 = [[R^T, -R^T t], [0, 1]]`, bottom row written exactly.
///
/// Only the top 3x4 block is read and `R` is assumed orthonormal. Transposing rather than
/// inverting keeps the reference's arithmetic for near-orthonormal float32 inputs; `t` keeps
/// the input's unit.
pub fn se3_inverse(e: &Matrix4<f64>) -> Matrix4<f64> {
    let (r_t, t) = rigid_inverse(
        &e.fixed_view::<3, 3>(0, 0).into_owned(),
        &e.fixed_view::<3, 1>(0, 3).into_owned(),
    );
    let mut out = Matrix4::identity();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&r_t);
    out.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn se3_inverse_inverts() {
        let r = nalgebra::Rotation3::from_axis_angle(
            &nalgebra::Unit::new_normalize(Vector3::new(1.0, 2.0, -0.5)),
            0.7,
        )
        .into_inner();
        let mut t = Matrix4::identity();
        t.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        (t[(0, 3)], t[(1, 3)], t[(2, 3)]) = (0.5, -1.5, 4.0);
        let inv = se3_inverse(&t);
        let id = Matrix4::<f64>::identity();
        for i in 0..4 {
            for j in 0..4 {
                let p: f64 = (0..4).map(|k| inv[(i, k)] * t[(k, j)]).sum();
                assert!((p - id[(i, j)]).abs() < 1e-14);
            }
        }
        assert_eq!(
            [inv[(3, 0)], inv[(3, 1)], inv[(3, 2)], inv[(3, 3)]],
            [0.0, 0.0, 0.0, 1.0]
        );
    }
}
