//! Procedural scenes with exact geometry, for demos and tests that must not download data.
//!
//! # Conventions
//!
//! * **World frame**: right-handed, metres, **+Y points down** (gravity is +y). The floor (or
//!   ground plane) is the plane `y = 0`, so everything above it has `y < 0`; a height `h` above
//!   the floor is `y = -h`. +X and +Z span the floor.
//! * **Camera frame**: OpenCV — x right, y down, z forward (optical axis).
//! * **Pose**: [`Camera::cam_to_world`] maps camera coordinates to world coordinates:
//!   `world_point = cam_to_world * camera_point`; its translation is the camera centre.
//! * **Pixels**: integer pixel `(u, v)` (column `u`, row `v`, 0-based) is the *centre* of that
//!   pixel, so the image spans `[-0.5, width - 0.5] x [-0.5, height - 0.5]`. A camera point
//!   `(x, y, z)` projects to `(fx x / z + cx, fy y / z + cy)` with `cx = (width - 1) / 2`,
//!   `cy = (height - 1) / 2`.
//! * **Depth**: camera-frame `z` (not the ray length).
//!
//! Appearance is view-independent on purpose: materials are solid textures evaluated at the
//! world hit point and shading is Lambertian with one directional light, so a surface point has
//! the same colour in every view and multi-view consistency can be tested exactly.
//!
//! [`generate`] is deterministic in all its arguments. The geometry, materials and light depend
//! on `kind` and `seed` only; `width` and `height` only set the intrinsics and `frames` only
//! the trajectory sampling, so one seed gives the same scene at every resolution.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use ott3r_geom::Intrinsics;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};

/// Which family of scene [`generate`] builds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum SceneKind {
    /// A furnished box room seen from a smooth, video-like walk-through (small baselines).
    Room,
    /// One composite object on a ground plane seen from an orbit around it (wide baselines).
    Object,
}

/// A pinhole camera without distortion: intrinsics, the image size (the renderer's rays and
/// visibility need it) and the camera-to-world pose. Pixel centres at integer coordinates
/// (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub intrinsics: Intrinsics,
    pub width: u32,
    pub height: u32,
    /// `world_point = cam_to_world * camera_point`.
    pub cam_to_world: Isometry3<f64>,
}

impl Camera {
    /// Square pixels and a centred principal point for a horizontal field of view in degrees,
    /// at the world origin looking along +z.
    ///
    /// `fx = fy = (width / 2) / tan(hfov / 2)`: the image's outer edges (not the outermost pixel
    /// centres) lie at `±hfov / 2`.
    pub fn from_hfov(width: u32, height: u32, hfov_deg: f64) -> Camera {
        let f = 0.5 * width as f64 / (0.5 * hfov_deg.to_radians()).tan();
        Camera {
            intrinsics: Intrinsics {
                fx: f,
                fy: f,
                cx: (width as f64 - 1.0) * 0.5,
                cy: (height as f64 - 1.0) * 0.5,
            },
            width,
            height,
            cam_to_world: Isometry3::identity(),
        }
    }

    /// This camera moved to `eye` with its optical axis pointing at `target`, with no roll: the
    /// image's x axis stays horizontal (perpendicular to gravity). `target - eye` must not be
    /// vertical.
    pub fn look_at(&self, eye: Point3<f64>, target: Point3<f64>) -> Camera {
        self.looking(eye, target - eye)
    }

    fn looking(&self, eye: Point3<f64>, forward: Vector3<f64>) -> Camera {
        let z = forward.normalize();
        // World "down" is +y; x = down × z keeps the image x axis horizontal and y = z × x
        // points as far down as possible, so images are upright.
        let x = Vector3::y().cross(&z).normalize();
        let y = z.cross(&x);
        let rot = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
        Camera {
            cam_to_world: Isometry3::from_parts(
                Translation3::from(eye.coords),
                UnitQuaternion::from_rotation_matrix(&rot),
            ),
            ..*self
        }
    }

    /// The camera centre in world coordinates.
    pub fn position(&self) -> Point3<f64> {
        Point3::from(self.cam_to_world.translation.vector)
    }

    /// The pixel whose centre is nearest to `(u, v)`, if it lies inside the image.
    pub fn pixel(&self, u: f64, v: f64) -> Option<(u32, u32)> {
        let (iu, iv) = (u.round(), v.round());
        (iu >= 0.0 && iv >= 0.0 && iu < self.width as f64 && iv < self.height as f64)
            .then_some((iu as u32, iv as u32))
    }
}

/// Geometry of one primitive; all closed or bounded, nothing infinite.
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// A box with half extents `half`, rotated by `yaw` radians about the world +Y axis
    /// (right-hand rule) around its centre: `world = center + R_y(yaw) * local`.
    Box {
        center: Point3<f64>,
        half: Vector3<f64>,
        yaw: f64,
    },
    Sphere {
        center: Point3<f64>,
        radius: f64,
    },
    /// A capped cylinder with a vertical axis through `(x, z)`, spanning `y_min..=y_max`
    /// (remember +Y is down: `y_min` is the top).
    Cylinder {
        x: f64,
        z: f64,
        radius: f64,
        y_min: f64,
        y_max: f64,
    },
    /// A two-sided axis-aligned rectangle on the plane `p[axis] = at`, bounded by `lo..=hi` in
    /// the other two coordinates (the `axis` components of `lo` and `hi` are ignored). Used for
    /// the room's floor, ceiling and walls.
    Rect {
        axis: usize,
        at: f64,
        lo: Point3<f64>,
        hi: Point3<f64>,
    },
}

