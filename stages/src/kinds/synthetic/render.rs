//! Ray-cast renderer with exact per-pixel ground truth (colour, depth, normal).
//!
//! One ray per pixel through the pixel centre (see [`super::scene`] for the conventions). The
//! camera-frame ray direction is `((u - cx) / fx, (v - cy) / fy, 1)`, i.e. scaled to unit
//! *z*, so the ray parameter of a hit is its camera-frame depth and
//! `ott3r_geom::Intrinsics::unproject(u, v, depth)` recovers the hit point up to f32 rounding. No
//! anti-aliasing, no gamma: albedos are treated as display values and shading multiplies them.

use super::scene::{Camera, Primitive, Scene, Shape};
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

/// One rendered view.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// Row-major `height * width * 3` bytes.
    pub rgb: Vec<u8>,
    /// Row-major `height * width` camera-frame z in metres (not ray length); 0.0 where no
    /// surface was hit.
    pub depth: Vec<f32>,
    /// Row-major world-frame unit normals, oriented towards the camera; `[0, 0, 0]` where no
    /// surface was hit.
    pub normal: Vec<[f32; 3]>,
}

impl Frame {
    /// Fraction of pixels with a valid (non-zero) depth.
    pub fn valid_fraction(&self) -> f64 {
        let valid = self.depth.iter().filter(|&&d| d > 0.0).count();
        valid as f64 / self.depth.len().max(1) as f64
    }
}

/// Hits nearer than this ray parameter (camera depth, metres) are ignored, so a ray never
/// hits the surface it starts on.
const EPS: f64 = 1e-6;

/// A primitive specialised to one camera centre: everything that depends only on the ray
/// origin is computed once per frame, leaving per-ray work to the direction-dependent part.
#[derive(Debug, Clone, Copy)]
enum Prepared {
    /// `local = R_y(yaw)^T (p - center)`; `origin` is the camera centre in that frame.
    Box {
        cos: f64,
        sin: f64,
        half: [f64; 3],
        origin: [f64; 3],
    },
    /// `oc = origin - center`, `c = |oc|^2 - r^2`.
    Sphere { oc: [f64; 3], c: f64 },
    /// Origin relative to the axis; `y_min`/`y_max` relative to the origin's y.
    Cylinder {
        ox: f64,
        oz: f64,
        c: f64,
        r2: f64,
        y_min: f64,
        y_max: f64,
    },
    /// `gap = at - origin[axis]`; bounds relative to the origin in the two other axes.
    Rect {
        axis: usize,
        a1: usize,
        a2: usize,
        gap: f64,
        lo1: f64,
        hi1: f64,
        lo2: f64,
        hi2: f64,
    },
}

impl Prepared {
    fn new(shape: &Shape, o: &Point3<f64>) -> Prepared {
        match *shape {
            Shape::Box { center, half, yaw } => {
                let (sin, cos) = yaw.sin_cos();
                let d = o - center;
                Prepared::Box {
                    cos,
                    sin,
                    half: [half.x, half.y, half.z],
                    origin: [cos * d.x - sin * d.z, d.y, sin * d.x + cos * d.z],
                }
            }
            Shape::Sphere { center, radius } => {
                let oc = o - center;
                Prepared::Sphere {
                    oc: [oc.x, oc.y, oc.z],
                    c: oc.norm_squared() - radius * radius,
                }
            }
            Shape::Cylinder {
                x,
                z,
                radius,
                y_min,
                y_max,
            } => {
                let (ox, oz) = (o.x - x, o.z - z);
                Prepared::Cylinder {
                    ox,
                    oz,
                    c: ox * ox + oz * oz - radius * radius,
                    r2: radius * radius,
                    y_min: y_min - o.y,
                    y_max: y_max - o.y,
                }
            }
            Shape::Rect { axis, at, lo, hi } => {
                let (a1, a2) = ((axis + 1) % 3, (axis + 2) % 3);
                Prepared::Rect {
                    axis,
                    a1,
                    a2,
                    gap: at - o[axis],
                    lo1: lo[a1] - o[a1],
                    hi1: hi[a1] - o[a1],
                    lo2: lo[a2] - o[a2],
                    hi2: hi[a2] - o[a2],
                }
            }
        }
    }

