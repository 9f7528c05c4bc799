//! COLMAP's text model (`cameras.txt`, `images.txt`, `points3D.txt`), as COLMAP's
//! `model_converter`, its Python `read_write_model.py` and Gaussian-splatting trainers read it.
//!
//! Conventions of the format (COLMAP's documentation, "Output format"):
//! - `images.txt` stores **world-to-camera** `R, t` (`x_cam = R x_world + t`) as the unit
//!   quaternion `QW QX QY QZ` (Hamilton, scalar first) and `TX TY TZ`; the camera centre is
//!   `-R^T t`. Camera axes are OpenCV's (x right, y down, z forward), as ours.
//! - Image coordinates put the centre of the top-left pixel at (0.5, 0.5); our intrinsics put
//!   it at (0, 0), so principal points gain half a pixel.
//! - `PINHOLE` parameters are `fx fy cx cy`.

use std::fmt::Write as _;

use nalgebra::{Matrix3, Quaternion, UnitQuaternion};
use ott3r_geom::WorldToCam;

/// A pinhole camera in COLMAP's pixel convention, at the resolution of the image file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColmapCamera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// One registered image: world-to-camera pose, its camera and its 2D observations
/// `(x, y, point3d_id)` in the image's pixels.
#[derive(Debug, Clone)]
pub struct ColmapImage {
    pub name: String,
    pub world_to_cam: WorldToCam,
    pub points2d: Vec<(f64, f64, u64)>,
}

/// One 3D point with its colour and the images that see it, as `(image_index, point2d_index)`
/// (0-based indices into the image list and its `points2d`; ids in the files are 1-based).
#[derive(Debug, Clone)]
pub struct ColmapPoint {
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    pub track: Vec<(usize, usize)>,
}

/// The unit quaternion `(w, x, y, z)` of a rotation matrix, with `w >= 0` (COLMAP's choice of
/// sign is free; a non-negative scalar part keeps files comparable).
pub fn rotation_to_quaternion(r: &Matrix3<f64>) -> [f64; 4] {
    let q = UnitQuaternion::from_matrix(r);
    let q = if q.w < 0.0 {
        -q.into_inner()
    } else {
        q.into_inner()
    };
    [q.w, q.i, q.j, q.k]
}

/// The rotation matrix of a quaternion `(w, x, y, z)` (normalised first).
pub fn quaternion_to_rotation(q: [f64; 4]) -> Matrix3<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
        .to_rotation_matrix()
        .into_inner()
}

/// `cameras.txt`: camera i (1-based id i + 1) per entry.
pub fn cameras_txt(cams: &[ColmapCamera]) -> String {
    let mut s = String::from("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n");
    let _ = writeln!(s, "# Number of cameras: {}", cams.len());
    for (i, c) in cams.iter().enumerate() {
        let _ = writeln!(
            s,
            "{} PINHOLE {} {} {} {} {} {}",
            i + 1,
            c.width,
            c.height,
            c.fx,
            c.fy,
            c.cx,
            c.cy
        );
    }
    s
}

/// `images.txt`: image i has id i + 1 and camera id i + 1 (one camera per image: each view's
/// intrinsics are fitted on its own).
pub fn images_txt(images: &[ColmapImage]) -> String {
    let obs: usize = images.iter().map(|i| i.points2d.len()).sum();
    let mut s = String::from(
        "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
    );
    let _ = writeln!(
        s,
        "# Number of images: {}, mean observations per image: {}",
        images.len(),
        if images.is_empty() {
            0.0
        } else {
            obs as f64 / images.len() as f64
        }
    );
    for (i, im) in images.iter().enumerate() {
        let q = rotation_to_quaternion(&im.world_to_cam.rotation);
        let t = &im.world_to_cam.translation;
        let _ = writeln!(
            s,
            "{} {} {} {} {} {} {} {} {} {}",
            i + 1,
            q[0],
            q[1],
            q[2],
            q[3],
            t.x,
            t.y,
            t.z,
            i + 1,
            im.name
        );
        let mut line = String::new();
        for (k, (x, y, id)) in im.points2d.iter().enumerate() {
            if k > 0 {
                line.push(' ');
            }
            let _ = write!(line, "{x} {y} {id}");
        }
        s.push_str(&line);
        s.push('\n');
    }
    s
}