impl Shape {
    /// Axis-aligned bounding box `(min, max)`.
    pub fn aabb(&self) -> (Point3<f64>, Point3<f64>) {
        match *self {
            Shape::Box { center, half, yaw } => {
                let (s, c) = yaw.sin_cos();
                let e = Vector3::new(
                    c.abs() * half.x + s.abs() * half.z,
                    half.y,
                    s.abs() * half.x + c.abs() * half.z,
                );
                (center - e, center + e)
            }
            Shape::Sphere { center, radius } => {
                let e = Vector3::repeat(radius);
                (center - e, center + e)
            }
            Shape::Cylinder {
                x,
                z,
                radius,
                y_min,
                y_max,
            } => (
                Point3::new(x - radius, y_min, z - radius),
                Point3::new(x + radius, y_max, z + radius),
            ),
            Shape::Rect { axis, at, lo, hi } => {
                let (mut a, mut b) = (lo, hi);
                a[axis] = at;
                b[axis] = at;
                (a, b)
            }
        }
    }

    /// A sphere `(centre, radius)` enclosing the shape, used for view culling.
    pub fn bounding_sphere(&self) -> (Point3<f64>, f64) {
        match *self {
            Shape::Box { center, half, .. } => (center, half.norm()),
            Shape::Sphere { center, radius } => (center, radius),
            _ => {
                let (a, b) = self.aabb();
                (nalgebra::center(&a, &b), 0.5 * (b - a).norm())
            }
        }
    }

    /// Unsigned distance from `p` to the shape's surface (not its interior): the ground-truth
    /// check that a reconstructed point lies on the geometry.
    pub fn surface_distance(&self, p: &Point3<f64>) -> f64 {
        match *self {
            Shape::Box { center, half, yaw } => {
                let d = Rotation3::from_axis_angle(&Vector3::y_axis(), -yaw) * (p - center);
                box_sdf(&d, &half).abs()
            }
            Shape::Sphere { center, radius } => ((p - center).norm() - radius).abs(),
            Shape::Cylinder {
                x,
                z,
                radius,
                y_min,
                y_max,
            } => {
                let radial = (p.x - x).hypot(p.z - z) - radius;
                let axial = (p.y - 0.5 * (y_min + y_max)).abs() - 0.5 * (y_max - y_min);
                let outside = radial.max(0.0).hypot(axial.max(0.0));
                (outside + radial.max(axial).min(0.0)).abs()
            }
            Shape::Rect { axis, at, lo, hi } => {
                let mut out = Vector3::zeros();
                out[axis] = p[axis] - at;
                for i in (0..3).filter(|&i| i != axis) {
                    out[i] = (lo[i] - p[i]).max(p[i] - hi[i]).max(0.0);
                }
                out.norm()
            }
        }
    }
}

/// Signed distance to an origin-centred box: negative inside.
fn box_sdf(p: &Vector3<f64>, half: &Vector3<f64>) -> f64 {
    let q = p.abs() - half;
    q.map(|c| c.max(0.0)).norm() + q.max().min(0.0)
}

/// The procedural pattern that blends a material's two colours.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Pattern {
    /// Value-noise fBm (4 octaves).
    Noise,
    /// 3D checkerboard with slightly softened cell edges; cells are `0.5 / scale` metres.
    Checkers,
    /// Soft stripes across `direction`, period `1 / scale` metres.
    Stripes,
    /// Linear ramp along `direction`, mirrored every `1 / scale` metres so it stays bounded.
    Gradient,
    /// Nearly uniform `color_a`: only the faint `detail` noise varies (weakly textured surface).
    Uniform,
}

/// A solid (3D) texture: `albedo(p) = lerp(color_a, color_b, pattern(p))`, plus a faint
/// noise of amplitude `detail`, evaluated at the world point `p` so every view agrees.
#[derive(Debug, Clone, PartialEq)]
pub struct Material {
    pub pattern: Pattern,
    /// Linear-ish RGB albedo in `[0, 1]`.
    pub color_a: [f32; 3],
    pub color_b: [f32; 3],
    /// Pattern frequency in cycles per metre.
    pub scale: f64,
    /// Unit direction for [`Pattern::Stripes`] and [`Pattern::Gradient`].
    pub direction: Vector3<f64>,
    /// Shift of the pattern lattice, so pattern edges do not coincide with planes such as the
    /// floor `y = 0` (where rounding would flip cells pixel by pixel).
    pub offset: Vector3<f64>,
    /// Amplitude of the faint fine noise added to every pattern.
    pub detail: f32,
}

impl Material {
    /// The albedo at world point `p`.
    pub fn albedo(&self, p: &Point3<f64>) -> [f32; 3] {
        let q = p.coords + self.offset;
        let t = match self.pattern {
            Pattern::Noise => contrast(fbm(&(q * self.scale), 4), 1.8),
            Pattern::Checkers => {
                let q = q * self.scale;
                0.5 + 0.5
                    * (soft_square(q.x, 0.35) * soft_square(q.y, 0.35) * soft_square(q.z, 0.35))
            }
            Pattern::Stripes => 0.5 + 0.5 * soft_square(q.dot(&self.direction) * self.scale, 0.7),
            Pattern::Gradient => 0.5 + 0.5 * triangle(q.dot(&self.direction) * self.scale),
            Pattern::Uniform => 0.0,
        } as f32;
        let fine = if self.detail > 0.0 {
            self.detail
                * (2.0
                    * fbm(
                        &(q * (3.0 * self.scale.max(1.5)) + Vector3::repeat(17.3)),
                        2,
                    ) as f32
                    - 1.0)
        } else {
            0.0
        };
        let mut out = [0.0; 3];
        for (i, o) in out.iter_mut().enumerate() {
            let c = self.color_a[i] + (self.color_b[i] - self.color_a[i]) * t;
            *o = (c * (1.0 + fine)).clamp(0.0, 1.0);
        }
        out
    }
}

/// Triangle wave in `[-1, 1]` with period 1: `-1` at integers, `+1` at half-integers.
fn triangle(x: f64) -> f64 {
    1.0 - 4.0 * (x - x.floor() - 0.5).abs()
}

/// A square wave in `[-1, 1]` with period 1 whose edges ramp linearly over a fraction
/// `width / 2` of a period: hard-edged textures would make sub-pixel shifts between views
/// flip whole pixels.
fn soft_square(x: f64, width: f64) -> f64 {
    (triangle(x) / width).clamp(-1.0, 1.0)
}

