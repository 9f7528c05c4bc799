//! `transforms.json`: the scene in nerfstudio's data format (also read by instant-ngp and most
//! Gaussian-splatting trainers), beside the COLMAP model.
//!
//! Per frame: `file_path` (the source image, as the manifest names it), the pinhole at the
//! image's own resolution (`fl_x, fl_y, cx, cy, w, h`, pixel centres at +0.5 as in COLMAP), and
//! `transform_matrix`, the camera-to-world pose in nerfstudio's OpenGL camera axes (x right,
//! y up, z backward): ours (OpenCV: y down, z forward) with its y and z columns negated. With
//! depth maps, `depth_file_path` names the 16-bit millimetre PNG (at the maps' resolution;
//! nerfstudio resizes it to the image) and `depth_unit_scale_factor` is 0.001. `ply_file_path`
//! names the cloud, which splatfacto can start from.

use serde_json::{json, Value};

use super::frames::Placed;
use ott3r_geom::CamToWorld;

/// The camera-to-world pose in OpenGL camera axes, 4x4 row-major: `R diag(1, -1, -1)`, same
/// centre.
pub fn opengl_camera_to_world(pose: &CamToWorld) -> [[f64; 4]; 4] {
    let mut m = pose.matrix();
    for row in m.iter_mut().take(3) {
        row[1] = -row[1];
        row[2] = -row[2];
    }
    m
}

/// The document for `frames` (in export order); `depth_maps` says whether `depth/<name>.png`
/// were written.
pub fn transforms_json(frames: &[Placed], depth_maps: bool) -> Value {
    let frames: Vec<Value> = frames
        .iter()
        .map(|f| {
            let (i, k) = (&f.info, &f.k);
            let (sx, sy) = (
                i.image_width as f64 / i.width as f64,
                i.image_height as f64 / i.height as f64,
            );
            let mut v = json!({
                "file_path": i.image,
                "transform_matrix": opengl_camera_to_world(&i.pose),
                "fl_x": k.fx * sx, "fl_y": k.fy * sy,
                "cx": (k.cx + 0.5) * sx, "cy": (k.cy + 0.5) * sy,
                "w": i.image_width, "h": i.image_height,
            });
            if depth_maps {
                v["depth_file_path"] = json!(format!("depth/{}.png", f.name));
            }
            v
        })
        .collect();
    json!({
        "camera_model": "OPENCV",
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "depth_unit_scale_factor": 0.001,
        "ply_file_path": "points.ply",
        "frames": frames,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    #[test]
    fn opengl_axes_keep_the_centre_and_look_down_minus_z() {
        let pose = CamToWorld {
            rotation: *Rotation3::from_euler_angles(0.3, -0.7, 1.2).matrix(),
            translation: Vector3::new(1.0, 2.0, -3.0),
        };
        let gl = opengl_camera_to_world(&pose);
        let cv = pose.matrix();
        // Same centre; OpenCV's viewing direction (+z) is OpenGL's -z; OpenCV's down (+y) is
        // OpenGL's -y; x is shared.
        for r in 0..3 {
            assert_eq!(gl[r][3], cv[r][3]);
            assert_eq!(gl[r][0], cv[r][0]);
            assert_eq!(gl[r][1], -cv[r][1]);
            assert_eq!(gl[r][2], -cv[r][2]);
        }
        // Still a proper rotation (det +1): two columns flipped.
        let m = nalgebra::Matrix3::from_fn(|i, j| gl[i][j]);
        assert!((m.determinant() - 1.0).abs() < 1e-12);
    }
}
