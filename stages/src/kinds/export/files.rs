//! One frame's files and names: its depth (PNG mm + `.npy`) and confidence maps, the pinhole
//! fitted to its local points, per-image file names, and image paths relative to their common
//! folder (COLMAP's NAME).

use std::collections::HashMap;
use std::path::Path;

use super::frames::Frame;
use crate::io::image::{encode_png, PngError, PngPixels};
use crate::io::names::scene_folder;
use crate::io::npz::NpyArray;
use crate::tables::manifest::Intrinsics;

/// Depth (PNG mm + `.npy`) and confidence PNG of one frame, at the maps' resolution.
pub(super) fn depth_files(
    f: &Frame,
    depth_stem: &str,
    conf_path: &str,
) -> Result<Vec<(String, bytes::Bytes)>, PngError> {
    let (w, h) = (f.info.width, f.info.height);
    let z: Vec<f32> = f
        .local_points
        .iter()
        .zip(&f.mask)
        .map(|(p, &m)| if m { p[2] } else { 0.0 })
        .collect();
    let mm: Vec<u16> = z.iter().map(|&d| depth_to_mm(d)).collect();
    let conf: Vec<u8> = f
        .conf
        .iter()
        .map(|&c| (c.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    let npy = NpyArray::f32("depth", &[h as usize, w as usize], &z).to_npy();
    Ok(vec![
        (
            format!("{depth_stem}.png"),
            encode_png(w, h, PngPixels::Gray16(&mm))?.into(),
        ),
        (format!("{depth_stem}.npy"), npy.into()),
        (
            conf_path.to_string(),
            encode_png(w, h, PngPixels::Gray8(&conf))?.into(),
        ),
    ])
}

/// Depth in the model's unit -> 16-bit millimetres (x 1000, rounded); 0 where there is no
/// depth or it does not fit (beyond 65.535 units), as TUM, ScanNet and most tools read it.
pub fn depth_to_mm(d: f32) -> u16 {
    let mm = (f64::from(d) * 1000.0).round();
    if d > 0.0 && (1.0..=65535.0).contains(&mm) {
        mm as u16
    } else {
        0
    }
}

/// Pinhole intrinsics fitted to a frame's kept pixels, at the maps' resolution (pixel centres
/// at integer coordinates): least squares of `u` on `x / z` (and `v` on `y / z`), i.e.
/// `fx = cov(x/z, u) / var(x/z)`, `cx = mean u - fx mean(x/z)`. None with too few pixels.
/// `masked: false` fits every pixel with positive depth (for views the filter emptied).
pub fn fit_pinhole(f: &Frame, masked: bool) -> Option<Intrinsics> {
    let w = f.info.width as usize;
    let (mut n, mut sx, mut su, mut sxx, mut sxu) = (0.0f64, 0.0, 0.0, 0.0, 0.0);
    let (mut sy, mut sv, mut syy, mut syv) = (0.0f64, 0.0, 0.0, 0.0);
    for (i, p) in f.local_points.iter().enumerate() {
        if (masked && !f.mask[i]) || p[2] <= 0.0 {
            continue;
        }
        let (x, y) = (
            f64::from(p[0]) / f64::from(p[2]),
            f64::from(p[1]) / f64::from(p[2]),
        );
        let (u, v) = ((i % w) as f64, (i / w) as f64);
        n += 1.0;
        sx += x;
        su += u;
        sxx += x * x;
        sxu += x * u;
        sy += y;
        sv += v;
        syy += y * y;
        syv += y * v;
    }
    let (vx, vy) = (sxx - sx * sx / n, syy - sy * sy / n);
    if n < 2.0 || vx <= 1e-12 * n || vy <= 1e-12 * n {
        return None;
    }
    let fx = (sxu - sx * su / n) / vx;
    let fy = (syv - sy * sv / n) / vy;
    Some(Intrinsics {
        fx,
        fy,
        cx: (su - fx * sx) / n,
        cy: (sv - fy * sy) / n,
    })
}

/// Per-image file names: the image's file stem, or `<frame>_<stem>` for all when stems repeat
/// within the scene. `images` are the scene's distinct images with their frame index.
pub(super) fn file_names(images: &[(String, u32)]) -> HashMap<String, String> {
    let stem = |image: &str| -> String {
        let s = Path::new(image)
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("frame");
        scene_folder("", s)
    };
    let stems: Vec<String> = images.iter().map(|(im, _)| stem(im)).collect();
    let unique = stems.iter().collect::<std::collections::HashSet<_>>().len() == stems.len();
    images
        .iter()
        .zip(stems)
        .map(|((im, frame), s)| {
            (
                im.clone(),
                if unique { s } else { format!("{frame:06}_{s}") },
            )
        })
        .collect()
}

/// The deepest folder holding every image (`/` separated; empty when none is shared).
pub(super) fn common_parent<'a>(paths: impl Iterator<Item = &'a str>) -> String {
    let mut common: Option<Vec<&str>> = None;
    for p in paths {
        let dir: Vec<&str> = p
            .rsplit_once('/')
            .map(|(d, _)| d.split('/').collect())
            .unwrap_or_default();
        common = Some(match common {
            None => dir,
            Some(c) => c
                .iter()
                .zip(&dir)
                .take_while(|(a, b)| a == b)
                .map(|(a, _)| *a)
                .collect(),
        });
    }
    common.unwrap_or_default().join("/")
}

/// An image path relative to `parent` (COLMAP's NAME, relative to the image folder).
pub(super) fn relative_name(image: &str, parent: &str) -> String {
    if parent.is_empty() {
        return image.trim_start_matches('/').to_string();
    }
    image
        .strip_prefix(parent)
        .map(|s| s.trim_start_matches('/').to_string())
        .unwrap_or_else(|| image.to_string())
}

#[cfg(test)]
mod tests {
    use super::super::frames::FrameInfo;
    use super::*;
    use ott3r_geom::CamToWorld;

    #[test]
    fn depth_in_millimetres_rounds_and_zeroes_what_does_not_fit() {
        assert_eq!(depth_to_mm(1.2345), 1235);
        assert_eq!(depth_to_mm(0.0), 0);
        assert_eq!(depth_to_mm(-1.0), 0);
        assert_eq!(depth_to_mm(65.535), 65535);
        assert_eq!(depth_to_mm(70.0), 0);
        assert_eq!(depth_to_mm(0.0004), 0);
    }

    #[test]
    fn folders_and_names_are_safe_and_unique() {
        assert_eq!(
            scene_folder("7scenes", "chess/seq-01"),
            "7scenes/chess/seq-01"
        );
        assert_eq!(scene_folder("my data", "_x"), "my_data/s_x");
        assert_eq!(
            common_parent(["/a/b/c/1.png", "/a/b/d/2.png"].into_iter()),
            "/a/b"
        );
        assert_eq!(relative_name("/a/b/c/1.png", "/a/b"), "c/1.png");
        assert_eq!(relative_name("1.png", ""), "1.png");
    }

    #[test]
    fn pinhole_fit_recovers_the_intrinsics_of_an_exact_pinhole() {
        let (w, h) = (40u32, 30u32);
        let (fx, fy, cx, cy) = (35.0, 33.0, 19.0, 14.2);
        let mut pts = Vec::new();
        for r in 0..h {
            for u in 0..w {
                let z = 1.0 + 0.01 * (u + r) as f64;
                pts.push([
                    ((u as f64 - cx) / fx * z) as f32,
                    ((r as f64 - cy) / fy * z) as f32,
                    z as f32,
                ]);
            }
        }
        let f = Frame {
            info: FrameInfo {
                image: "a.png".into(),
                frame: 0,
                sample_id: "s".into(),
                view: 0,
                width: w,
                height: h,
                image_width: w,
                image_height: h,
                pose: CamToWorld {
                    rotation: nalgebra::Matrix3::identity(),
                    translation: nalgebra::Vector3::zeros(),
                },
                chain_scale: 1.0,
                chain_residual: None,
            },
            local_points: pts,
            conf: vec![1.0; (w * h) as usize],
            mask: vec![true; (w * h) as usize],
        };
        let k = fit_pinhole(&f, true).unwrap();
        for (a, b) in [(k.fx, fx), (k.fy, fy), (k.cx, cx), (k.cy, cy)] {
            assert!((a - b).abs() < 1e-3, "{k:?}");
        }
    }
}
