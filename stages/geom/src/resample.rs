//! Ground truth at a training resolution: a metric depth map and its intrinsics carried onto
//! the pixel grid of the image stretched to `W x H` (pi3's preprocessing: no crop, no pad), so
//! a ground-truth cache and a pi3 cache of the same samples line up pixel for pixel.
//!
//! Pixel convention: centres at integer coordinates (the manifest's). A stretch by
//! `sx = W / w0` maps a source coordinate `u` to `(u + 0.5) sx - 0.5`, hence
//! `fx' = fx sx`, `cx' = (cx + 0.5) sx - 0.5` (and the same in y).
//!
//! Depth rule (validity- and edge-aware): each target pixel centre falls between four source
//! pixels. When all four have depth and their spread `(max z - min z) / min z` is at most
//! [`BLEND_RTOL`], the target takes the bilinear interpolation of **inverse** depth there;
//! otherwise it takes the nearest source pixel as it is (with or without depth). Why:
//! - nearest alone would keep a slanted surface's depth off the target ray by up to half a
//!   source pixel; inverse depth is affine in the pixel coordinates on any plane, and bilinear
//!   interpolation reproduces affine functions exactly, so a plane survives the resize exactly;
//! - across a depth edge or next to a hole no value is ever mixed: every target depth is either
//!   an interpolation of one smooth surface or a measured source value (no flying pixels
//!   between foreground and background, which bilinear depth or a Lanczos filter would make).

use crate::Intrinsics;

/// Largest relative depth spread of four neighbours that are still one surface and may be
/// interpolated: the same 3% as the reference's depth-edge test (`filter`'s `rtol`).
pub const BLEND_RTOL: f32 = 0.03;

/// A depth map resampled to another size, with its intrinsics.
#[derive(Debug, Clone, PartialEq)]
pub struct ResampledDepth {
    pub width: u32,
    pub height: u32,
    pub intrinsics: Intrinsics,
    /// Metres, row-major; 0 = no depth.
    pub metres: Vec<f32>,
}

/// Intrinsics of an image of `from` pixels stretched to `to` (see the module doc).
pub fn scale_intrinsics(k: &Intrinsics, from: (u32, u32), to: (u32, u32)) -> Intrinsics {
    let sx = f64::from(to.0) / f64::from(from.0);
    let sy = f64::from(to.1) / f64::from(from.1);
    Intrinsics {
        fx: k.fx * sx,
        fy: k.fy * sy,
        cx: (k.cx + 0.5) * sx - 0.5,
        cy: (k.cy + 0.5) * sy - 0.5,
    }
}

fn valid(z: f32) -> bool {
    z > 0.0 && z.is_finite()
}