fn contrast(t: f64, k: f64) -> f64 {
    ((t - 0.5) * k + 0.5).clamp(0.0, 1.0)
}

/// A fixed permutation of 0..=255, repeated twice so lattice hashes need no masking.
static PERM: [u8; 512] = build_perm();

const fn build_perm() -> [u8; 512] {
    let mut p = [0u8; 256];
    let mut i = 0;
    while i < 256 {
        p[i] = i as u8;
        i += 1;
    }
    // Fisher–Yates with a fixed SplitMix64 stream: the noise must never change across builds.
    let mut state: u64 = 0x0773_3e5d_a7a1_c0de;
    let mut i = 255;
    while i > 0 {
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        let j = (z % (i as u64 + 1)) as usize;
        let t = p[i];
        p[i] = p[j];
        p[j] = t;
        i -= 1;
    }
    let mut out = [0u8; 512];
    let mut i = 0;
    while i < 512 {
        out[i] = p[i & 255];
        i += 1;
    }
    out
}

/// Trilinear value noise in `[0, 1]` on the integer lattice, smoothstep-interpolated.
fn value_noise(p: &Vector3<f64>) -> f64 {
    let (fx, fy, fz) = (p.x.floor(), p.y.floor(), p.z.floor());
    let (ix, iy, iz) = (
        (fx as i64 & 255) as usize,
        (fy as i64 & 255) as usize,
        (fz as i64 & 255) as usize,
    );
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (tx, ty, tz) = (s(p.x - fx), s(p.y - fy), s(p.z - fz));
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    let h = |x: usize, y: usize, z: usize| {
        PERM[PERM[PERM[x] as usize + y] as usize + z] as f64 * (1.0 / 255.0)
    };
    let plane = |z: usize| {
        lerp(
            lerp(h(ix, iy, z), h(ix + 1, iy, z), tx),
            lerp(h(ix, iy + 1, z), h(ix + 1, iy + 1, z), tx),
            ty,
        )
    };
    lerp(plane(iz), plane(iz + 1), tz)
}

/// Fractal sum of `octaves` value noises (lacunarity ~2, gain 1/2), normalised to `[0, 1]`.
fn fbm(p: &Vector3<f64>, octaves: u32) -> f64 {
    let (mut sum, mut amp, mut norm) = (0.0, 1.0, 0.0);
    let mut q = *p;
    for o in 0..octaves {
        sum += amp * value_noise(&q);
        norm += amp;
        amp *= 0.5;
        // A non-integer lacunarity and a per-octave shift keep lattice artefacts from lining up.
        q = q * 2.03 + Vector3::new(5.1, 1.7, 9.3) * (o as f64 + 1.0);
    }
    sum / norm
}

/// A primitive with its material.
#[derive(Debug, Clone, PartialEq)]
pub struct Primitive {
    pub shape: Shape,
    pub material: Material,
}

/// One directional light plus ambient term:
/// `colour = albedo * (ambient + (1 - ambient) * max(0, n · direction))`. No shadows.
#[derive(Debug, Clone, PartialEq)]
pub struct Light {
    /// Unit vector from the surface towards the light.
    pub direction: Vector3<f64>,
    pub ambient: f64,
}

/// A generated scene: geometry, appearance and the camera trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub kind: SceneKind,
    pub seed: u64,
    pub cameras: Vec<Camera>,
    pub primitives: Vec<Primitive>,
    pub light: Light,
    /// Colour of pixels where no surface is hit (depth 0), in `[0, 1]`.
    pub background: [f32; 3],
}

impl Scene {
    /// Distance from `p` to the nearest primitive surface.
    pub fn surface_distance(&self, p: &Point3<f64>) -> f64 {
        self.primitives
            .iter()
            .map(|pr| pr.shape.surface_distance(p))
            .fold(f64::INFINITY, f64::min)
    }
}

/// Minimum distance between a camera centre and any primitive.
pub const CAMERA_CLEARANCE: f64 = 0.3;

/// Builds a scene of `kind` from `seed` with `frames` cameras of `width` x `height` pixels.
pub fn generate(kind: SceneKind, seed: u64, frames: usize, width: u32, height: u32) -> Scene {
    let salt = match kind {
        SceneKind::Room => 0x526f_6f6d,
        SceneKind::Object => 0x4f62_6a65,
    };
    let mut rng = SplitMix64(seed ^ salt);
    let lens = Camera::from_hfov(width, height, rng.uniform(60.0, 70.0));
    let light = Light {
        direction: Vector3::new(rng.uniform(-0.6, 0.6), -1.0, rng.uniform(-0.6, 0.6)).normalize(),
        ambient: rng.uniform(0.35, 0.5),
    };
    let (primitives, cameras, background) = match kind {
        SceneKind::Room => {
            let (p, c) = room(&mut rng, frames, &lens);
            (p, c, [0.0; 3])
        }
        SceneKind::Object => {
            let (p, c) = object(&mut rng, frames, &lens);
            (p, c, [0.62, 0.72, 0.85])
        }
    };
    Scene {
        kind,
        seed,
        cameras,
        primitives,
        light,
        background,
    }
}

/// A small private SplitMix64 generator, so scene streams depend on nothing outside this file.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)` from the top 53 bits.
    fn f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.f64()
    }

    /// Uniform integer in `lo..=hi`.
    fn int(&mut self, lo: usize, hi: usize) -> usize {
        lo + (self.next_u64() % (hi - lo + 1) as u64) as usize
    }

    fn chance(&mut self, p: f64) -> bool {
        self.f64() < p
    }
}

fn random_color(rng: &mut SplitMix64) -> [f32; 3] {
    [
        rng.uniform(0.1, 0.95) as f32,
        rng.uniform(0.1, 0.95) as f32,
        rng.uniform(0.1, 0.95) as f32,
    ]
}

