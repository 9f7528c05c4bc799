//! Direct photometric alignment of views with depth: the camera motion that makes view j's
//! image, sampled where view i's 3-D points project, look like view i's image.
//!
//! Why it is here: the student's camera head does not learn relative motion on the data a CPU
//! can train on (docs/results/2026-12-18-7scenes.md, "Pose"), but its depth is good. Given depth, the relative pose of two
//! overlapping views is a 6-parameter least-squares problem with thousands of residuals, the
//! classic dense RGB-D odometry (Steinbrücker et al. 2011, Kerl et al. 2013): Gauss-Newton on
//! SE(3) over an image pyramid, Huber-weighted intensity residuals. It is a departure from the
//! paper (whose poses come from the camera head), opt-in through the `teacher` stage's
//! `pose_refine` param.
//!
//! Conventions: camera frame x right, y down, z forward; pixel centres at integer coordinates
//! ([`Intrinsics`]); `i_to_j` maps camera-i coordinates to camera-j coordinates
//! (`x_j = R x_i + t`, a world-to-camera relative pose in the metrics' sense); poses in and out
//! are camera-to-world. Translations keep the points' unit.

use nalgebra::{
    Isometry3, Matrix3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6,
};
use rayon::prelude::*;

use crate::camera::Intrinsics;
use crate::pose::CamToWorld;

/// A single-channel image, row-major, intensities in [0, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl GrayImage {
    /// Luma (ITU-R BT.601 weights) of a channels-first RGB image `[3, H, W]` in [0, 1], the
    /// layout the networks' preprocessing produces.
    pub fn from_chw_rgb(chw: &[f32], width: usize, height: usize) -> Self {
        let px = width * height;
        assert_eq!(
            chw.len(),
            3 * px,
            "from_chw_rgb: {} values for {width}x{height}",
            chw.len()
        );
        let data = (0..px)
            .map(|k| 0.299 * chw[k] + 0.587 * chw[px + k] + 0.114 * chw[2 * px + k])
            .collect();
        GrayImage {
            width,
            height,
            data,
        }
    }

    fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// Central-difference gradients (one-sided at the borders), as two images.
    fn gradients(&self) -> (GrayImage, GrayImage) {
        let (w, h) = (self.width, self.height);
        let diff = |a: f32, b: f32, span: usize| (a - b) / span as f32;
        let mut gx = vec![0.0f32; w * h];
        let mut gy = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let (xl, xr) = (x.saturating_sub(1), (x + 1).min(w - 1));
                let (yu, yd) = (y.saturating_sub(1), (y + 1).min(h - 1));
                gx[y * w + x] = if xr > xl {
                    diff(self.at(xr, y), self.at(xl, y), xr - xl)
                } else {
                    0.0
                };
                gy[y * w + x] = if yd > yu {
                    diff(self.at(x, yd), self.at(x, yu), yd - yu)
                } else {
                    0.0
                };
            }
        }
        let img = |data| GrayImage {
            width: w,
            height: h,
            data,
        };
        (img(gx), img(gy))
    }

    /// Half the size (floor), each pixel the mean of a 2x2 block.
    fn half(&self) -> GrayImage {
        let (w, h) = (self.width / 2, self.height / 2);
        let data = (0..w * h)
            .map(|k| {
                let (x, y) = (2 * (k % w), 2 * (k / w));
                0.25 * (self.at(x, y)
                    + self.at(x + 1, y)
                    + self.at(x, y + 1)
                    + self.at(x + 1, y + 1))
            })
            .collect();
        GrayImage {
            width: w,
            height: h,
            data,
        }
    }
}

/// Whether a point map entry is a usable 3-D point: finite, in front of the camera.
fn usable(p: &[f32; 3]) -> bool {
    p.iter().all(|c| c.is_finite()) && p[2] > 1e-6
}

/// A point map at half the size: each entry the mean of the usable points of its 2x2 block
/// (unusable where none is).
fn half_points(points: &[[f32; 3]], w: usize, h: usize) -> Vec<[f32; 3]> {
    let (w2, h2) = (w / 2, h / 2);
    (0..w2 * h2)
        .map(|k| {
            let (x, y) = (2 * (k % w2), 2 * (k / w2));
            let mut s = [0.0f32; 3];
            let mut n = 0.0f32;
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                let p = points[(y + dy) * w + x + dx];
                if usable(&p) {
                    (0..3).for_each(|c| s[c] += p[c]);
                    n += 1.0;
                }
            }
            if n > 0.0 {
                s.map(|v| v / n)
            } else {
                [f32::NAN; 3]
            }
        })
        .collect()
}

/// Intrinsics of the half-size image: pixel centres at integer coordinates, so a centre at
/// `c` moves to `(c + 0.5) / 2 - 0.5`.
fn half_intrinsics(k: &Intrinsics) -> Intrinsics {
    Intrinsics {
        fx: k.fx / 2.0,
        fy: k.fy / 2.0,
        cx: (k.cx + 0.5) / 2.0 - 0.5,
        cy: (k.cy + 0.5) / 2.0 - 0.5,
    }
}