/// `metres` (`from.0 x from.1`, row-major, 0 = none) resampled to `to` by the module's rule.
///
/// # Panics
/// If `metres` does not hold `from.0 * from.1` values or a size is zero.
pub fn resample_depth(
    metres: &[f32],
    from: (u32, u32),
    k: &Intrinsics,
    to: (u32, u32),
) -> ResampledDepth {
    let (w0, h0) = (from.0 as usize, from.1 as usize);
    let (w, h) = (to.0 as usize, to.1 as usize);
    assert!(
        w0 > 0 && h0 > 0 && w > 0 && h > 0,
        "resample_depth: empty size {from:?} -> {to:?}"
    );
    assert_eq!(
        metres.len(),
        w0 * h0,
        "resample_depth: {} values for {w0}x{h0}",
        metres.len()
    );
    let src = |x: usize, y: usize| metres[y * w0 + x];
    // Source coordinate of a target pixel centre, clamped to the source's pixel centres.
    let coord = |t: usize, n_to: usize, n_from: usize| {
        ((t as f64 + 0.5) * n_from as f64 / n_to as f64 - 0.5).clamp(0.0, (n_from - 1) as f64)
    };
    let mut out = Vec::with_capacity(w * h);
    for v in 0..h {
        let ys = coord(v, h, h0);
        let y0 = ys.floor() as usize;
        let y1 = (y0 + 1).min(h0 - 1);
        let fy = ys - y0 as f64;
        for u in 0..w {
            let xs = coord(u, w, w0);
            let x0 = xs.floor() as usize;
            let x1 = (x0 + 1).min(w0 - 1);
            let fx = xs - x0 as f64;
            let q = [src(x0, y0), src(x1, y0), src(x0, y1), src(x1, y1)];
            let smooth = q.iter().all(|&z| valid(z)) && {
                let lo = q.iter().copied().fold(f32::INFINITY, f32::min);
                let hi = q.iter().copied().fold(0.0f32, f32::max);
                (hi - lo) <= BLEND_RTOL * lo
            };
            let z = if smooth {
                let inv = |z: f32| 1.0 / f64::from(z);
                let top = inv(q[0]) * (1.0 - fx) + inv(q[1]) * fx;
                let bottom = inv(q[2]) * (1.0 - fx) + inv(q[3]) * fx;
                (1.0 / (top * (1.0 - fy) + bottom * fy)) as f32
            } else {
                let z = src(xs.round() as usize, ys.round() as usize);
                if valid(z) {
                    z
                } else {
                    0.0
                }
            };
            out.push(z);
        }
    }
    ResampledDepth {
        width: to.0,
        height: to.1,
        intrinsics: scale_intrinsics(k, from, to),
        metres: out,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Depth of the plane `n . X = d` along the ray of pixel (u, v) under `k`.
    fn plane_depth(k: &Intrinsics, n: [f64; 3], d: f64, u: f64, v: f64) -> f64 {
        let ray = [(u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0];
        d / (n[0] * ray[0] + n[1] * ray[1] + n[2] * ray[2])
    }

    fn plane_map(k: &Intrinsics, n: [f64; 3], d: f64, w: u32, h: u32) -> Vec<f32> {
        (0..h)
            .flat_map(|v| (0..w).map(move |u| plane_depth(k, n, d, u as f64, v as f64) as f32))
            .collect()
    }

    #[test]
    fn intrinsics_follow_the_stretch_of_pixel_centres() {
        let k = Intrinsics {
            fx: 585.0,
            fy: 585.0,
            cx: 320.0,
            cy: 240.0,
        };
        let s = scale_intrinsics(&k, (640, 480), (224, 168));
        assert!(
            (s.fx - 204.75).abs() < 1e-12 && (s.fy - 204.75).abs() < 1e-12,
            "{s:?}"
        );
        // The image centre (319.5, 239.5) stays the centre (111.5, 83.5).
        assert!(
            (s.cx - (320.5 * 0.35 - 0.5)).abs() < 1e-12
                && (s.cy - (240.5 * 0.35 - 0.5)).abs() < 1e-12,
            "{s:?}"
        );
        let c = scale_intrinsics(
            &Intrinsics {
                fx: 1.0,
                fy: 1.0,
                cx: 319.5,
                cy: 239.5,
            },
            (640, 480),
            (224, 168),
        );
        assert!(
            (c.cx - 111.5).abs() < 1e-12 && (c.cy - 83.5).abs() < 1e-12,
            "{c:?}"
        );
    }

    #[test]
    fn a_slanted_plane_survives_the_resize_exactly() {
        let k = Intrinsics {
            fx: 58.5,
            fy: 60.0,
            cx: 32.0,
            cy: 24.0,
        };
        let n = [0.3, -0.5, 1.0];
        let (d, from) = (2.0, (64u32, 48u32));
        let map = plane_map(&k, n, d, from.0, from.1);
        // Down (not an integer factor, another aspect) and up.
        for to in [(28u32, 14u32), (42, 42), (98, 70)] {
            let r = resample_depth(&map, from, &k, to);
            assert_eq!(r.intrinsics, scale_intrinsics(&k, from, to));
            for v in 0..to.1 as usize {
                for u in 0..to.0 as usize {
                    // Target pixels whose centre lies outside the source's centres are clamped
                    // onto the border: only the interior is an exact statement.
                    let xs = (u as f64 + 0.5) * from.0 as f64 / to.0 as f64 - 0.5;
                    let ys = (v as f64 + 0.5) * from.1 as f64 / to.1 as f64 - 0.5;
                    if xs < 0.0 || ys < 0.0 || xs > (from.0 - 1) as f64 || ys > (from.1 - 1) as f64
                    {
                        continue;
                    }
                    let want = plane_depth(&r.intrinsics, n, d, u as f64, v as f64);
                    let got = f64::from(r.metres[v * to.0 as usize + u]);
                    assert!(
                        (got - want).abs() <= 2e-6 * want,
                        "{to:?} ({u}, {v}): {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn depth_edges_and_holes_are_never_blended() {
        let k = Intrinsics {
            fx: 50.0,
            fy: 50.0,
            cx: 20.0,
            cy: 15.0,
        };
        let (w, h) = (40u32, 30u32);
        // Foreground 1 m left of a slanted boundary, background 3 m right, a hole in the middle.
        let mut map: Vec<f32> = (0..h)
            .flat_map(|v| (0..w).map(move |u| if u * 3 < 40 + v { 1.0 } else { 3.0 }))
            .collect();
        for v in 12..18 {
            for u in 5..11 {
                map[(v * w + u) as usize] = 0.0;
            }
        }
        for to in [(14u32, 14u32), (28, 28), (56, 42)] {
            let r = resample_depth(&map, (w, h), &k, to);
            assert!(
                r.metres.iter().all(|&z| z == 0.0 || z == 1.0 || z == 3.0),
                "{to:?}: a blended value"
            );
            assert!(
                r.metres.contains(&0.0) && r.metres.contains(&1.0) && r.metres.contains(&3.0),
                "{to:?}"
            );
        }
        // Bilinear depth would have made values between 1 and 3 along the edge: the rule did not.
        let blended: Vec<f32> = {
            let r = resample_depth(
                &map.iter()
                    .map(|&z| if z == 0.0 { 1.0 } else { z })
                    .collect::<Vec<_>>(),
                (w, h),
                &k,
                (28, 28),
            );
            r.metres
        };
        assert!(blended.iter().all(|&z| z == 1.0 || z == 3.0));
    }
}