/// Two colours that differ clearly, so patterns are visible.
fn color_pair(rng: &mut SplitMix64) -> ([f32; 3], [f32; 3]) {
    let a = random_color(rng);
    loop {
        let b = random_color(rng);
        if (0..3).map(|i| (a[i] - b[i]).abs()).sum::<f32>() > 0.6 {
            return (a, b);
        }
    }
}

fn random_direction(rng: &mut SplitMix64) -> Vector3<f64> {
    loop {
        let v = Vector3::new(
            rng.uniform(-1.0, 1.0),
            rng.uniform(-1.0, 1.0),
            rng.uniform(-1.0, 1.0),
        );
        let n = v.norm();
        if n > 0.2 && n <= 1.0 {
            return v / n;
        }
    }
}

fn material(rng: &mut SplitMix64, pattern: Pattern) -> Material {
    let (color_a, color_b) = color_pair(rng);
    let scale = match pattern {
        Pattern::Noise => rng.uniform(0.8, 2.5),
        Pattern::Checkers => rng.uniform(0.6, 1.5),
        Pattern::Stripes => rng.uniform(0.6, 1.6),
        Pattern::Gradient => rng.uniform(0.15, 0.4),
        Pattern::Uniform => rng.uniform(1.0, 2.0),
    };
    let detail = match pattern {
        Pattern::Noise => 0.0,
        Pattern::Uniform => rng.uniform(0.03, 0.05),
        _ => rng.uniform(0.04, 0.08),
    } as f32;
    Material {
        pattern,
        color_a,
        color_b,
        scale,
        direction: random_direction(rng),
        offset: Vector3::new(
            rng.uniform(0.0, 50.0),
            rng.uniform(0.0, 50.0),
            rng.uniform(0.0, 50.0),
        ),
        detail,
    }
}

/// A well textured material (anything but [`Pattern::Uniform`]).
fn textured(rng: &mut SplitMix64) -> Material {
    let pattern = [
        Pattern::Noise,
        Pattern::Checkers,
        Pattern::Stripes,
        Pattern::Gradient,
    ][rng.int(0, 3)];
    material(rng, pattern)
}

/// The room's walk-through loop: a closed curve `(x(s), z(s))`, `s` in `[0, 1)`, made of a
/// base ellipse and two small harmonics (small enough that the curve stays star-shaped).
struct Loop {
    radii: [f64; 2],
    harmonics: [[f64; 4]; 2],
    eye_height: f64,
    bob: f64,
    yaw_wobble: f64,
    inward: f64,
    pitch: f64,
    pitch_wobble: f64,
    phases: [f64; 3],
}

impl Loop {
    fn xz(&self, s: f64) -> [f64; 2] {
        let a = TAU * s;
        let [h0, h1] = self.harmonics;
        [
            self.radii[0] * a.cos()
                + h0[0] * (2.0 * a + h0[1]).cos()
                + h0[2] * (3.0 * a + h0[3]).sin(),
            self.radii[1] * a.sin()
                + h1[0] * (2.0 * a + h1[1]).sin()
                + h1[2] * (3.0 * a + h1[3]).cos(),
        ]
    }

    /// Camera at loop parameter `s`: looks roughly along the direction of motion (turned a
    /// fraction `inward` of the way towards the centre) with smooth yaw and pitch wobble, at
    /// an eye height of `eye_height ± bob` metres.
    fn camera(&self, s: f64, lens: &Camera) -> Camera {
        let a = TAU * s;
        let [x, z] = self.xz(s);
        let eps = 1e-4;
        let ([x0, z0], [x1, z1]) = (self.xz(s - eps), self.xz(s + eps));
        let heading = (x1 - x0).atan2(z1 - z0);
        // Turned partly towards the room's centre (the loop's inside), where the furniture is,
        // rather than always facing the nearby wall ahead.
        let inward = ((-x).atan2(-z) - heading + PI).rem_euclid(TAU) - PI;
        let yaw =
            heading + self.inward * inward + self.yaw_wobble * (3.0 * a + self.phases[0]).sin();
        let pitch = self.pitch + self.pitch_wobble * (2.0 * a + self.phases[1]).sin();
        let height = self.eye_height + self.bob * (2.0 * a + self.phases[2]).sin();
        // Pitch > 0 looks up, i.e. towards -y.
        let forward = Vector3::new(
            pitch.cos() * yaw.sin(),
            -pitch.sin(),
            pitch.cos() * yaw.cos(),
        );
        lens.looking(Point3::new(x, -height, z), forward)
    }
}

/// 2D distance from point `p` to a (yawed) rectangle footprint; 0 inside.
fn rect_distance_2d(p: [f64; 2], center: [f64; 2], half: [f64; 2], yaw: f64) -> f64 {
    let (s, c) = yaw.sin_cos();
    let (dx, dz) = (p[0] - center[0], p[1] - center[1]);
    // Local = R_y(yaw)^T * world, restricted to x and z.
    let (lx, lz) = (c * dx - s * dz, s * dx + c * dz);
    let qx = (lx.abs() - half[0]).max(0.0);
    let qz = (lz.abs() - half[1]).max(0.0);
    qx.hypot(qz)
}

/// Points on the walk-through loop that clearance checks and the arc-length table use.
const LOOP_SAMPLES: usize = 512;

fn room(rng: &mut SplitMix64, frames: usize, lens: &Camera) -> (Vec<Primitive>, Vec<Camera>) {
    let (sx, sy, sz) = (
        rng.uniform(4.0, 8.0),
        rng.uniform(2.5, 3.0),
        rng.uniform(4.0, 8.0),
    );
    let (hx, hz) = (0.5 * sx, 0.5 * sz);
    let mut prims = room_shell(rng, hx, sy, hz);
    let path = walk_loop(rng, hx, hz);
    let samples: Vec<[f64; 2]> = (0..LOOP_SAMPLES)
        .map(|i| path.xz(i as f64 / LOOP_SAMPLES as f64))
        .collect();
    let mut floor = Floor {
        hx,
        hz,
        samples: &samples,
        circles: Vec::new(),
    };
    let mut boxes = place_boxes(rng, &mut floor, &mut prims);
    place_spheres(rng, &mut floor, &mut boxes, &mut prims);
    place_cylinders(rng, &mut floor, sy, &mut prims);
    let cameras = walk_cameras(rng, &path, &samples, frames, lens);
    (prims, cameras)
}