    /// The nearest hit `t` in `(EPS, best)` along `origin + t d`, if any.
    #[inline]
    fn hit(&self, d: &[f64; 3], dd: f64, best: f64) -> Option<f64> {
        match *self {
            Prepared::Box {
                cos,
                sin,
                half,
                origin,
            } => {
                let dl = [cos * d[0] - sin * d[2], d[1], sin * d[0] + cos * d[2]];
                let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
                for i in 0..3 {
                    let inv = 1.0 / dl[i];
                    let a = (-half[i] - origin[i]) * inv;
                    let b = (half[i] - origin[i]) * inv;
                    let (near, far) = if a < b { (a, b) } else { (b, a) };
                    t0 = t0.max(near);
                    t1 = t1.min(far);
                }
                if t0 > t1 || t1 <= EPS {
                    return None;
                }
                let t = if t0 > EPS { t0 } else { t1 };
                (t < best).then_some(t)
            }
            Prepared::Sphere { oc, c } => {
                let b = oc[0] * d[0] + oc[1] * d[1] + oc[2] * d[2];
                if c > 0.0 && b > 0.0 {
                    return None;
                }
                let disc = b * b - dd * c;
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                let mut t = (-b - sq) / dd;
                if t <= EPS {
                    t = (-b + sq) / dd;
                }
                (t > EPS && t < best).then_some(t)
            }
            Prepared::Cylinder {
                ox,
                oz,
                c,
                r2,
                y_min,
                y_max,
            } => {
                let a = d[0] * d[0] + d[2] * d[2];
                let b = ox * d[0] + oz * d[2];
                let disc = b * b - a * c;
                // Outside the infinite cylinder and missing it in plan view: misses caps too.
                if c > 0.0 && (disc < 0.0 || b > 0.0) {
                    return None;
                }
                let mut t = best;
                if a > 0.0 && disc >= 0.0 {
                    let sq = disc.sqrt();
                    for root in [(-b - sq) / a, (-b + sq) / a] {
                        if root > EPS && root < t {
                            let y = root * d[1];
                            if y >= y_min && y <= y_max {
                                t = root;
                                break;
                            }
                        }
                    }
                }
                if d[1] != 0.0 {
                    for cap in [y_min, y_max] {
                        let tc = cap / d[1];
                        if tc > EPS && tc < t {
                            let (x, z) = (ox + tc * d[0], oz + tc * d[2]);
                            if x * x + z * z <= r2 {
                                t = tc;
                            }
                        }
                    }
                }
                (t < best).then_some(t)
            }
            Prepared::Rect {
                axis,
                a1,
                a2,
                gap,
                lo1,
                hi1,
                lo2,
                hi2,
            } => {
                let t = gap / d[axis];
                if !(t > EPS && t < best) {
                    return None;
                }
                let (p1, p2) = (t * d[a1], t * d[a2]);
                (p1 >= lo1 && p1 <= hi1 && p2 >= lo2 && p2 <= hi2).then_some(t)
            }
        }
    }
}

/// The outward (or, for rectangles, `+axis`) unit normal of `shape` at surface point `p`.
fn normal_at(shape: &Shape, p: &Point3<f64>) -> Vector3<f64> {
    match *shape {
        Shape::Box { center, half, yaw } => {
            let (s, c) = yaw.sin_cos();
            let d = p - center;
            let l = [c * d.x - s * d.z, d.y, s * d.x + c * d.z];
            // `p` lies on the face whose slab boundary it is closest to.
            let (mut axis, mut best) = (0, f64::INFINITY);
            for i in 0..3 {
                let gap = (half[i] - l[i].abs()).abs();
                if gap < best {
                    best = gap;
                    axis = i;
                }
            }
            let mut n = [0.0; 3];
            n[axis] = l[axis].signum();
            Vector3::new(c * n[0] + s * n[2], n[1], -s * n[0] + c * n[2])
        }
        Shape::Sphere { center, .. } => (p - center).normalize(),
        Shape::Cylinder {
            x,
            z,
            radius,
            y_min,
            y_max,
        } => {
            let (dx, dz) = (p.x - x, p.z - z);
            let radial = (radius - dx.hypot(dz)).abs();
            let top = (p.y - y_min).abs();
            let bottom = (p.y - y_max).abs();
            if radial <= top.min(bottom) {
                Vector3::new(dx, 0.0, dz).normalize()
            } else if top < bottom {
                -Vector3::y()
            } else {
                Vector3::y()
            }
        }
        Shape::Rect { axis, .. } => {
            let mut n = Vector3::zeros();
            n[axis] = 1.0;
            n
        }
    }
}

