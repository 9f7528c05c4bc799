//! Rigid camera poses. [`CamToWorld`] is the pose type: `x_world = rotation * x_cam +
//! translation`, OpenCV camera axes (x right, y down, z forward), translation in the scene's
//! unit. Its inverse is a [`WorldToCam`] (what COLMAP's `images.txt` and the relative-pose
//! metrics use), a type of its own so the two directions cannot be mixed up.
//!
//! The tables store a pose as 12 f64, the row-major `[R | t]` of a [`CamToWorld`]
//! ([`CamToWorld::to_row`] / [`CamToWorld::from_row`], lossless both ways); nothing else should
//! hold a pose as a bare array.

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::rotation::nearest_rotation;

/// Camera-to-world rigid transform in f64: `x_world = rotation * x_cam + translation`
/// (OpenCV camera axes: x right, y down, z forward).
///
/// `rotation` is what the source gave: a table row or a pose file may hold a rotation that is
/// off by rounding or a small scale (7-Scenes' are scaled by about 0.9999), kept as it is so a
/// row reads back bit for bit; [`CamToWorld::with_nearest_rotation`] snaps it.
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
    /// From the row-major `[R | t]` of a table's pose column, exactly.
    pub fn from_row(p: &[f64; 12]) -> Self {
        CamToWorld {
            rotation: Matrix3::from_fn(|i, j| p[4 * i + j]),
            translation: Vector3::new(p[3], p[7], p[11]),
        }
    }

    /// The row-major `[R | t]` of a table's pose column.
    pub fn to_row(&self) -> [f64; 12] {
        let m = self.matrix();
        std::array::from_fn(|k| m[k / 4][k % 4])
    }

    /// The rotation snapped to the nearest proper rotation (SVD, f64), always: a network's f32
    /// rotation is orthonormal only to ~1e-7, and exports (quaternions, inverses) and the
    /// photometric refinement need an exact one.
    pub fn with_nearest_rotation(&self) -> Self {
        CamToWorld {
            rotation: nearest_rotation(&self.rotation),
            translation: self.translation,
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

    /// The homogeneous 4x4 `[[R, t], [0, 0, 0, 1]]`, bottom row exact.
    pub fn to_homogeneous(&self) -> Matrix4<f64> {
        homogeneous(&self.rotation, &self.translation)
    }

    /// The top 3x4 block of a homogeneous camera-to-world matrix (its bottom row is not read).
    pub fn from_homogeneous(m: &Matrix4<f64>) -> Self {
        let (rotation, translation) = top_block(m);
        CamToWorld {
            rotation,
            translation,
        }
    }

    /// A camera-frame point in the world: `R p + t`, each coordinate summed left to right
    /// (`r0 x + r1 y + r2 z + t`), the arithmetic the tables' consumers have always used.
    pub fn transform(&self, p: [f64; 3]) -> [f64; 3] {
        let (r, t) = (&self.rotation, &self.translation);
        std::array::from_fn(|i| r[(i, 0)] * p[0] + r[(i, 1)] * p[1] + r[(i, 2)] * p[2] + t[i])
    }

    /// A camera-frame f32 point in the world, in f64.
    pub fn apply(&self, p: [f32; 3]) -> [f64; 3] {
        self.transform(p.map(f64::from))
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
    /// The world frame is the camera's.
    pub fn identity() -> Self {
        WorldToCam {
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// The camera-to-world transform: `[R^T | -R^T t]`, as [`CamToWorld::inverse`].
    pub fn inverse(&self) -> CamToWorld {
        let (rotation, translation) = rigid_inverse(&self.rotation, &self.translation);
        CamToWorld {
            rotation,
            translation,
        }
    }

    /// The homogeneous 4x4 `[[R, t], [0, 0, 0, 1]]`, bottom row exact.
    pub fn to_homogeneous(&self) -> Matrix4<f64> {
        homogeneous(&self.rotation, &self.translation)
    }

    /// The top 3x4 block of a homogeneous world-to-camera matrix (its bottom row is not read).
    pub fn from_homogeneous(m: &Matrix4<f64>) -> Self {
        let (rotation, translation) = top_block(m);
        WorldToCam {
            rotation,
            translation,
        }
    }
}

fn homogeneous(r: &Matrix3<f64>, t: &Vector3<f64>) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(t);
    m
}

fn top_block(m: &Matrix4<f64>) -> (Matrix3<f64>, Vector3<f64>) {
    (
        m.fixed_view::<3, 3>(0, 0).into_owned(),
        m.fixed_view::<3, 1>(0, 3).into_owned(),
    )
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

    /// A table row reads back bit for bit, a slightly scaled rotation included (7-Scenes'
    /// files), and its inverse is the transpose form.
    #[test]
    fn rows_round_trip_exactly() {
        let r = nalgebra::Rotation3::from_euler_angles(0.3, -1.2, 2.5).into_inner() * 0.9999;
        let row: [f64; 12] = std::array::from_fn(|k| {
            if k % 4 == 3 {
                [0.1, -2.0 / 3.0, 7.5][k / 4]
            } else {
                r[(k / 4, k % 4)]
            }
        });
        let p = CamToWorld::from_row(&row);
        assert_eq!(p.to_row().map(f64::to_bits), row.map(f64::to_bits));
        assert_eq!(p.rotation, r);
        assert_eq!(CamToWorld::from_homogeneous(&p.to_homogeneous()), p);
        let w = p.inverse();
        assert_eq!(w.rotation, r.transpose());
        assert_eq!(w.to_homogeneous(), se3_inverse(&p.to_homogeneous()));
        let x = [0.25, -1.5, 3.0];
        let via = p.rotation * Vector3::from(x) + p.translation;
        assert_eq!(p.transform(x), [via.x, via.y, via.z]);
    }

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