/// The settings of [`align_pair`] and [`refine_chain`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignConfig {
    /// Pyramid levels (1 = the given resolution only); coarse levels widen the basin.
    pub levels: usize,
    /// Gauss-Newton iterations at most per level.
    pub iterations: usize,
    /// The least share of view i's usable points that must land inside view j for an
    /// alignment to count (below it the views barely overlap and the cost means little).
    pub min_overlap: f64,
    /// A level stops when a step's twist is shorter than this (radians, and the points' unit
    /// for its translation part).
    pub tolerance: f64,
    /// A pair whose fit leaves a mean residual above this multiple of the chain's median pair
    /// (and above one 8-bit grey level, 1/255) keeps the given poses' motion: one failed link
    /// (too much motion for the pyramid's basin) would otherwise corrupt every pair across it.
    pub max_cost_ratio: f64,
    /// Solve the finest level on half of view i's points, one colour of a checkerboard (the
    /// coarser levels already average every pixel).
    pub checkerboard_finest: bool,
}

impl Default for AlignConfig {
    /// 3 levels (112x84 -> 28x21), 20 iterations, 30% overlap, tolerance 1e-4, cost ratio 2,
    /// all chosen on the 7-Scenes recipe's `val` split (the training sequence's held-out
    /// tail): cost ratios 1.5 and 3 score within a few tenths of a degree; tolerance 1e-5
    /// scores the same (RTA@15 49.1, AUC@30 43.25 against 43.22) at 1.28x the alignment time,
    /// 3e-4 loses one pair of 336 (RTA@15 48.8) for 0.87x; the checkerboard at the finest
    /// level scores the same (RTA@15 52.7, rotation 3.19° against 3.20°) at 0.78x the time.
    fn default() -> Self {
        AlignConfig {
            levels: 3,
            iterations: 20,
            min_overlap: 0.3,
            tolerance: 1e-4,
            max_cost_ratio: 2.0,
            checkerboard_finest: true,
        }
    }
}

/// The outcome of one pair's alignment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairAlignment {
    /// Camera-i coordinates to camera-j coordinates.
    pub i_to_j: Isometry3<f64>,
    /// Mean absolute intensity residual at the finest level over the points that land in j.
    pub cost: f64,
    /// The share of view i's usable points that land inside view j.
    pub overlap: f64,
    /// Gauss-Newton steps taken, all levels together.
    pub steps: usize,
}