/// Culling sphere in camera coordinates.
struct Bound {
    center: Vector3<f64>,
    radius: f64,
}

/// Renders `camera`'s view of `scene`: one ray per pixel centre, nearest hit among all
/// primitives, Lambertian shading, rows in parallel.
pub fn render(scene: &Scene, camera: &Camera) -> Frame {
    let k = camera.intrinsics;
    let (w, h) = (camera.width as usize, camera.height as usize);
    let origin = camera.position();
    let rot = camera.cam_to_world.rotation.to_rotation_matrix();
    let m = rot.matrix();
    let (c0, c1, c2) = (
        m.column(0).into_owned(),
        m.column(1).into_owned(),
        m.column(2).into_owned(),
    );

    let prepared: Vec<Prepared> = scene
        .primitives
        .iter()
        .map(|p| Prepared::new(&p.shape, &origin))
        .collect();
    let bounds = camera_bounds(scene, camera);
    let visible = in_frustum(camera, &bounds);

    let background = scene.background.map(to_u8);

    let mut frame = Frame {
        width: camera.width,
        height: camera.height,
        rgb: vec![0; w * h * 3],
        depth: vec![0.0; w * h],
        normal: vec![[0.0; 3]; w * h],
    };
    if w == 0 || h == 0 {
        return frame;
    }
    frame
        .rgb
        .par_chunks_mut(w * 3)
        .zip(frame.depth.par_chunks_mut(w))
        .zip(frame.normal.par_chunks_mut(w))
        .enumerate()
        .for_each(|(v, ((rgb, depth), normal))| {
            let y = (v as f64 - k.cy) / k.fy;
            // Every ray of a row lies in the plane through the centre spanned by the camera x
            // axis and (0, y, 1): only primitives whose bounds cross that plane can be hit.
            let n = Vector3::new(0.0, 1.0, -y).normalize();
            let row: Vec<(usize, Prepared)> = visible
                .iter()
                .filter(|&&i| n.dot(&bounds[i].center).abs() <= bounds[i].radius)
                .map(|&i| (i, prepared[i]))
                .collect();
            let row_dir = c1 * y + c2;
            for u in 0..w {
                let x = (u as f64 - k.cx) / k.fx;
                let dv = c0 * x + row_dir;
                let d = [dv.x, dv.y, dv.z];
                let dd = dv.norm_squared();
                let mut best = f64::INFINITY;
                let mut hit = usize::MAX;
                for (i, p) in &row {
                    if let Some(t) = p.hit(&d, dd, best) {
                        best = t;
                        hit = *i;
                    }
                }
                let px = &mut rgb[3 * u..3 * u + 3];
                if hit == usize::MAX {
                    px.copy_from_slice(&background);
                    continue;
                }
                let (colour, nrm) = shade(scene, hit, &(origin + dv * best), &dv);
                px.copy_from_slice(&colour);
                depth[u] = best as f32;
                normal[u] = [nrm.x as f32, nrm.y as f32, nrm.z as f32];
            }
        });
    frame
}

/// Each primitive's culling sphere in `camera`'s coordinates.
fn camera_bounds(scene: &Scene, camera: &Camera) -> Vec<Bound> {
    let to_cam = camera.cam_to_world.inverse();
    scene
        .primitives
        .iter()
        .map(|p| {
            let (c, r) = p.shape.bounding_sphere();
            Bound {
                center: (to_cam * c).coords,
                radius: r,
            }
        })
        .collect()
}

/// Frustum culling against the image's four side planes (through the camera centre).
fn in_frustum(camera: &Camera, bounds: &[Bound]) -> Vec<usize> {
    let k = &camera.intrinsics;
    let (w, h) = (camera.width as usize, camera.height as usize);
    let (xl, xr) = ((-0.5 - k.cx) / k.fx, (w as f64 - 0.5 - k.cx) / k.fx);
    let (yt, yb) = ((-0.5 - k.cy) / k.fy, (h as f64 - 0.5 - k.cy) / k.fy);
    let planes = [
        Vector3::new(-1.0, 0.0, xl).normalize(),
        Vector3::new(1.0, 0.0, -xr).normalize(),
        Vector3::new(0.0, -1.0, yt).normalize(),
        Vector3::new(0.0, 1.0, -yb).normalize(),
    ];
    (0..bounds.len())
        .filter(|&i| {
            let b = &bounds[i];
            b.center.z > -b.radius && planes.iter().all(|n| n.dot(&b.center) <= b.radius)
        })
        .collect()
}