/// `points3D.txt`: point j has id j + 1; `ERROR` (the mean reprojection error) is 0: the points
/// come from depth, not triangulation.
pub fn points3d_txt(points: &[ColmapPoint]) -> String {
    let len: usize = points.iter().map(|p| p.track.len()).sum();
    let mut s = String::from("# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n");
    let _ = writeln!(
        s,
        "# Number of points: {}, mean track length: {}",
        points.len(),
        if points.is_empty() {
            0.0
        } else {
            len as f64 / points.len() as f64
        }
    );
    for (j, p) in points.iter().enumerate() {
        let _ = write!(
            s,
            "{} {} {} {} {} {} {} 0",
            j + 1,
            p.xyz[0],
            p.xyz[1],
            p.xyz[2],
            p.rgb[0],
            p.rgb[1],
            p.rgb[2]
        );
        for (im, k) in &p.track {
            let _ = write!(s, " {} {k}", im + 1);
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    #[test]
    // Angles just short of -pi and pi/2 on purpose: next to the quaternion's branch points.
    #[allow(clippy::approx_constant)]
    fn quaternions_round_trip_rotations_to_1e_12() {
        for (a, b, c) in [
            (0.0, 0.0, 0.0),
            (3.1, 0.2, -0.4),
            (0.0, std::f64::consts::PI, 0.0),
            (1.0, -2.0, 3.0),
            (-3.14159, 1.5707, 0.7),
        ] {
            let r = *Rotation3::from_euler_angles(a, b, c).matrix();
            let q = rotation_to_quaternion(&r);
            assert!(q[0] >= 0.0);
            assert!(((q.iter().map(|v| v * v).sum::<f64>()) - 1.0).abs() < 1e-12);
            assert!(
                (quaternion_to_rotation(q) - r).abs().max() < 1e-12,
                "{a} {b} {c}"
            );
        }
        // Identity is (1, 0, 0, 0); a half turn about z is (0, 0, 0, 1).
        assert_eq!(
            rotation_to_quaternion(&Matrix3::identity()),
            [1.0, 0.0, 0.0, 0.0]
        );
        let q =
            rotation_to_quaternion(&Matrix3::new(-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0));
        assert!(
            (q[3].abs() - 1.0).abs() < 1e-12 && q[0].abs() < 1e-12,
            "{q:?}"
        );
    }

    #[test]
    fn files_have_colmaps_line_layout() {
        let cams = [ColmapCamera {
            width: 64,
            height: 48,
            fx: 50.0,
            fy: 51.0,
            cx: 32.0,
            cy: 24.0,
        }];
        assert!(cameras_txt(&cams).ends_with("\n1 PINHOLE 64 48 50 51 32 24\n"));
        let im = ColmapImage {
            name: "a.png".into(),
            world_to_cam: WorldToCam {
                rotation: Matrix3::identity(),
                translation: nalgebra::Vector3::new(1.0, 2.0, 3.0),
            },
            points2d: vec![(0.5, 0.5, 1)],
        };
        let t = images_txt(&[im]);
        let lines: Vec<&str> = t.lines().filter(|l| !l.starts_with('#')).collect();
        assert_eq!(lines, ["1 1 0 0 0 1 2 3 1 a.png", "0.5 0.5 1"]);
        let p = points3d_txt(&[ColmapPoint {
            xyz: [1.0, 2.0, 3.0],
            rgb: [10, 20, 30],
            track: vec![(0, 0)],
        }]);
        assert!(p.ends_with("\n1 1 2 3 10 20 30 0 1 0\n"), "{p}");
    }
}