/// `exp` of a twist `(v, w)` (translation first): rotation `exp([w]x)`, translation `V v`
/// with the left Jacobian `V` of SO(3).
fn se3_exp(xi: &Vector6<f64>) -> Isometry3<f64> {
    let v = Vector3::new(xi[0], xi[1], xi[2]);
    let w = Vector3::new(xi[3], xi[4], xi[5]);
    let th = w.norm();
    let k = w.cross_matrix();
    let vmat = if th < 1e-9 {
        Matrix3::identity() + 0.5 * k
    } else {
        Matrix3::identity()
            + (1.0 - th.cos()) / (th * th) * k
            + (th - th.sin()) / (th * th * th) * k * k
    };
    let rot = Rotation3::new(w);
    Isometry3::from_parts(
        Translation3::from(vmat * v),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// One pyramid level of a pair as the solver reads it: view i's usable points (camera-i
/// frame, in f64 once) with their intensity in view i, and view j's intensity and gradients
/// interleaved per pixel, so a warped point costs one bilinear lookup, not three.
struct Level {
    points: Vec<([f64; 3], f64)>,
    /// How many of view i's point-map entries are usable: the overlap's denominator.
    usable: usize,
    tex: Vec<[f32; 3]>,
    width: usize,
    height: usize,
    k: Intrinsics,
}

/// A level before it is packed: what the next, coarser level is halved from.
struct LevelSource {
    points: Vec<[f32; 3]>,
    ref_img: GrayImage,
    img: GrayImage,
    k: Intrinsics,
}

impl LevelSource {
    /// The level as the solver reads it; `checkerboard` keeps view i's points on one colour
    /// of a checkerboard only (half of them, evenly spread).
    fn pack(&self, checkerboard: bool) -> Level {
        let (gx, gy) = self.img.gradients();
        let w = self.ref_img.width;
        let points: Vec<([f64; 3], f64)> = self
            .points
            .iter()
            .zip(&self.ref_img.data)
            .enumerate()
            .filter(|(i, _)| !checkerboard || (i % w + i / w).is_multiple_of(2))
            .map(|(_, x)| x)
            .filter(|(p, _)| usable(p))
            .map(|(p, r)| (p.map(f64::from), f64::from(*r)))
            .collect();
        let tex = (0..self.img.data.len())
            .map(|i| [self.img.data[i], gx.data[i], gy.data[i]])
            .collect();
        Level {
            usable: points.len(),
            points,
            tex,
            width: self.img.width,
            height: self.img.height,
            k: self.k,
        }
    }

    fn half(&self) -> LevelSource {
        let (w, h) = (self.ref_img.width, self.ref_img.height);
        LevelSource {
            points: half_points(&self.points, w, h),
            ref_img: self.ref_img.half(),
            img: self.img.half(),
            k: half_intrinsics(&self.k),
        }
    }
}

impl Level {
    /// Bilinear sample of view j's intensity and gradients at `(x, y)`, None outside the
    /// interpolable area `[0, W-1) x [0, H-1)`.
    fn sample(&self, x: f64, y: f64) -> Option<[f64; 3]> {
        // `x < W - 1` is `floor(x) + 1 < W` for x >= 0 (NaN fails every test), and there the
        // truncating cast is the floor: no call to `floor`, which the portable x86-64 build
        // makes a libm call (2% of an aligned run's time).
        let inside =
            x >= 0.0 && y >= 0.0 && x < self.width as f64 - 1.0 && y < self.height as f64 - 1.0;
        if !inside {
            return None;
        }
        let (x0, y0) = (x as usize, y as usize);
        let (ax, ay) = (x - x0 as f64, y - y0 as f64);
        let i = y0 * self.width + x0;
        let (p00, p10, p01, p11) = (
            self.tex[i],
            self.tex[i + 1],
            self.tex[i + self.width],
            self.tex[i + self.width + 1],
        );
        let mix = |c: usize| {
            f64::from(p00[c]) * (1.0 - ax) * (1.0 - ay)
                + f64::from(p10[c]) * ax * (1.0 - ay)
                + f64::from(p01[c]) * (1.0 - ax) * ay
                + f64::from(p11[c]) * ax * ay
        };
        Some([mix(0), mix(1), mix(2)])
    }

    /// Residuals `I_j(project(T x)) - I_i(x)` with their Jacobians in the twist of a left
    /// update of `T`, over the points that land inside view j, into the buffers (cleared
    /// first, reused across iterations).
    fn linearise(&self, t: &Isometry3<f64>, res: &mut Vec<f64>, jac: &mut Vec<Vector6<f64>>) {
        res.clear();
        jac.clear();
        // The rotation as a matrix once, not a quaternion product per point.
        let rot = t.rotation.to_rotation_matrix().into_inner();
        let tr = t.translation.vector;
        for (p, reference) in &self.points {
            let y = rot * Vector3::new(p[0], p[1], p[2]) + tr;
            if y.z <= 1e-6 {
                continue;
            }
            let (u, v) = (
                self.k.fx * y.x / y.z + self.k.cx,
                self.k.fy * y.y / y.z + self.k.cy,
            );
            let Some([val, gxv, gyv]) = self.sample(u, v) else {
                continue;
            };
            let r = val - reference;
            // d r / d y through the pinhole projection.
            let iz = 1.0 / y.z;
            let jp = Vector3::new(
                gxv * self.k.fx * iz,
                gyv * self.k.fy * iz,
                -(gxv * self.k.fx * y.x + gyv * self.k.fy * y.y) * iz * iz,
            );
            // y' = y + w x y + v: d r / d v = jp, d r / d w = y x jp.
            let jw = y.cross(&jp);
            jac.push(Vector6::new(jp.x, jp.y, jp.z, jw.x, jw.y, jw.z));
            res.push(r);
        }
    }
}

/// Median absolute deviation scaled to a Gaussian sigma (1.4826 MAD), for the Huber threshold.
fn robust_sigma(r: &[f64]) -> f64 {
    let mut a: Vec<f64> = r.iter().map(|x| x.abs()).collect();
    if a.is_empty() {
        return 0.0;
    }
    let mid = a.len() / 2;
    a.select_nth_unstable_by(mid, f64::total_cmp);
    1.4826 * a[mid]
}

/// The Huber-weighted (threshold `k`) Gauss-Newton system `(J^T W J, J^T W r)`; the
/// symmetric matrix is accumulated on its upper triangle (21 of 36 products per residual).
fn normal_equations(r: &[f64], j: &[Vector6<f64>], k: f64) -> (Matrix6<f64>, Vector6<f64>) {
    let mut upper = [0.0f64; 21];
    let mut b = Vector6::zeros();
    for (ri, ji) in r.iter().zip(j) {
        let wt = if ri.abs() <= k { 1.0 } else { k / ri.abs() };
        let wj = wt * ji;
        let mut n = 0;
        for row in 0..6 {
            for col in row..6 {
                upper[n] += wj[row] * ji[col];
                n += 1;
            }
        }
        b += *ri * wj;
    }
    let mut a = Matrix6::zeros();
    let mut n = 0;
    for row in 0..6 {
        for col in row..6 {
            a[(row, col)] = upper[n];
            a[(col, row)] = upper[n];
            n += 1;
        }
    }
    (a, b)
}

/// A pair's pyramid, finest level first: built once, then aligned from as many starts as
/// wanted ([`PairPyramid::align`]).
pub struct PairPyramid {
    levels: Vec<Level>,
}

impl PairPyramid {
    /// The pyramid of view i's point map (`H x W`, camera-i frame, row-major; non-finite or
    /// z <= 0 entries unused) and both images (`W x H`), with `k_j` view j's intrinsics at the
    /// images' resolution: `cfg.levels` levels, halving while both sides stay at least 8.
    pub fn new(
        points_i: &[[f32; 3]],
        img_i: &GrayImage,
        img_j: &GrayImage,
        k_j: &Intrinsics,
        cfg: &AlignConfig,
    ) -> Self {
        let (w, h) = (img_i.width, img_i.height);
        assert_eq!(
            points_i.len(),
            w * h,
            "align_pair: point map is not {w}x{h}"
        );
        assert_eq!(
            (img_j.width, img_j.height),
            (w, h),
            "align_pair: images differ in size"
        );
        let mut source = LevelSource {
            points: points_i.to_vec(),
            ref_img: img_i.clone(),
            img: img_j.clone(),
            k: *k_j,
        };
        let mut levels = vec![source.pack(cfg.checkerboard_finest)];
        while levels.len() < cfg.levels.max(1) {
            let (lw, lh) = (source.ref_img.width, source.ref_img.height);
            if lw < 16 || lh < 16 {
                break;
            }
            source = source.half();
            levels.push(source.pack(false));
        }
        PairPyramid { levels }
    }

    /// Aligns view j to view i from `init` (camera-i to camera-j): Gauss-Newton with Huber
    /// weights (threshold 1.345 robust sigmas), coarse to fine.
    pub fn align(&self, init: &Isometry3<f64>, cfg: &AlignConfig) -> PairAlignment {
        let (t, steps) = self.descend(init, self.levels.len(), 0, cfg);
        self.scored(t, 0, steps)
    }

    /// Aligns from several starts and returns the index and fit of the best: every start
    /// runs down to the second-finest level, where the better fit (lower mean residual among
    /// those reaching `min_overlap`, else the lower residual) is chosen, and only that one is
    /// refined at the finest level, which holds three quarters of the pixels. With one level
    /// every start is refined at it.
    pub fn align_best(
        &self,
        starts: &[Isometry3<f64>],
        cfg: &AlignConfig,
    ) -> (usize, PairAlignment) {
        assert!(!starts.is_empty(), "align_best: no start");
        let pick = self.levels.len().min(2) - 1;
        let fits: Vec<PairAlignment> = starts
            .iter()
            .map(|s| {
                let (t, steps) = self.descend(s, self.levels.len(), pick, cfg);
                self.scored(t, pick, steps)
            })
            .collect();
        let ok = |p: &PairAlignment| p.overlap >= cfg.min_overlap && p.cost.is_finite();
        let key = |p: &PairAlignment| (!ok(p), p.cost);
        let best = (0..fits.len())
            .min_by(|&x, &y| {
                let (kx, ky) = (key(&fits[x]), key(&fits[y]));
                kx.0.cmp(&ky.0).then(kx.1.total_cmp(&ky.1))
            })
            .expect("one start at least");
        if pick == 0 {
            return (best, fits[best]);
        }
        let (t, steps) = self.descend(&fits[best].i_to_j, pick, 0, cfg);
        (best, self.scored(t, 0, fits[best].steps + steps))
    }

    /// Gauss-Newton from `init` over levels `below` (exclusive, coarsest first) down to `to`.
    fn descend(
        &self,
        init: &Isometry3<f64>,
        below: usize,
        to: usize,
        cfg: &AlignConfig,
    ) -> (Isometry3<f64>, usize) {
        let mut t = *init;
        let mut steps = 0;
        let (mut r, mut j) = (Vec::new(), Vec::new());
        for level in self.levels[to..below].iter().rev() {
            for _ in 0..cfg.iterations {
                level.linearise(&t, &mut r, &mut j);
                if r.len() < 12 {
                    break;
                }
                let k = (1.345 * robust_sigma(&r)).max(1e-6);
                let (mut a, b) = normal_equations(&r, &j, k);
                a += Matrix6::identity() * 1e-9 * a.trace().max(1e-12);
                let Some(dx) = a.lu().solve(&(-b)) else {
                    break;
                };
                if !dx.iter().all(|v| v.is_finite()) {
                    break;
                }
                t = se3_exp(&dx) * t;
                steps += 1;
                if dx.norm() < cfg.tolerance {
                    break;
                }
            }
        }
        (t, steps)
    }

    /// The fit `t` with its mean absolute residual and overlap at `level`.
    fn scored(&self, t: Isometry3<f64>, level: usize, steps: usize) -> PairAlignment {
        let (mut r, mut j) = (Vec::new(), Vec::new());
        let at = &self.levels[level];
        at.linearise(&t, &mut r, &mut j);
        let n = at.usable;
        let cost = if r.is_empty() {
            f64::INFINITY
        } else {
            r.iter().map(|x| x.abs()).sum::<f64>() / r.len() as f64
        };
        let overlap = if n == 0 {
            0.0
        } else {
            r.len() as f64 / n as f64
        };
        PairAlignment {
            i_to_j: t,
            cost,
            overlap,
            steps,
        }
    }
}

/// Aligns view j to view i from `init`: [`PairPyramid::new`], then [`PairPyramid::align`].
pub fn align_pair(
    points_i: &[[f32; 3]],
    img_i: &GrayImage,
    img_j: &GrayImage,
    k_j: &Intrinsics,
    init: &Isometry3<f64>,
    cfg: &AlignConfig,
) -> PairAlignment {
    PairPyramid::new(points_i, img_i, img_j, k_j, cfg).align(init, cfg)
}

/// What [`refine_chain`] did with one consecutive pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PairOutcome {
    /// Aligned from the given poses' relative motion.
    FromPoses,
    /// Aligned from no motion (it fit better than the start from the given poses).
    FromIdentity,
    /// Neither start reached the overlap, or the fit's residual was far above the chain's
    /// median: the given poses' relative motion is kept.
    Kept,
    /// Failed from both starts, then aligned from a neighbouring link's motion.
    FromNeighbour,
}

/// A view of [`refine_chain`]: its point map (camera frame), image and intrinsics, all at one
/// resolution, and the pose it starts from.
pub struct ChainView<'a> {
    pub points: &'a [[f32; 3]],
    pub image: &'a GrayImage,
    pub intrinsics: Intrinsics,
    pub pose: CamToWorld,
}