/// Colour and camera-facing world normal of primitive `hit` at surface point `p` seen along
/// `dir`: `albedo(p) * (ambient + (1 - ambient) max(0, n · l))`, independent of the view.
fn shade(
    scene: &Scene,
    hit: usize,
    p: &Point3<f64>,
    dir: &Vector3<f64>,
) -> ([u8; 3], Vector3<f64>) {
    let Primitive { shape, material } = &scene.primitives[hit];
    let mut n = normal_at(shape, p);
    if n.dot(dir) > 0.0 {
        n = -n;
    }
    let light = &scene.light;
    let shade = (light.ambient + (1.0 - light.ambient) * n.dot(&light.direction).max(0.0)) as f32;
    let albedo = material.albedo(p);
    (albedo.map(|a| to_u8(a * shade)), n)
}

fn to_u8(x: f32) -> u8 {
    (x * 255.0 + 0.5).clamp(0.0, 255.0) as u8
}

/// 8-bit RGB PNG of `frame.rgb`, fast compression.
///
/// # Panics
/// If the frame has a zero dimension or buffers that do not match its size (never the case
/// for a frame from [`render`] with a non-empty image); encoding into memory cannot fail
/// otherwise.
pub fn encode_png_rgb(frame: &Frame) -> Vec<u8> {
    encode(
        frame.width,
        frame.height,
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        &frame.rgb,
    )
    .unwrap_or_else(|e| panic!("encoding a {}x{} RGB frame: {e}", frame.width, frame.height))
}

/// 16-bit grayscale PNG of the depth in millimetres: `round(1000 z)` saturated at 65535,
/// 0 where invalid. Same panics as [`encode_png_rgb`].
pub fn encode_png_depth_mm(frame: &Frame) -> Vec<u8> {
    let data: Vec<u8> = frame
        .depth
        .iter()
        .flat_map(|&z| {
            // `as` saturates and maps NaN to 0; a tiny positive depth still counts as valid.
            let mm = if z > 0.0 {
                ((z as f64 * 1000.0).round() as u16).max(1)
            } else {
                0
            };
            mm.to_be_bytes()
        })
        .collect();
    encode(
        frame.width,
        frame.height,
        png::ColorType::Grayscale,
        png::BitDepth::Sixteen,
        &data,
    )
    .unwrap_or_else(|e| {
        panic!(
            "encoding a {}x{} depth frame: {e}",
            frame.width, frame.height
        )
    })
}