/// Floor, ceiling (always weakly textured) and walls; the room spans x in [-hx, hx],
/// y in [-sy, 0], z in [-hz, hz].
fn room_shell(rng: &mut SplitMix64, hx: f64, sy: f64, hz: f64) -> Vec<Primitive> {
    let mut prims = Vec::new();
    let lo = Point3::new(-hx, -sy, -hz);
    let hi = Point3::new(hx, 0.0, hz);
    // Slightly oversized so rays through corners and edges never slip between two faces.
    let (lo_e, hi_e) = (lo - Vector3::repeat(1e-6), hi + Vector3::repeat(1e-6));
    let floor_pattern = [Pattern::Checkers, Pattern::Noise, Pattern::Stripes][rng.int(0, 2)];
    prims.push(Primitive {
        shape: Shape::Rect {
            axis: 1,
            at: 0.0,
            lo: lo_e,
            hi: hi_e,
        },
        material: material(rng, floor_pattern),
    });
    prims.push(Primitive {
        shape: Shape::Rect {
            axis: 1,
            at: -sy,
            lo: lo_e,
            hi: hi_e,
        },
        material: material(rng, Pattern::Uniform),
    });
    let weak_wall = rng.int(0, 3);
    for (w, (axis, at)) in [(0, -hx), (0, hx), (2, -hz), (2, hz)]
        .into_iter()
        .enumerate()
    {
        let m = if w == weak_wall {
            let pattern = if rng.chance(0.5) {
                Pattern::Uniform
            } else {
                Pattern::Gradient
            };
            material(rng, pattern)
        } else {
            let pattern = [
                Pattern::Noise,
                Pattern::Stripes,
                Pattern::Gradient,
                Pattern::Noise,
            ][rng.int(0, 3)];
            material(rng, pattern)
        };
        prims.push(Primitive {
            shape: Shape::Rect {
                axis,
                at,
                lo: lo_e,
                hi: hi_e,
            },
            material: m,
        });
    }
    prims
}

/// The camera loop of a room of half-extents `hx` x `hz`, clear of its walls.
fn walk_loop(rng: &mut SplitMix64, hx: f64, hz: f64) -> Loop {
    let mut path = Loop {
        radii: [hx * rng.uniform(0.35, 0.5), hz * rng.uniform(0.35, 0.5)],
        harmonics: [[0.0; 4]; 2],
        eye_height: rng.uniform(1.3, 1.7),
        bob: rng.uniform(0.02, 0.1),
        yaw_wobble: rng.uniform(0.1, 0.3),
        inward: rng.uniform(0.25, 0.45),
        pitch: rng.uniform(-0.25, -0.05),
        pitch_wobble: rng.uniform(0.03, 0.1),
        phases: [
            rng.uniform(0.0, TAU),
            rng.uniform(0.0, TAU),
            rng.uniform(0.0, TAU),
        ],
    };
    let r = path.radii[0].min(path.radii[1]);
    for h in path.harmonics.iter_mut() {
        *h = [
            rng.uniform(0.0, 0.1) * r,
            rng.uniform(0.0, TAU),
            rng.uniform(0.0, 0.05) * r,
            rng.uniform(0.0, TAU),
        ];
    }
    // Keep the loop clear of the walls; shrink it if needed (cannot fail: it shrinks to a point).
    let margin = CAMERA_CLEARANCE + 0.1;
    loop {
        let ok = (0..LOOP_SAMPLES).all(|i| {
            let [x, z] = path.xz(i as f64 / LOOP_SAMPLES as f64);
            x.abs() <= hx - margin && z.abs() <= hz - margin
        });
        if ok {
            break;
        }
        path.radii = path.radii.map(|r| r * 0.9);
        for h in path.harmonics.iter_mut() {
            h[0] *= 0.9;
            h[2] *= 0.9;
        }
    }
    path
}

/// Where furniture may stand in a room of half-extents `hx` x `hz`.
struct Floor<'a> {
    hx: f64,
    hz: f64,
    /// The camera loop's samples, which furniture keeps clear of.
    samples: &'a [[f64; 2]],
    /// Footprints placed so far, as bounding circles (x, z, radius), to avoid overlaps.
    circles: Vec<[f64; 3]>,
}

impl Floor<'_> {
    // Sample spacing is a few centimetres; the extra margin covers positions between samples.
    fn clear(&self, center: [f64; 2], half: [f64; 2], yaw: f64) -> bool {
        self.samples
            .iter()
            .all(|&p| rect_distance_2d(p, center, half, yaw) >= CAMERA_CLEARANCE + 0.08)
    }

    fn free(&self, x: f64, z: f64, r: f64) -> bool {
        self.circles
            .iter()
            .all(|c| (c[0] - x).hypot(c[1] - z) >= c[2] + r + 0.05)
    }

    fn inside(&self, x: f64, z: f64, ex: f64, ez: f64) -> bool {
        x.abs() + ex <= self.hx - 0.02 && z.abs() + ez <= self.hz - 0.02
    }
}

