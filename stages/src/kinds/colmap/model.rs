//! A COLMAP text model read back: the registered images of `images.txt` with their
//! world-to-camera poses.

use nalgebra::Vector3;
use ott3r_geom::WorldToCam;

use crate::io::colmap::quaternion_to_rotation;

/// One image of a COLMAP text model: its name and world-to-camera pose.
#[derive(Debug, Clone, PartialEq)]
pub struct RegisteredImage {
    pub name: String,
    pub world_to_cam: WorldToCam,
}

/// Why an `images.txt` does not read: the line (trimmed) that does not.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ImagesTxtError {
    #[error("images.txt: `{0}`: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")]
    Fields(String),
    #[error("images.txt: `{token}` is not a number in `{line}`")]
    NotANumber { token: String, line: String },
}

/// The images of a COLMAP `images.txt` (two lines per image; comments skipped).
pub fn read_images_txt(text: &str) -> Result<Vec<RegisteredImage>, ImagesTxtError> {
    let lines: Vec<&str> = text.lines().filter(|l| !l.starts_with('#')).collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < lines.len() {
        let l = lines[i].trim();
        if l.is_empty() {
            i += 1;
            continue;
        }
        let f: Vec<&str> = l.split_whitespace().collect();
        if f.len() < 10 {
            return Err(ImagesTxtError::Fields(l.to_string()));
        }
        let num = |k: usize| {
            f[k].parse::<f64>().map_err(|_| ImagesTxtError::NotANumber {
                token: f[k].to_string(),
                line: l.to_string(),
            })
        };
        let q = [num(1)?, num(2)?, num(3)?, num(4)?];
        let t = [num(5)?, num(6)?, num(7)?];
        out.push(RegisteredImage {
            name: f[9..].join(" "),
            world_to_cam: WorldToCam {
                rotation: quaternion_to_rotation(q),
                translation: Vector3::from(t),
            },
        });
        i += 2; // the POINTS2D line (possibly empty) follows
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::colmap::{images_txt, ColmapImage};
    use nalgebra::Rotation3;

    #[test]
    fn images_txt_reads_back_what_the_exporter_writes() {
        let r = *Rotation3::from_euler_angles(0.3, -1.1, 2.0).matrix();
        let t = Vector3::new(1.0, -2.0, 0.25);
        let text = images_txt(&[
            ColmapImage {
                name: "000_a b.png".into(),
                world_to_cam: WorldToCam {
                    rotation: r,
                    translation: t,
                },
                points2d: vec![(1.0, 2.0, 1)],
            },
            ColmapImage {
                name: "001_c.png".into(),
                world_to_cam: WorldToCam::identity(),
                points2d: vec![],
            },
        ]);
        let got = read_images_txt(&text).unwrap();
        assert_eq!(
            got.iter().map(|g| g.name.as_str()).collect::<Vec<_>>(),
            ["000_a b.png", "001_c.png"]
        );
        let m = got[0].world_to_cam;
        for i in 0..3 {
            for j in 0..3 {
                assert!((m.rotation[(i, j)] - r[(i, j)]).abs() < 1e-12);
            }
            assert!((m.translation[i] - t[i]).abs() < 1e-12);
        }
        assert!(read_images_txt("1 x 0 0 0 0 0 0 1 a.png\n\n")
            .unwrap_err()
            .to_string()
            .contains("`x` is not a number"));
    }
}