fn encode(
    w: u32,
    h: u32,
    color: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) -> Result<Vec<u8>, png::EncodingError> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, w, h);
    enc.set_color(color);
    enc.set_depth(depth);
    enc.set_compression(png::Compression::Fast);
    let mut writer = enc.write_header()?;
    writer.write_image_data(data)?;
    writer.finish()?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinds::synthetic::scene::{generate, SceneKind};

    const W: u32 = 64;
    const H: u32 = 48;

    fn pixels(f: &Frame) -> impl Iterator<Item = (u32, u32, usize)> + '_ {
        (0..f.height)
            .flat_map(move |v| (0..f.width).map(move |u| (u, v, (v * f.width + u) as usize)))
    }

    #[test]
    fn depth_unprojects_onto_the_surface() {
        for kind in [SceneKind::Room, SceneKind::Object] {
            for seed in 0..4 {
                let scene = generate(kind, seed, 12, W, H);
                for cam in scene.cameras.iter().step_by(4) {
                    let f = render(&scene, cam);
                    let eye = cam.position();
                    for (u, v, i) in pixels(&f) {
                        let z = f.depth[i] as f64;
                        let n = Vector3::new(
                            f.normal[i][0] as f64,
                            f.normal[i][1] as f64,
                            f.normal[i][2] as f64,
                        );
                        if z == 0.0 {
                            assert_eq!(n, Vector3::zeros());
                            continue;
                        }
                        let p = cam.cam_to_world * cam.intrinsics.unproject(u as f64, v as f64, z);
                        let dist = scene.surface_distance(&p);
                        assert!(
                            dist <= 1e-5 * z,
                            "{kind:?} seed {seed} ({u},{v}): {dist} m off the surface"
                        );
                        assert!((n.norm() - 1.0).abs() < 1e-5);
                        assert!(n.dot(&(p - eye)) < 0.0, "normal faces away from the camera");
                    }
                }
            }
        }
    }

    /// Brute force over every primitive (no culling) gives the same nearest hit.
    #[test]
    fn culling_loses_no_surface() {
        for kind in [SceneKind::Room, SceneKind::Object] {
            for seed in 0..3 {
                let scene = generate(kind, seed, 8, W, H);
                for cam in scene.cameras.iter().step_by(3) {
                    let f = render(&scene, cam);
                    let o = cam.position();
                    let all: Vec<Prepared> = scene
                        .primitives
                        .iter()
                        .map(|p| Prepared::new(&p.shape, &o))
                        .collect();
                    for (u, v, i) in pixels(&f) {
                        let dv = cam.cam_to_world.rotation
                            * cam.intrinsics.unproject(u as f64, v as f64, 1.0).coords;
                        let d = [dv.x, dv.y, dv.z];
                        let t = all
                            .iter()
                            .filter_map(|p| p.hit(&d, dv.norm_squared(), f64::INFINITY))
                            .fold(f64::INFINITY, f64::min);
                        let expect = if t.is_finite() { t as f32 } else { 0.0 };
                        assert!(
                            (f.depth[i] - expect).abs() <= 1e-5 * expect,
                            "{kind:?} seed {seed} ({u},{v})"
                        );
                    }
                }
            }
        }
    }

    /// Warps frame `i` into frame `j` with the exact depth and poses; returns the fraction of
    /// `i`'s valid pixels visible in `j` and the fraction of those whose colours agree.
    fn reprojection(scene: &Scene, i: usize, j: usize) -> (f64, f64) {
        let (ci, cj) = (&scene.cameras[i], &scene.cameras[j]);
        let (fi, fj) = (render(scene, ci), render(scene, cj));
        let i_to_j = cj.cam_to_world.inverse() * ci.cam_to_world;
        let (mut valid, mut visible, mut agree) = (0usize, 0usize, 0usize);
        for (u, v, a) in pixels(&fi) {
            let z = fi.depth[a] as f64;
            if z == 0.0 {
                continue;
            }
            valid += 1;
            let q = i_to_j * ci.intrinsics.unproject(u as f64, v as f64, z);
            if q.z <= 0.0 {
                continue;
            }
            let (uj, vj) = cj.intrinsics.project(&q);
            let Some((uj, vj)) = cj.pixel(uj, vj) else {
                continue;
            };
            let b = (vj * fj.width + uj) as usize;
            let zj = fj.depth[b] as f64;
            if (zj - q.z).abs() > 0.01 * q.z {
                continue;
            }
            visible += 1;
            let mad: f64 = (0..3)
                .map(|c| (fi.rgb[3 * a + c] as f64 - fj.rgb[3 * b + c] as f64).abs())
                .sum::<f64>()
                / 3.0;
            if mad < 12.0 {
                agree += 1;
            }
        }
        (
            visible as f64 / valid.max(1) as f64,
            agree as f64 / visible.max(1) as f64,
        )
    }

    #[test]
    fn neighbouring_frames_reproject_consistently() {
        for kind in [SceneKind::Room, SceneKind::Object] {
            for seed in 0..4 {
                let scene = generate(kind, seed, 30, W, H);
                for (i, j) in [(0, 1), (10, 12), (20, 21)] {
                    let (visible, agree) = reprojection(&scene, i, j);
                    assert!(
                        visible >= 0.3,
                        "{kind:?} seed {seed} {i}->{j}: {visible:.3} visible"
                    );
                    assert!(
                        agree >= 0.9,
                        "{kind:?} seed {seed} {i}->{j}: {agree:.3} colours agree"
                    );
                }
            }
        }
    }

    #[test]
    fn rendering_is_deterministic() {
        for kind in [SceneKind::Room, SceneKind::Object] {
            let a = generate(kind, 3, 5, W, H);
            let b = generate(kind, 3, 5, W, H);
            assert_eq!(render(&a, &a.cameras[2]), render(&b, &b.cameras[2]));
            let c = generate(kind, 4, 5, W, H);
            assert_ne!(render(&a, &a.cameras[2]).rgb, render(&c, &c.cameras[2]).rgb);
        }
    }

    #[test]
    fn every_frame_has_enough_valid_depth() {
        for (kind, min) in [(SceneKind::Room, 0.95), (SceneKind::Object, 0.2)] {
            for seed in 0..2 {
                let scene = generate(kind, seed, 30, W, H);
                for (n, cam) in scene.cameras.iter().enumerate() {
                    let valid = render(&scene, cam).valid_fraction();
                    assert!(
                        valid >= min,
                        "{kind:?} seed {seed} frame {n}: {valid:.3} valid"
                    );
                }
            }
        }
    }

    #[test]
    fn pngs_round_trip() {
        let scene = generate(SceneKind::Object, 1, 2, W, H);
        let f = render(&scene, &scene.cameras[0]);
        let decode = |bytes: Vec<u8>| {
            let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
                .read_info()
                .expect("png header");
            let mut buf = vec![0; reader.output_buffer_size().expect("size")];
            let info = reader.next_frame(&mut buf).expect("png data");
            buf.truncate(info.buffer_size());
            (info, buf)
        };
        let (info, rgb) = decode(encode_png_rgb(&f));
        assert_eq!(
            (info.width, info.height, info.color_type),
            (W, H, png::ColorType::Rgb)
        );
        assert_eq!(rgb, f.rgb);
        let (info, depth) = decode(encode_png_depth_mm(&f));
        assert_eq!(
            (info.color_type, info.bit_depth),
            (png::ColorType::Grayscale, png::BitDepth::Sixteen)
        );
        for (k, z) in f.depth.iter().enumerate() {
            let mm = u16::from_be_bytes([depth[2 * k], depth[2 * k + 1]]);
            if *z == 0.0 {
                assert_eq!(mm, 0);
            } else {
                assert!((mm as f64 - *z as f64 * 1000.0).abs() <= 0.5 + 1e-6 || mm == u16::MAX);
            }
        }
    }

    /// Nearest hit `(t, primitive, world direction)` of the ray through the (fractional) pixel
    /// position `(u, v)` of `cam`, by brute force over all primitives.
    fn trace(scene: &Scene, cam: &Camera, u: f64, v: f64) -> Option<(f64, usize, Vector3<f64>)> {
        let o = cam.position();
        let dv = cam.cam_to_world.rotation * cam.intrinsics.unproject(u, v, 1.0).coords;
        let d = [dv.x, dv.y, dv.z];
        let mut best: Option<(f64, usize)> = None;
        for (i, p) in scene.primitives.iter().enumerate() {
            if let Some(t) = Prepared::new(&p.shape, &o).hit(
                &d,
                dv.norm_squared(),
                best.map_or(f64::INFINITY, |b| b.0),
            ) {
                best = Some((t, i));
            }
        }
        best.map(|(t, i)| (t, i, dv))
    }

    /// Stricter than the pixel-grid check: re-shading the exact warped position in view `j`
    /// gives the same colour (up to 8-bit rounding) wherever the point is visible there.
    #[test]
    fn colours_are_view_independent_at_the_exact_warped_position() {
        for (kind, gap) in [(SceneKind::Room, 3), (SceneKind::Object, 2)] {
            for seed in 0..3 {
                let scene = generate(kind, seed, 30, W, H);
                let (ci, cj) = (&scene.cameras[5], &scene.cameras[5 + gap]);
                let fi = render(&scene, ci);
                let i_to_j = cj.cam_to_world.inverse() * ci.cam_to_world;
                let (mut valid, mut visible, mut same) = (0, 0, 0);
                for (u, v, a) in pixels(&fi) {
                    let z = fi.depth[a] as f64;
                    if z == 0.0 {
                        continue;
                    }
                    valid += 1;
                    let q = i_to_j * ci.intrinsics.unproject(u as f64, v as f64, z);
                    let (uj, vj) = cj.intrinsics.project(&q);
                    if q.z <= 0.0
                        || uj < -0.5
                        || vj < -0.5
                        || uj > cj.width as f64 - 0.5
                        || vj > cj.height as f64 - 0.5
                    {
                        continue;
                    }
                    let Some((t, hit, dv)) = trace(&scene, cj, uj, vj) else {
                        continue;
                    };
                    if (t - q.z).abs() > 1e-5 * q.z {
                        continue;
                    }
                    visible += 1;
                    let (colour, _) = shade(&scene, hit, &(cj.position() + dv * t), &dv);
                    if (0..3).all(|c| (colour[c] as i32 - fi.rgb[3 * a + c] as i32).abs() <= 1) {
                        same += 1;
                    }
                }
                assert!(
                    visible as f64 >= 0.3 * valid as f64,
                    "{kind:?} seed {seed}: {visible}/{valid} visible"
                );
                assert!(
                    same as f64 >= 0.995 * visible as f64,
                    "{kind:?} seed {seed}: {same}/{visible} agree"
                );
            }
        }
    }
}