/// Furniture-like boxes; sizes shrink as attempts fail so crowded rooms still get some.
/// Returns each box's top centre and half-extents.
fn place_boxes(
    rng: &mut SplitMix64,
    floor: &mut Floor,
    prims: &mut Vec<Primitive>,
) -> Vec<(Point3<f64>, Vector3<f64>)> {
    let (hx, hz) = (floor.hx, floor.hz);
    let n_boxes = rng.int(3, 8);
    let mut boxes: Vec<(Point3<f64>, Vector3<f64>)> = Vec::new();
    for attempt in 0..600 {
        if boxes.len() == n_boxes {
            break;
        }
        let shrink = 1.0 - 0.6 * attempt as f64 / 600.0;
        let half = Vector3::new(
            rng.uniform(0.2, 0.8) * shrink,
            rng.uniform(0.2, 0.6),
            rng.uniform(0.2, 0.5) * shrink,
        );
        let yaw = if rng.chance(0.5) {
            0.0
        } else {
            rng.uniform(-PI / 2.0, PI / 2.0)
        };
        let (x, z) = (rng.uniform(-hx, hx), rng.uniform(-hz, hz));
        let shape = Shape::Box {
            center: Point3::new(x, -half.y, z),
            half,
            yaw,
        };
        let (a, b) = shape.aabb();
        let r = half.x.hypot(half.z);
        if floor.inside(x, z, 0.5 * (b.x - a.x), 0.5 * (b.z - a.z))
            && floor.free(x, z, r)
            && floor.clear([x, z], [half.x, half.z], yaw)
        {
            floor.circles.push([x, z, r]);
            boxes.push((Point3::new(x, -2.0 * half.y, z), half));
            prims.push(Primitive {
                shape,
                material: textured(rng),
            });
        }
    }
    boxes
}

/// Spheres: on the floor, or resting on top of a box (inside its footprint, hence clear).
fn place_spheres(
    rng: &mut SplitMix64,
    floor: &mut Floor,
    boxes: &mut [(Point3<f64>, Vector3<f64>)],
    prims: &mut Vec<Primitive>,
) {
    let (hx, hz) = (floor.hx, floor.hz);
    let n_spheres = rng.int(1, 3);
    let mut placed = 0;
    for attempt in 0..400 {
        if placed == n_spheres {
            break;
        }
        let shrink = 1.0 - 0.6 * attempt as f64 / 400.0;
        let radius = rng.uniform(0.15, 0.45) * shrink;
        let on_box = rng
            .chance(0.4)
            .then(|| rng.int(0, boxes.len().saturating_sub(1)));
        let center = match on_box.and_then(|i| boxes.get(i)) {
            Some(&(top, half)) if radius <= half.x.min(half.z) => {
                Point3::new(top.x, top.y - radius, top.z)
            }
            Some(_) => continue,
            None => {
                let (x, z) = (rng.uniform(-hx, hx), rng.uniform(-hz, hz));
                if !(floor.inside(x, z, radius, radius)
                    && floor.free(x, z, radius)
                    && floor.clear([x, z], [radius; 2], 0.0))
                {
                    continue;
                }
                floor.circles.push([x, z, radius]);
                Point3::new(x, -radius, z)
            }
        };
        if let Some(i) = on_box {
            // One sphere per box top.
            boxes[i].1 = Vector3::zeros();
        }
        prims.push(Primitive {
            shape: Shape::Sphere { center, radius },
            material: textured(rng),
        });
        placed += 1;
    }
}

/// Vertical cylinders standing on the floor, from stools to columns, below a ceiling at `sy`.
fn place_cylinders(rng: &mut SplitMix64, floor: &mut Floor, sy: f64, prims: &mut Vec<Primitive>) {
    let (hx, hz) = (floor.hx, floor.hz);
    let n_cylinders = rng.int(1, 3);
    let mut placed = 0;
    for attempt in 0..400 {
        if placed == n_cylinders {
            break;
        }
        let shrink = 1.0 - 0.6 * attempt as f64 / 400.0;
        let radius = rng.uniform(0.1, 0.35) * shrink;
        let height = rng.uniform(0.3, (sy - 0.2).min(2.0));
        let (x, z) = (rng.uniform(-hx, hx), rng.uniform(-hz, hz));
        if floor.inside(x, z, radius, radius)
            && floor.free(x, z, radius)
            && floor.clear([x, z], [radius; 2], 0.0)
        {
            floor.circles.push([x, z, radius]);
            prims.push(Primitive {
                shape: Shape::Cylinder {
                    x,
                    z,
                    radius,
                    y_min: -height,
                    y_max: 0.0,
                },
                material: textured(rng),
            });
            placed += 1;
        }
    }
}

/// Walk at a constant speed along the loop: arc-length parametrisation from a fine table,
/// so consecutive frames are a fixed, small step apart regardless of the loop's shape.
fn walk_cameras(
    rng: &mut SplitMix64,
    path: &Loop,
    samples: &[[f64; 2]],
    frames: usize,
    lens: &Camera,
) -> Vec<Camera> {
    let mut cum = Vec::with_capacity(LOOP_SAMPLES + 1);
    cum.push(0.0);
    for i in 0..LOOP_SAMPLES {
        let (a, b) = (samples[i], samples[(i + 1) % LOOP_SAMPLES]);
        cum.push(cum[i] + (b[0] - a[0]).hypot(b[1] - a[1]));
    }
    let length = cum[LOOP_SAMPLES];
    let step = rng.uniform(0.06, 0.1);
    let start = rng.uniform(0.0, length);
    (0..frames)
        .map(|i| {
            let arc = (start + step * i as f64).rem_euclid(length);
            let k = cum.partition_point(|&c| c <= arc).clamp(1, LOOP_SAMPLES) - 1;
            let frac = (arc - cum[k]) / (cum[k + 1] - cum[k]).max(1e-12);
            path.camera((k as f64 + frac) / LOOP_SAMPLES as f64, lens)
        })
        .collect()
}