/// Refines the poses of a sequence of views whose consecutive members overlap (a video, or
/// photos taken in order): each pair (k-1, k) is aligned from two starts, the given poses'
/// relative motion and no motion ([`PairPyramid::align_best`]: the better start at the
/// second-finest level goes on to the finest), and the fit, when it reaches `min_overlap` and
/// its [`PairAlignment::cost`] is not above `max_cost_ratio` times the chain's median, replaces
/// the relative motion. A pair that fails from both starts is aligned again from the motions
/// of its aligned neighbours (a steadily moving camera), under the same checks, in rounds
/// while a round aligns a pair, and otherwise keeps the given motion. The chain is composed
/// from view 0, whose pose is kept. Pairs run in parallel. Returns the camera-to-world poses
/// and what happened to each pair.
pub fn refine_chain(
    views: &[ChainView<'_>],
    cfg: &AlignConfig,
) -> (Vec<CamToWorld>, Vec<PairOutcome>) {
    let fits = align_pairs(views, cfg);
    let mut costs: Vec<f64> = fits
        .iter()
        .map(|f| f.cost)
        .filter(|c| c.is_finite())
        .collect();
    costs.sort_by(f64::total_cmp);
    let med = costs.get(costs.len() / 2).copied().unwrap_or(f64::NAN);
    let limit = cfg.max_cost_ratio * med.max(1.0 / 255.0);
    let mut rel: Vec<(Isometry3<f64>, PairOutcome)> = fits
        .into_iter()
        .map(|f| {
            if passes(f.cost, limit) {
                (f.motion, f.outcome)
            } else {
                (f.given, PairOutcome::Kept)
            }
        })
        .collect();
    retry_from_neighbours(views, cfg, limit, &mut rel);
    let Some(first) = views.first() else {
        return (Vec::new(), Vec::new());
    };
    let mut c2w = vec![first.pose.to_isometry()];
    for (t, _) in &rel {
        // world <- camera k-1 <- camera k.
        let next = c2w.last().unwrap() * t.inverse();
        c2w.push(next);
    }
    // View 0 bit for bit (the quaternion round trip would move it by an ulp).
    let poses = std::iter::once(first.pose)
        .chain(c2w.iter().skip(1).map(CamToWorld::from_isometry))
        .collect();
    (poses, rel.into_iter().map(|(_, o)| o).collect())
}

/// The first alignment of a [`refine_chain`] pair (k-1, k), before the cost check.
struct PairFit {
    /// Camera k-1 to camera k: the fit, or `given` when it did not reach `min_overlap`.
    motion: Isometry3<f64>,
    outcome: PairOutcome,
    /// The fit's cost; NaN when `motion` is `given`.
    cost: f64,
    /// The given poses' relative motion.
    given: Isometry3<f64>,
}

/// Every consecutive pair aligned from the given poses' relative motion and from no motion
/// (one pyramid, both starts; the better one at the second-finest level is the one refined at
/// the finest), in parallel.
fn align_pairs(views: &[ChainView<'_>], cfg: &AlignConfig) -> Vec<PairFit> {
    (1..views.len())
        .into_par_iter()
        .map(|k| {
            let (a, b) = (&views[k - 1], &views[k]);
            let given = b.pose.to_isometry().inverse() * a.pose.to_isometry();
            let pyramid = PairPyramid::new(a.points, a.image, b.image, &b.intrinsics, cfg);
            let (best, fit) = pyramid.align_best(&[given, Isometry3::identity()], cfg);
            if fit.overlap >= cfg.min_overlap && fit.cost.is_finite() {
                let outcome = if best == 0 {
                    PairOutcome::FromPoses
                } else {
                    PairOutcome::FromIdentity
                };
                PairFit {
                    motion: fit.i_to_j,
                    outcome,
                    cost: fit.cost,
                    given,
                }
            } else {
                PairFit {
                    motion: given,
                    outcome: PairOutcome::Kept,
                    cost: f64::NAN,
                    given,
                }
            }
        })
        .collect()
}

/// A fit's cost within the chain's limit (`max_cost_ratio` times the median).
fn passes(cost: f64, limit: f64) -> bool {
    cost.is_finite() && cost <= limit
}

/// Failed links of `rel` (pair k is views k, k+1) aligned again from the motions of their
/// aligned neighbours: a camera moving steadily makes a motion too large for the pyramid's
/// basin from no motion (or from the head's) close to the motion next to it. Repeated while a
/// round aligns a link, so a run of failed links fills in from its ends; a link is tried again
/// only when a neighbour was aligned in the round before (from the same starts it would fail
/// the same way).
fn retry_from_neighbours(
    views: &[ChainView<'_>],
    cfg: &AlignConfig,
    limit: f64,
    rel: &mut [(Isometry3<f64>, PairOutcome)],
) {
    let mut fresh: Vec<bool> = rel.iter().map(|(_, o)| *o != PairOutcome::Kept).collect();
    loop {
        let retried: Vec<Option<(Isometry3<f64>, PairOutcome)>> = (0..rel.len())
            .into_par_iter()
            .map(|k| {
                if rel[k].1 != PairOutcome::Kept {
                    return None;
                }
                let near = [k.checked_sub(1), Some(k + 1)]
                    .into_iter()
                    .flatten()
                    .filter(|&n| n < rel.len());
                if !near.clone().any(|n| fresh[n]) {
                    return None;
                }
                let starts: Vec<Isometry3<f64>> = near
                    .filter(|&n| rel[n].1 != PairOutcome::Kept)
                    .map(|n| rel[n].0)
                    .collect();
                let (a, b) = (&views[k], &views[k + 1]);
                let pyramid = PairPyramid::new(a.points, a.image, b.image, &b.intrinsics, cfg);
                let (_, fit) = pyramid.align_best(&starts, cfg);
                (fit.overlap >= cfg.min_overlap && passes(fit.cost, limit))
                    .then_some((fit.i_to_j, PairOutcome::FromNeighbour))
            })
            .collect();
        if retried.iter().all(Option::is_none) {
            return;
        }
        fresh = retried.iter().map(Option::is_some).collect();
        for (r, n) in rel.iter_mut().zip(retried) {
            if let Some(n) = n {
                *r = n;
            }
        }
    }
}

/// A synthetic scene for tests and benches: the plane `z = 2 + 0.3 x` of the world frame with
/// a smooth texture, ray-cast by a pinhole camera `k` (`w x h`) at `c2w`. Returns the image
/// the camera sees and its point map (camera frame).
pub fn textured_plane(
    c2w: &Isometry3<f64>,
    k: &Intrinsics,
    w: usize,
    h: usize,
) -> (GrayImage, Vec<[f32; 3]>) {
    let tex = |x: f64, y: f64| {
        0.5 + 0.2 * (7.0 * x).sin() * (5.0 * y).cos() + 0.15 * (3.0 * x + 11.0 * y).sin()
    };
    let mut img = vec![0.0f32; w * h];
    let mut pts = vec![[0.0f32; 3]; w * h];
    for v in 0..h {
        for u in 0..w {
            let d = Vector3::new((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy, 1.0);
            let o = c2w.translation.vector;
            let dw = c2w.rotation * d;
            // o + s dw on z = 2 + 0.3 x.
            let s = (2.0 + 0.3 * o.x - o.z) / (dw.z - 0.3 * dw.x);
            let pw = o + s * dw;
            img[v * w + u] = tex(pw.x, pw.y) as f32;
            let pc = s * d;
            pts[v * w + u] = [pc.x as f32, pc.y as f32, pc.z as f32];
        }
    }
    (
        GrayImage {
            width: w,
            height: h,
            data: img,
        },
        pts,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Chain views of rendered `(image, points)` pairs, all starting from `pose`.
    fn chain(
        renders: &[(GrayImage, Vec<[f32; 3]>)],
        k: Intrinsics,
        pose: CamToWorld,
    ) -> Vec<ChainView<'_>> {
        renders
            .iter()
            .map(|(img, pts)| ChainView {
                points: pts,
                image: img,
                intrinsics: k,
                pose,
            })
            .collect()
    }

    fn k64() -> Intrinsics {
        Intrinsics {
            fx: 60.0,
            fy: 60.0,
            cx: 31.5,
            cy: 23.5,
        }
    }

    #[test]
    fn a_known_motion_is_recovered_from_no_motion() {
        let k = k64();
        let motion = se3_exp(&Vector6::new(0.05, -0.03, 0.02, 0.01, 0.03, -0.02)); // cam1 -> world
        let (img0, pts0) = textured_plane(&Isometry3::identity(), &k, 64, 48);
        let (img1, _) = textured_plane(&motion, &k, 64, 48);
        let out = align_pair(
            &pts0,
            &img0,
            &img1,
            &k,
            &Isometry3::identity(),
            &AlignConfig::default(),
        );
        let truth = motion.inverse(); // camera-0 (world) coordinates to camera-1.
        let d = out.i_to_j * truth.inverse();
        assert!(
            d.rotation.angle().to_degrees() < 0.05,
            "rotation error {}°",
            d.rotation.angle().to_degrees()
        );
        assert!(
            d.translation.vector.norm() < 2e-3,
            "translation error {}",
            d.translation.vector.norm()
        );
        assert!(out.overlap > 0.8 && out.cost < 2e-3, "{out:?}");
        // The start was ~2° and 6 cm away: the fit moved it.
        let start = truth.inverse();
        assert!(start.rotation.angle().to_degrees() > 1.5);
    }

    #[test]
    fn the_best_start_at_the_second_finest_level_is_the_one_refined() {
        let k = k64();
        let motion = se3_exp(&Vector6::new(0.05, -0.03, 0.02, 0.01, 0.03, -0.02)); // cam1 -> world
        let (img0, pts0) = textured_plane(&Isometry3::identity(), &k, 64, 48);
        let (img1, _) = textured_plane(&motion, &k, 64, 48);
        let cfg = AlignConfig::default();
        let pyramid = PairPyramid::new(&pts0, &img0, &img1, &k, &cfg);
        // A start 25° away from the truth, outside the pyramid's basin, then no motion.
        let far = se3_exp(&Vector6::new(0.0, 0.0, 0.0, 0.0, 0.45, 0.0));
        let (best, fit) = pyramid.align_best(&[far, Isometry3::identity()], &cfg);
        assert_eq!(best, 1, "{fit:?}");
        let d = fit.i_to_j * motion;
        assert!(d.rotation.angle().to_degrees() < 0.05, "{fit:?}");
        assert!(d.translation.vector.norm() < 2e-3, "{fit:?}");
        // One start: the same fit as aligning from it (the split at the second-finest level
        // does not change the path).
        let (only, one) = pyramid.align_best(&[Isometry3::identity()], &cfg);
        assert_eq!(only, 0);
        assert_eq!(one, pyramid.align(&Isometry3::identity(), &cfg));
    }

    #[test]
    fn a_chain_keeps_view_0_and_composes_in_camera_to_world() {
        let k = k64();
        let m1 = se3_exp(&Vector6::new(0.04, 0.0, 0.0, 0.0, 0.02, 0.0));
        let m2 = m1 * se3_exp(&Vector6::new(0.04, 0.01, 0.0, 0.0, 0.02, 0.01));
        let renders: Vec<_> = [Isometry3::identity(), m1, m2]
            .iter()
            .map(|m| textured_plane(m, &k, 64, 48))
            .collect();
        // A start pose for view 0 that is not the identity: the chain must carry it.
        let p0 = CamToWorld {
            rotation: *Rotation3::from_euler_angles(0.1, -0.2, 0.3).matrix(),
            translation: Vector3::new(1.0, 2.0, 3.0),
        };
        let start = CamToWorld {
            rotation: p0.rotation,
            translation: p0.translation,
        };
        let views = chain(&renders, k, start);
        let (poses, outcomes) = refine_chain(&views, &AlignConfig::default());
        assert_eq!(poses.len(), 3);
        assert_eq!(poses[0], p0);
        assert!(
            outcomes.iter().all(|o| *o != PairOutcome::Kept),
            "{outcomes:?}"
        );
        for (p, m) in poses.iter().zip([Isometry3::identity(), m1, m2]) {
            // The truth in view 0's gauge: world' = p0 * m.
            let r = p0.rotation * m.rotation.to_rotation_matrix().matrix();
            let t = p0.rotation * m.translation.vector + p0.translation;
            let dr = Rotation3::from_matrix_unchecked(p.rotation.transpose() * r).angle();
            assert!(
                dr.to_degrees() < 0.1,
                "rotation off by {}°",
                dr.to_degrees()
            );
            assert!(
                (p.translation - t).norm() < 3e-3,
                "translation off by {}",
                (p.translation - t).norm()
            );
        }
    }

    #[test]
    fn a_link_whose_fit_fails_keeps_the_given_motion_and_the_others_are_aligned() {
        let k = k64();
        let step = se3_exp(&Vector6::new(0.03, 0.0, 0.0, 0.0, 0.015, 0.0));
        let mut ms = vec![Isometry3::identity()];
        for _ in 0..4 {
            ms.push(ms.last().unwrap() * step);
        }
        let mut renders: Vec<_> = ms.iter().map(|m| textured_plane(m, &k, 64, 48)).collect();
        // The last view's image is another scene (the texture inverted): no motion explains it.
        renders[4].0.data.iter_mut().for_each(|v| *v = 1.0 - *v);
        let given = CamToWorld {
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
        };
        let views = chain(&renders, k, given);
        let (poses, outcomes) = refine_chain(&views, &AlignConfig::default());
        assert_eq!(outcomes[3], PairOutcome::Kept, "{outcomes:?}");
        assert!(
            outcomes[..3].iter().all(|o| *o != PairOutcome::Kept),
            "{outcomes:?}"
        );
        // The failed link keeps the given (zero) motion: view 4 sits where view 3 is.
        assert!((poses[4].translation - poses[3].translation).norm() < 1e-9);
        assert!((poses[3].translation - ms[3].translation.vector).norm() < 3e-3);
        // Without the check the failed fit would be taken.
        let lax = AlignConfig {
            max_cost_ratio: f64::INFINITY,
            ..AlignConfig::default()
        };
        let (_, outcomes) = refine_chain(&views, &lax);
        assert_ne!(outcomes[3], PairOutcome::Kept, "{outcomes:?}");
    }

    #[test]
    fn a_failed_link_is_aligned_again_from_its_neighbours_motion() {
        let k = k64();
        // A steady motion too large to be found from no motion: 0.8 to the side at a depth
        // of 2-3, about 20 of the 64 pixels.
        let step = se3_exp(&Vector6::new(0.8, 0.0, 0.0, 0.0, 0.0, 0.0));
        let mut ms = vec![Isometry3::identity()];
        for _ in 0..7 {
            ms.push(ms.last().unwrap() * step);
        }
        let renders: Vec<_> = ms.iter().map(|m| textured_plane(m, &k, 64, 48)).collect();
        // The given poses are right except views 3 and 4, which sit at view 2's: links 2-4
        // start from a wrong motion (none, none, three steps). Links 2 and 4 are aligned from
        // links 1 and 5 in a first round, link 3 from them in a second.
        let mut given: Vec<CamToWorld> = ms.iter().map(CamToWorld::from_isometry).collect();
        given[3] = given[2];
        given[4] = given[2];
        let views: Vec<ChainView> = renders
            .iter()
            .zip(&given)
            .map(|((img, pts), p)| ChainView {
                points: pts,
                image: img,
                intrinsics: k,
                pose: *p,
            })
            .collect();
        let (poses, outcomes) = refine_chain(&views, &AlignConfig::default());
        assert_eq!(
            outcomes,
            vec![
                PairOutcome::FromPoses,
                PairOutcome::FromPoses,
                PairOutcome::FromNeighbour,
                PairOutcome::FromNeighbour,
                PairOutcome::FromNeighbour,
                PairOutcome::FromPoses,
                PairOutcome::FromPoses
            ]
        );
        for (p, m) in poses.iter().zip(&ms) {
            let d = (p.translation - m.translation.vector).norm();
            assert!(d < 5e-3, "translation off by {d} (a step is 0.8)");
        }
    }

    #[test]
    fn views_that_do_not_overlap_keep_the_given_motion() {
        let k = k64();
        let (img0, pts0) = textured_plane(&Isometry3::identity(), &k, 64, 48);
        // The second camera looks away (90° about y): nothing of view 0 lands in it.
        let away = se3_exp(&Vector6::new(
            0.0,
            0.0,
            0.0,
            0.0,
            std::f64::consts::FRAC_PI_2,
            0.0,
        ));
        let (img1, pts1) = textured_plane(&Isometry3::identity(), &k, 64, 48);
        let _ = pts1;
        let views = [
            ChainView {
                points: &pts0,
                image: &img0,
                intrinsics: k,
                pose: CamToWorld::from_isometry(&Isometry3::identity()),
            },
            ChainView {
                points: &pts0,
                image: &img1,
                intrinsics: k,
                pose: CamToWorld::from_isometry(&away),
            },
        ];
        let cfg = AlignConfig {
            min_overlap: 1.01, // no alignment can reach it
            ..AlignConfig::default()
        };
        let (poses, outcomes) = refine_chain(&views, &cfg);
        assert_eq!(outcomes, vec![PairOutcome::Kept]);
        let dr = Rotation3::from_matrix_unchecked(
            poses[1].rotation.transpose() * away.rotation.to_rotation_matrix().matrix(),
        )
        .angle();
        assert!(dr < 1e-9 && (poses[1].translation - away.translation.vector).norm() < 1e-9);
    }
}
