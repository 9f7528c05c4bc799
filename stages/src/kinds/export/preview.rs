//! `preview.png`: the fused cloud rendered from a few of the cameras, each pulled back along
//! its viewing axis so the tile shows the reconstruction around what that camera saw, not just
//! the input image again. A z-buffered 2x2-pixel point splat: enough to judge at a glance
//! whether poses and depth agree (doubled walls, scattered floaters show at once).

use super::frames::Placed;
use crate::io::image::{encode_png, PngError, PngPixels};

const BACKGROUND: [u8; 3] = [28, 28, 32];
const GAP: u32 = 4;

/// What to render.
pub struct PreviewSpec {
    /// Number of tiles (cameras evenly spread over the sequence), at least 1.
    pub tiles: usize,
    /// Tile width in pixels; the height follows the frames' aspect.
    pub tile_width: u32,
}

/// Why no preview was rendered.
#[derive(Debug, thiserror::Error)]
pub enum PreviewError {
    #[error("no frames to render")]
    NoFrames,
    #[error("{0}")]
    Png(#[from] PngError),
}

/// Renders `points` (world frame, with colours) from up to `spec.tiles` of `frames` (their
/// fitted intrinsics, at the maps' resolution). The tiles sit side by side.
pub fn render(
    points: &[[f64; 3]],
    colors: &[[u8; 3]],
    frames: &[Placed],
    spec: &PreviewSpec,
) -> Result<Vec<u8>, PreviewError> {
    if frames.is_empty() {
        return Err(PreviewError::NoFrames);
    }
    let tiles = spec.tiles.clamp(1, frames.len());
    let f0 = &frames[0].info;
    let tw = spec.tile_width.max(16);
    let th = ((tw as f64) * f0.height as f64 / f0.width as f64)
        .round()
        .max(8.0) as u32;
    let width = tiles as u32 * tw + (tiles as u32 - 1) * GAP;
    let mut img = vec![0u8; (width * th * 3) as usize];
    for px in img.chunks_exact_mut(3) {
        px.copy_from_slice(&[12, 12, 14]);
    }
    for t in 0..tiles {
        let k = if tiles == 1 {
            0
        } else {
            t * (frames.len() - 1) / (tiles - 1)
        };
        let tile = render_tile(points, colors, &frames[k], tw, th);
        let x0 = t as u32 * (tw + GAP);
        for r in 0..th {
            let src = &tile[(r * tw * 3) as usize..((r + 1) * tw * 3) as usize];
            let o = ((r * width + x0) * 3) as usize;
            img[o..o + src.len()].copy_from_slice(src);
        }
    }
    Ok(encode_png(width, th, PngPixels::Rgb8(&img))?)
}

fn render_tile(
    points: &[[f64; 3]],
    colors: &[[u8; 3]],
    placed: &Placed,
    tw: u32,
    th: u32,
) -> Vec<u8> {
    let (f, k) = (&placed.info, &placed.k);
    // Pull back by half the frame's median depth and zoom out a little.
    let back = placed.median_depth.map_or(1.0, |z| 0.5 * z);
    let (sx, sy) = (tw as f64 / f.width as f64, th as f64 / f.height as f64);
    let (fx, fy) = (0.8 * k.fx * sx, 0.8 * k.fy * sy);
    let (cx, cy) = ((k.cx + 0.5) * sx - 0.5, (k.cy + 0.5) * sy - 0.5);
    let ott3r_geom::WorldToCam {
        rotation: rt,
        translation: t,
    } = f.pose.inverse();
    let (w, h) = (tw as usize, th as usize);
    let mut zbuf = vec![f64::INFINITY; w * h];
    let mut out = vec![0u8; w * h * 3];
    for px in out.chunks_exact_mut(3) {
        px.copy_from_slice(&BACKGROUND);
    }
    for (p, c) in points.iter().zip(colors) {
        let q = rt * nalgebra::Vector3::new(p[0], p[1], p[2]) + t;
        let zc = q.z + back;
        if zc <= 1e-6 {
            continue;
        }
        let u = (fx * q.x / zc + cx).round();
        let v = (fy * q.y / zc + cy).round();
        if u < 0.0 || v < 0.0 || u >= (w - 1) as f64 || v >= (h - 1) as f64 {
            continue;
        }
        let (u, v) = (u as usize, v as usize);
        for (du, dv) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let i = (v + dv) * w + u + du;
            if zc < zbuf[i] {
                zbuf[i] = zc;
                out[3 * i..3 * i + 3].copy_from_slice(c);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_frames_is_refused_by_name() {
        let spec = PreviewSpec {
            tiles: 1,
            tile_width: 16,
        };
        let e = render(&[], &[], &[], &spec).unwrap_err();
        assert!(matches!(e, PreviewError::NoFrames));
        assert_eq!(e.to_string(), "no frames to render");
    }
}