fn object(rng: &mut SplitMix64, frames: usize, lens: &Camera) -> (Vec<Primitive>, Vec<Camera>) {
    let mut prims = vec![object_ground(rng)];
    let yaw = rng.uniform(0.0, PI);
    let mut parts = Vec::new();
    match rng.int(0, 3) {
        0 => box_and_sphere(rng, yaw, &mut parts),
        1 => cylinder_and_box(rng, yaw, &mut parts),
        2 => box_cylinder_and_sphere(rng, yaw, &mut parts),
        _ => pedestal_sphere_and_box(rng, yaw, &mut parts),
    }
    let (mut lo, mut hi) = (
        Point3::from(Vector3::repeat(f64::INFINITY)),
        Point3::from(Vector3::repeat(f64::NEG_INFINITY)),
    );
    for shape in parts {
        let (a, b) = shape.aabb();
        lo = lo.inf(&a);
        hi = hi.sup(&b);
        prims.push(Primitive {
            shape,
            material: textured(rng),
        });
    }
    let target = nalgebra::center(&lo, &hi);
    let extent = 0.5 * (hi - lo).norm();
    let cameras = object_orbit(rng, frames, lens, target, extent);
    (prims, cameras)
}

fn object_ground(rng: &mut SplitMix64) -> Primitive {
    // Ground: a large flat box whose top face is y = 0. Its far edge is kept within ~8 m:
    // grazing views of a farther ground alias badly without anti-aliasing, and depths stay far
    // below the 65.535 m that 16-bit millimetre depth can hold.
    let ground_pattern = if rng.chance(0.5) {
        Pattern::Checkers
    } else {
        Pattern::Noise
    };
    let mut ground = material(rng, ground_pattern);
    // Most of the ground is seen at grazing angles, where a pixel covers tens of centimetres
    // along the view direction: coarse cells keep it from aliasing.
    ground.scale *= 0.35;
    Primitive {
        shape: Shape::Box {
            center: Point3::new(0.0, 0.05, 0.0),
            half: Vector3::new(8.0, 0.05, 8.0),
            yaw: 0.0,
        },
        material: ground,
    }
}

fn box_and_sphere(rng: &mut SplitMix64, yaw: f64, parts: &mut Vec<Shape>) {
    // Box with a sphere on top.
    let half = Vector3::new(
        rng.uniform(0.25, 0.5),
        rng.uniform(0.15, 0.4),
        rng.uniform(0.25, 0.5),
    );
    let r = rng.uniform(0.15, 0.35).min(half.x.min(half.z));
    parts.push(Shape::Box {
        center: Point3::new(0.0, -half.y, 0.0),
        half,
        yaw,
    });
    parts.push(Shape::Sphere {
        center: Point3::new(0.0, -2.0 * half.y - r, 0.0),
        radius: r,
    });
}

fn cylinder_and_box(rng: &mut SplitMix64, yaw: f64, parts: &mut Vec<Shape>) {
    // Cylinder with a box on top.
    let (r, h) = (rng.uniform(0.2, 0.4), rng.uniform(0.4, 0.9));
    let half = Vector3::new(
        rng.uniform(0.25, 0.45),
        rng.uniform(0.08, 0.18),
        rng.uniform(0.2, 0.4),
    );
    parts.push(Shape::Cylinder {
        x: 0.0,
        z: 0.0,
        radius: r,
        y_min: -h,
        y_max: 0.0,
    });
    parts.push(Shape::Box {
        center: Point3::new(0.0, -h - half.y, 0.0),
        half,
        yaw,
    });
}

fn box_cylinder_and_sphere(rng: &mut SplitMix64, yaw: f64, parts: &mut Vec<Shape>) {
    // Box with a cylinder on top and a sphere beside it.
    let half = Vector3::new(
        rng.uniform(0.25, 0.45),
        rng.uniform(0.1, 0.3),
        rng.uniform(0.25, 0.45),
    );
    let (r, h) = (rng.uniform(0.08, 0.2), rng.uniform(0.2, 0.6));
    let rs = rng.uniform(0.12, 0.25);
    let side = half.x.hypot(half.z) + rs + 0.05;
    parts.push(Shape::Box {
        center: Point3::new(0.0, -half.y, 0.0),
        half,
        yaw,
    });
    parts.push(Shape::Cylinder {
        x: 0.0,
        z: 0.0,
        radius: r,
        y_min: -2.0 * half.y - h,
        y_max: -2.0 * half.y,
    });
    parts.push(Shape::Sphere {
        center: Point3::new(side * yaw.cos(), -rs, side * yaw.sin()),
        radius: rs,
    });
}

fn pedestal_sphere_and_box(rng: &mut SplitMix64, yaw: f64, parts: &mut Vec<Shape>) {
    // Sphere on a cylindrical pedestal, with a small box beside it.
    let (r, h) = (rng.uniform(0.15, 0.3), rng.uniform(0.3, 0.7));
    let rs = rng.uniform(0.2, 0.4);
    let half = Vector3::new(
        rng.uniform(0.1, 0.2),
        rng.uniform(0.1, 0.2),
        rng.uniform(0.1, 0.2),
    );
    let side = rs.max(r) + half.x.hypot(half.z) + 0.1;
    parts.push(Shape::Cylinder {
        x: 0.0,
        z: 0.0,
        radius: r,
        y_min: -h,
        y_max: 0.0,
    });
    parts.push(Shape::Sphere {
        center: Point3::new(0.0, -h - rs, 0.0),
        radius: rs,
    });
    parts.push(Shape::Box {
        center: Point3::new(side * yaw.cos(), -half.y, side * yaw.sin()),
        half,
        yaw: -yaw,
    });
}

