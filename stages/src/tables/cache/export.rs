//! `ott3r cache export`: one cached sample as a NumPy `.npz` or a world-frame `.ply`.

use ott3r_geom::Intrinsics;

use super::reader::CachedSample;
use crate::io::image::decode_rgb;
use crate::io::npz::{write_npz, NpyArray, NpzWriteError};
use crate::io::ply::{write_ply, PlyError};
use crate::io::ReadError;

/// Why a sample was not exported.
#[derive(Debug, thiserror::Error)]
pub enum SampleExportError {
    /// The views of an `.npz` must share one size.
    #[error("sample `{sample}`: view {view} is {width}x{height}, view 0 is {width0}x{height0}")]
    ViewSize {
        sample: String,
        view: u32,
        width: usize,
        height: usize,
        width0: usize,
        height0: usize,
    },
    #[error("{0}")]
    Npz(#[from] NpzWriteError),
    #[error("{0}")]
    Ply(#[from] PlyError),
}

/// The `.npz` of a sample: `local_points` [N,H,W,3] f32 (NaN where invalid), `conf` [N,H,W]
/// f32 (after sigmoid), `mask` [N,H,W] bool, `camera_poses` [N,4,4] f64 camera-to-world
/// (OpenCV axes), `intrinsics` [N,3,3] f64 (fitted pinhole; NaN when degenerate). Views of a
/// sample share one size.
pub fn sample_npz(s: &CachedSample) -> Result<Vec<u8>, SampleExportError> {
    let n = s.views.len();
    let (w, h) = s
        .views
        .first()
        .map(|v| (v.maps.width, v.maps.height))
        .unwrap_or((0, 0));
    if let Some(v) = s
        .views
        .iter()
        .find(|v| (v.maps.width, v.maps.height) != (w, h))
    {
        return Err(SampleExportError::ViewSize {
            sample: s.sample_id.clone(),
            view: v.meta.view,
            width: v.maps.width,
            height: v.maps.height,
            width0: w,
            height0: h,
        });
    }
    let mut pts = Vec::with_capacity(n * w * h * 3);
    let (mut conf, mut mask, mut poses, mut ks) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for v in &s.views {
        for (p, &m) in v.maps.local_points.iter().zip(&v.maps.mask) {
            pts.extend_from_slice(&if m { *p } else { [f32::NAN; 3] });
        }
        conf.extend_from_slice(&v.maps.conf);
        mask.extend_from_slice(&v.maps.mask);
        poses.extend_from_slice(&v.meta.pose.to_row());
        poses.extend_from_slice(&[0.0, 0.0, 0.0, 1.0]);
        let nan = f64::NAN;
        let k = v.meta.intrinsics.unwrap_or(Intrinsics {
            fx: nan,
            fy: nan,
            cx: nan,
            cy: nan,
        });
        ks.extend_from_slice(&[k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0]);
    }
    Ok(write_npz(
        &[
            NpyArray::f32("local_points", &[n, h, w, 3], &pts),
            NpyArray::f32("conf", &[n, h, w], &conf),
            NpyArray::bool("mask", &[n, h, w], &mask),
            NpyArray::f64("camera_poses", &[n, 4, 4], &poses),
            NpyArray::f64("intrinsics", &[n, 3, 3], &ks),
        ],
        true,
    )?)
}

/// The valid pixels of every view in the world frame, coloured from the source images when
/// they are readable PNG or JPEG files (sampled at the map's resolution), with `confidence` and `view`.
/// Returns the file and, when colours were skipped, why (the first image that did not decode).
pub fn sample_ply(s: &CachedSample) -> Result<(Vec<u8>, Option<ReadError>), SampleExportError> {
    let mut pts = Vec::new();
    let mut colors = Vec::new();
    let (mut conf, mut view) = (Vec::new(), Vec::new());
    let mut no_color: Option<ReadError> = None;
    for (k, v) in s.views.iter().enumerate() {
        let img = match decode_rgb(&v.meta.image) {
            Ok(i) => Some(i),
            Err(e) => {
                no_color.get_or_insert(e);
                None
            }
        };
        let (w, h) = (v.maps.width, v.maps.height);
        for (p, c) in s.world_points(k) {
            pts.push([p[0] as f32, p[1] as f32, p[2] as f32]);
            conf.push(c);
            view.push(k as f32);
        }
        // Colours follow the same pixel order as `world_points` (valid pixels, row-major).
        for (idx, _) in v.maps.mask.iter().enumerate().filter(|(_, &m)| m) {
            let rgb = match &img {
                Some(im) => im.nearest(idx % w, idx / w, w, h),
                None => [200, 200, 200],
            };
            colors.push(rgb);
        }
    }
    let colors_opt = if no_color.is_some() {
        None
    } else {
        Some(&colors[..])
    };
    let b = write_ply(&pts, colors_opt, &[("confidence", &conf), ("view", &view)])?;
    Ok((b, no_color))
}