fn object_orbit(
    rng: &mut SplitMix64,
    frames: usize,
    lens: &Camera,
    target: Point3<f64>,
    extent: f64,
) -> Vec<Camera> {
    // Orbit: most of a full turn over the sequence, elevation 15-40 degrees varying slowly,
    // always looking at the object's centre.
    let radius = rng.uniform(2.0, 4.0).max(extent + 1.0);
    let az0 = rng.uniform(0.0, TAU);
    let turn = TAU * rng.uniform(0.85, 1.0) * if rng.chance(0.5) { 1.0 } else { -1.0 };
    let elev_mid = rng.uniform(22.0, 32.0);
    let elev_amp = rng.uniform(2.0, 7.0);
    let elev_phase = rng.uniform(0.0, TAU);
    (0..frames)
        .map(|i| {
            let s = i as f64 / frames as f64;
            let az = az0 + turn * s;
            let el = (elev_mid + elev_amp * (TAU * s + elev_phase).sin()).to_radians();
            let eye =
                target + radius * Vector3::new(el.cos() * az.sin(), -el.sin(), el.cos() * az.cos());
            lens.look_at(eye, target)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unproject_inverts_project() {
        let k = Camera::from_hfov(64, 48, 65.0).intrinsics;
        assert_eq!((k.cx, k.cy), (31.5, 23.5));
        let p = Point3::new(0.3, -0.7, 2.5);
        let (u, v) = k.project(&p);
        assert!((k.unproject(u, v, p.z) - p).norm() < 1e-12);
        // The image's outer edge (not the last pixel centre) is at hfov / 2.
        let edge = k.unproject(-0.5, k.cy, 1.0);
        assert!((edge.x.atan().to_degrees() + 32.5).abs() < 1e-9);
    }

    #[test]
    fn look_at_is_opencv_and_upright() {
        let cam = Camera::from_hfov(64, 48, 65.0)
            .look_at(Point3::new(0.0, -1.5, 0.0), Point3::new(0.0, -1.5, 5.0));
        let r = cam.cam_to_world.rotation;
        assert!((r * Vector3::z() - Vector3::z()).norm() < 1e-12);
        // Image down is world down (+y), image right is +x for a camera looking along +z.
        assert!((r * Vector3::y() - Vector3::y()).norm() < 1e-12);
        assert!((r * Vector3::x() - Vector3::x()).norm() < 1e-12);
        let world = cam.cam_to_world * Point3::new(0.0, 0.0, 2.0);
        assert!((world - Point3::new(0.0, -1.5, 2.0)).norm() < 1e-12);
    }

    #[test]
    fn generate_is_deterministic_and_seed_dependent() {
        for kind in [SceneKind::Room, SceneKind::Object] {
            assert_eq!(generate(kind, 7, 10, 64, 48), generate(kind, 7, 10, 64, 48));
            assert_ne!(
                generate(kind, 7, 10, 64, 48).primitives,
                generate(kind, 8, 10, 64, 48).primitives
            );
            // Resolution changes only the intrinsics.
            assert_eq!(
                generate(kind, 7, 10, 64, 48).primitives,
                generate(kind, 7, 10, 128, 96).primitives
            );
        }
    }

    #[test]
    fn scene_kind_serde_is_lowercase() {
        assert_eq!(
            serde_json::to_string(&SceneKind::Room).ok().as_deref(),
            Some("\"room\"")
        );
        let k: SceneKind = serde_json::from_str("\"object\"").expect("parses");
        assert_eq!(k, SceneKind::Object);
    }

    #[test]
    fn rooms_have_furniture_and_a_weak_surface_and_clear_cameras() {
        for seed in 0..40 {
            let s = generate(SceneKind::Room, seed, 60, 64, 48);
            let count = |f: fn(&Shape) -> bool| s.primitives.iter().filter(|p| f(&p.shape)).count();
            let boxes = count(|s| matches!(s, Shape::Box { .. }));
            let spheres = count(|s| matches!(s, Shape::Sphere { .. }));
            let cylinders = count(|s| matches!(s, Shape::Cylinder { .. }));
            assert!((3..=8).contains(&boxes), "seed {seed}: {boxes} boxes");
            assert!((1..=3).contains(&spheres), "seed {seed}: {spheres} spheres");
            assert!(
                (1..=3).contains(&cylinders),
                "seed {seed}: {cylinders} cylinders"
            );
            assert!(s
                .primitives
                .iter()
                .any(|p| p.material.pattern == Pattern::Uniform));
            let (lo, hi) = s.primitives[0].shape.aabb();
            for cam in &s.cameras {
                let c = cam.position();
                assert!(
                    s.surface_distance(&c) >= CAMERA_CLEARANCE,
                    "seed {seed}: camera too close"
                );
                assert!(c.x > lo.x && c.x < hi.x && c.z > lo.z && c.z < hi.z);
                assert!(
                    (-1.8..=-1.2).contains(&c.y),
                    "seed {seed}: eye height {}",
                    -c.y
                );
            }
            for w in s.cameras.windows(2) {
                let d = (w[1].position() - w[0].position()).norm();
                assert!(d < 0.3 && d > 0.01, "seed {seed}: step {d}");
            }
        }
    }

    #[test]
    fn object_orbits_cover_more_than_half_a_turn() {
        for seed in 0..40 {
            let s = generate(SceneKind::Object, seed, 30, 64, 48);
            let (lo, hi) = s.primitives[1..].iter().map(|p| p.shape.aabb()).fold(
                (
                    Point3::from(Vector3::repeat(f64::INFINITY)),
                    Point3::from(Vector3::repeat(f64::NEG_INFINITY)),
                ),
                |(a, b), (c, d)| (a.inf(&c), b.sup(&d)),
            );
            let target = nalgebra::center(&lo, &hi);
            let mut swept = 0.0;
            let mut prev: Option<f64> = None;
            for cam in &s.cameras {
                let d = cam.position() - target;
                let el = (-d.y / d.norm()).asin().to_degrees();
                assert!((15.0..=40.0).contains(&el), "seed {seed}: elevation {el}");
                assert!((2.0..=4.5).contains(&d.norm()));
                assert!(s.surface_distance(&cam.position()) >= CAMERA_CLEARANCE);
                let az = d.x.atan2(d.z);
                if let Some(p) = prev {
                    swept += (az - p + PI).rem_euclid(TAU) - PI;
                }
                prev = Some(az);
                // The optical axis points at the object's centre.
                let axis = cam.cam_to_world.rotation * Vector3::z();
                assert!((axis + d.normalize()).norm() < 1e-9);
            }
            assert!(
                swept.abs().to_degrees() > 180.0,
                "seed {seed}: swept {}",
                swept.to_degrees()
            );
        }
    }
}
