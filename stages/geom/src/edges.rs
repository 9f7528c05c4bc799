//! Edge masks of depth, normal and point maps (pi3 `utils/geometry.py`), one view at a time.
//!
//! Every image is a flat row-major `(H, W)` buffer (`index = row * w + col`); point and normal
//! maps are `(H, W, 3)` as `[f32; 3]` per pixel, in the camera frame (x right, y down, z
//! forward). Callers loop over views. Every function asserts that the buffers it is given have
//! `h * w` elements (a caller bug, not a data condition) and that window sizes `k` are odd.
//!
//! The arithmetic is f32 throughout, in the reference's operation order where it matters, so that
//! the boolean outputs match the float32 reference bit for bit on data away from thresholds.

/// The reference's default depth relative tolerance for edge filtering.
pub const DEFAULT_DEPTH_RTOL: f32 = 0.03;
/// The reference's default normal tolerance for edge filtering, in degrees.
pub const DEFAULT_NORMAL_TOL_DEG: f32 = 5.0;
/// The reference's default window size.
pub const DEFAULT_KERNEL: usize = 3;
/// The confidence threshold of the inference scripts' point filter (on `sigmoid(logit)`).
pub const DEFAULT_CONF_THRESHOLD: f32 = 0.1;

/// Normalization epsilon of the normal computations: `v / (|v| + 1e-12)`.
const NORMAL_EPS: f32 = 1e-12;

fn check_len(what: &str, len: usize, h: usize, w: usize) {
    assert_eq!(
        len,
        h * w,
        "{what}: buffer has {len} elements, expected h * w = {h} * {w}"
    );
}

fn check_kernel(k: usize) {
    // An even window has no centre; the reference's pooling would change the output size.
    assert!(k % 2 == 1, "kernel size must be odd, got {k}");
}

/// Max that lets a NaN win, as torch's `max_pool2d` does; so a NaN anywhere in the window makes
/// the pooled value NaN.
#[inline]
fn nan_max(a: f32, b: f32) -> f32 {
    if a > b || a.is_nan() {
        a
    } else {
        b
    }
}

/// Min counterpart of [`nan_max`].
#[inline]
fn nan_min(a: f32, b: f32) -> f32 {
    if a < b || a.is_nan() {
        a
    } else {
        b
    }
}

/// torch's `nan_to_num`: NaN -> 0, +inf -> `f32::MAX`, -inf -> `f32::MIN`.
#[inline]
fn nan_to_num(x: f32) -> f32 {
    if x.is_nan() {
        0.0
    } else if x == f32::INFINITY {
        f32::MAX
    } else if x == f32::NEG_INFINITY {
        f32::MIN
    } else {
        x
    }
}

/// Separable `k x k` pooling with the window clipped at the border (torch `max_pool2d` with
/// `padding = k // 2`, whose padding never wins). `op` must be associative and commutative.
/// Rows then columns: `2k` operations per pixel instead of `k * k`.
fn pool_clipped(src: &[f32], h: usize, w: usize, k: usize, op: fn(f32, f32) -> f32) -> Vec<f32> {
    let r = k / 2;
    let mut tmp = vec![0.0f32; h * w];
    for row in 0..h {
        let line = &src[row * w..(row + 1) * w];
        for c in 0..w {
            let lo = c.saturating_sub(r);
            let hi = (c + r).min(w - 1);
            let mut acc = line[lo];
            for &v in &line[lo + 1..=hi] {
                acc = op(acc, v);
            }
            tmp[row * w + c] = acc;
        }
    }
    let mut out = vec![0.0f32; h * w];
    for row in 0..h {
        let lo = row.saturating_sub(r);
        let hi = (row + r).min(h - 1);
        let dst = &mut out[row * w..(row + 1) * w];
        dst.copy_from_slice(&tmp[lo * w..(lo + 1) * w]);
        for rr in lo + 1..=hi {
            for (d, &v) in dst.iter_mut().zip(&tmp[rr * w..(rr + 1) * w]) {
                *d = op(*d, v);
            }
        }
    }
    out
}

/// Depth-discontinuity mask of one depth map.
///
/// For each pixel p, over the `k x k` window centred on p and clipped at the border, counting
/// only pixels with `mask` true (all when `mask` is `None`; the centre too counts only if valid):
///
/// - `diff = max(depth) - min(depth)`; with a mask and no valid pixel in the window, `-inf`;
///   a NaN depth among the counted pixels makes `diff` NaN, as in torch's pooling;
/// - `r = nan_to_num(diff / depth[p])` (NaN -> 0, +inf -> largest f32, -inf -> most negative);
/// - `edge = (atol given and diff > atol) or (rtol given and r > rtol)`.
///
/// The result is deliberately **not** ANDed with `mask`: a zero-depth pixel with valid
/// neighbours has `r = +inf` and is an edge even where it is itself masked out. `depth` is in
/// any unit (`atol` shares it); `rtol` is unitless. Panics if a buffer is not `h * w` long or
/// `k` is even.
pub fn depth_edge(
    depth: &[f32],
    h: usize,
    w: usize,
    atol: Option<f32>,
    rtol: Option<f32>,
    k: usize,
    mask: Option<&[bool]>,
) -> Vec<bool> {
    check_len("depth_edge depth", depth.len(), h, w);
    check_kernel(k);
    if let Some(m) = mask {
        check_len("depth_edge mask", m.len(), h, w);
    }
    if h == 0 || w == 0 {
        return Vec::new();
    }
    // Masked-out pixels become the identity of each reduction, as the reference's -inf fill does.
    let (hi, lo) = match mask {
        None => (
            pool_clipped(depth, h, w, k, nan_max),
            pool_clipped(depth, h, w, k, nan_min),
        ),
        Some(m) => {
            let fill = |v: f32| -> Vec<f32> {
                depth
                    .iter()
                    .zip(m)
                    .map(|(&d, &ok)| if ok { d } else { v })
                    .collect()
            };
            (
                pool_clipped(&fill(f32::NEG_INFINITY), h, w, k, nan_max),
                pool_clipped(&fill(f32::INFINITY), h, w, k, nan_min),
            )
        }
    };
    depth
        .iter()
        .zip(hi.iter().zip(&lo))
        .map(|(&d, (&mx, &mn))| {
            let diff = mx - mn;
            atol.is_some_and(|a| diff > a) || rtol.is_some_and(|r| nan_to_num(diff / d) > r)
        })
        .collect()
}

#[inline]
fn sub3(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
fn cross3(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline]
fn dot3(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// `v / (|v| + 1e-12)` with NaN -> 0 (and +-inf -> +-`f32::MAX`), as the reference normalizes.
#[inline]
fn normalize_eps(v: [f32; 3]) -> [f32; 3] {
    let n = dot3(v, v).sqrt() + NORMAL_EPS;
    [
        nan_to_num(v[0] / n),
        nan_to_num(v[1] / n),
        nan_to_num(v[2] / n),
    ]
}

#[inline]
fn finite3(p: &[f32; 3]) -> bool {
    p.iter().all(|x| x.is_finite())
}

/// Per-pixel unit normals of one point map, from its four axis neighbours.
///
/// `valid = mask (all true if None) and all three coordinates finite`; pixels outside the image
/// are invalid. With centre c and the differences `up = p[r-1,c] - c`, `left = p[r,c-1] - c`,
/// `down = p[r+1,c] - c`, `right = p[r,c+1] - c`, the candidates are
/// `up x left`, `left x down`, `down x right`, `right x up`, each normalized as
/// `v / (|v| + 1e-12)`; a candidate is usable when the centre and both its neighbours are valid.
/// The normal is the normalized sum of the usable candidates (NaN -> 0), and `normal_mask` says
/// whether there was at least one; elsewhere the normal is exactly 0.
///
/// With y down and z forward this orientation makes normals of visible surfaces point back at the
/// camera (negative z). Returns `(normals, normal_mask)`, both `h * w` long. Panics if a buffer
/// is not `h * w` long.
pub fn points_to_normals(
    points: &[[f32; 3]],
    h: usize,
    w: usize,
    mask: Option<&[bool]>,
) -> (Vec<[f32; 3]>, Vec<bool>) {
    check_len("points_to_normals points", points.len(), h, w);
    if let Some(m) = mask {
        check_len("points_to_normals mask", m.len(), h, w);
    }
    let valid: Vec<bool> = match mask {
        Some(m) => points
            .iter()
            .zip(m)
            .map(|(p, &ok)| ok && finite3(p))
            .collect(),
        None => points.iter().map(finite3).collect(),
    };
    let mut normals = vec![[0.0f32; 3]; h * w];
    let mut normal_mask = vec![false; h * w];
    for r in 0..h {
        for c in 0..w {
            let i = r * w + c;
            // Every candidate needs a valid centre, so an invalid one keeps the zero normal.
            if !valid[i] {
                continue;
            }
            let p = points[i];
            let offset = |ok: bool, j: usize| (ok && valid[j]).then(|| sub3(points[j], p));
            let up = offset(r > 0, i.wrapping_sub(w));
            let left = offset(c > 0, i.wrapping_sub(1));
            let down = offset(r + 1 < h, i + w);
            let right = offset(c + 1 < w, i + 1);
            let mut sum = [0.0f32; 3];
            let mut any = false;
            for pair in [(up, left), (left, down), (down, right), (right, up)] {
                if let (Some(a), Some(b)) = pair {
                    let n = normalize_eps(cross3(a, b));
                    sum = [sum[0] + n[0], sum[1] + n[1], sum[2] + n[2]];
                    any = true;
                }
            }
            if any {
                normals[i] = normalize_eps(sum);
                normal_mask[i] = true;
            }
        }
    }
    (normals, normal_mask)
}

/// Normal-discontinuity mask of one normal map.
///
/// - The normals are normalized again, `n / (|n| + 1e-12)` with NaN -> 0; `valid = mask (all
///   true if None) and the given normal finite`.
/// - Normals and validity are padded by `k // 2` with edge replication.
/// - `angle(p) = max over the k x k window around p (centre included) of
///   acos(clamp(n_p . n_q, -1, 1))`, where invalid neighbours q contribute 0.
/// - That angle map is max-pooled again over `k x k`, clipped at the border, so edges spread by
///   `k // 2`.
/// - `edge = pooled angle > radians(tol_deg) and valid(p)`.
///
/// A pixel whose own normal is zero is at 90 degrees to every valid neighbour; after the second
/// pooling this marks valid pixels near holes as edges, as in the reference.
///
/// acos is monotone, so the window maximum of the angle is taken as acos of the window minimum
/// of the clamped dot product: one acos per pixel instead of `k * k`. Panics if a buffer is not
/// `h * w` long or `k` is even.
pub fn normal_edge(
    normals: &[[f32; 3]],
    h: usize,
    w: usize,
    tol_deg: f32,
    k: usize,
    mask: Option<&[bool]>,
) -> Vec<bool> {
    check_len("normal_edge normals", normals.len(), h, w);
    check_kernel(k);
    if let Some(m) = mask {
        check_len("normal_edge mask", m.len(), h, w);
    }
    if h == 0 || w == 0 {
        return Vec::new();
    }
    let unit: Vec<[f32; 3]> = normals.iter().map(|&n| normalize_eps(n)).collect();
    let valid: Vec<bool> = match mask {
        Some(m) => normals
            .iter()
            .zip(m)
            .map(|(n, &ok)| ok && finite3(n))
            .collect(),
        None => normals.iter().map(finite3).collect(),
    };
    // Replication padding is a clamp of the neighbour index into the image; tabulated once so
    // the inner loop only gathers. Padded index j maps to image index clamp(j - k/2).
    let rad = k / 2;
    let clamp_table = |n: usize| -> Vec<usize> {
        (0..n + 2 * rad)
            .map(|j| j.saturating_sub(rad).min(n - 1))
            .collect()
    };
    let rows = clamp_table(h);
    let cols = clamp_table(w);
    let mut angle = vec![0.0f32; h * w];
    for r in 0..h {
        for c in 0..w {
            let np = unit[r * w + c];
            // An invalid neighbour contributes angle 0, i.e. a dot product of 1.
            let mut min_dot = 1.0f32;
            for &rr in &rows[r..r + k] {
                let base = rr * w;
                for &cc in &cols[c..c + k] {
                    let q = base + cc;
                    if valid[q] {
                        min_dot = min_dot.min(dot3(np, unit[q]));
                    }
                }
            }
            angle[r * w + c] = min_dot.clamp(-1.0, 1.0).acos();
        }
    }
    let pooled = pool_clipped(&angle, h, w, k, f32::max);
    // The reference compares a float32 map with a Python float: the threshold is rounded to f32.
    let tol = f64::from(tol_deg).to_radians() as f32;
    pooled
        .iter()
        .zip(&valid)
        .map(|(&a, &ok)| ok && a > tol)
        .collect()
}

/// Pixels that are both depth edges and normal edges of one point map.
///
/// - `depth` defaults to the z channel of `points`.
/// - `valid = all coordinates finite and depth finite and depth > 0 and mask (if given)`.
/// - depth edges: `depth_edge(depth, rtol, k, mask = valid) and valid`;
/// - normal edges: `(n, nm) = points_to_normals(points, valid)`, then
///   `normal_edge(n, normal_tol_deg, k, mask = nm)`;
/// - result: depth edges and normal edges.
///
/// The reference defaults are [`DEFAULT_DEPTH_RTOL`], [`DEFAULT_NORMAL_TOL_DEG`] and
/// [`DEFAULT_KERNEL`]. Panics if a buffer is not `h * w` long or `k` is even.
#[allow(clippy::too_many_arguments)]
pub fn depth_normal_edge(
    points: &[[f32; 3]],
    depth: Option<&[f32]>,
    h: usize,
    w: usize,
    rtol: f32,
    normal_tol_deg: f32,
    k: usize,
    mask: Option<&[bool]>,
) -> Vec<bool> {
    check_len("depth_normal_edge points", points.len(), h, w);
    if let Some(m) = mask {
        check_len("depth_normal_edge mask", m.len(), h, w);
    }
    let z: Vec<f32>;
    let depth = match depth {
        Some(d) => {
            check_len("depth_normal_edge depth", d.len(), h, w);
            d
        }
        None => {
            z = points.iter().map(|p| p[2]).collect();
            &z
        }
    };
    let valid: Vec<bool> = (0..h * w)
        .map(|i| {
            finite3(&points[i])
                && depth[i].is_finite()
                && depth[i] > 0.0
                && mask.is_none_or(|m| m[i])
        })
        .collect();
    let de = depth_edge(depth, h, w, None, Some(rtol), k, Some(&valid));
    let (n, nm) = points_to_normals(points, h, w, Some(&valid));
    let ne = normal_edge(&n, h, w, normal_tol_deg, k, Some(&nm));
    de.iter()
        .zip(&ne)
        .zip(&valid)
        .map(|((&d, &e), &ok)| d && ok && e)
        .collect()
}

/// `sigmoid(x) = 1 / (1 + exp(-x))` in f32, as torch evaluates it.
#[inline]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Which edge test [`valid_mask`] removes from the confident pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EdgeRule {
    /// Confidence only.
    None,
    /// Depth edges only: `depth_edge(z, rtol, k, mask = confident)`.
    Depth {
        /// Relative depth tolerance (unitless; the reference uses 0.03).
        rtol: f32,
    },
    /// Depth-and-normal edges, [`depth_normal_edge`] with `mask = confident`. With
    /// `rtol = 0.03, normal_tol_deg = 5, k = 3` this is the inference scripts' point filter
    /// (golden `example_mask`).
    DepthNormal {
        /// Relative depth tolerance (unitless).
        rtol: f32,
        /// Normal tolerance in degrees.
        normal_tol_deg: f32,
    },
}

/// Pixels of one view to keep: confident and not on an edge.
///
/// `m = sigmoid(conf_logits) > conf_threshold` (a NaN logit is not confident), then
/// - [`EdgeRule::None`]: `keep = m`;
/// - [`EdgeRule::Depth`]: `keep = m and not depth_edge(z, rtol, k, mask = m)`, z the third
///   coordinate of `points`; this rule does not itself reject non-finite or non-positive z;
/// - [`EdgeRule::DepthNormal`]: `keep = m and not depth_normal_edge(points, None, rtol,
///   normal_tol_deg, k, mask = m)`; this matches the golden `example_mask` with the defaults.
///
/// `points` are the view's camera-frame points (local point map, z forward). Panics if a buffer
/// is not `h * w` long or `k` is even.
pub fn valid_mask(
    points: &[[f32; 3]],
    conf_logits: &[f32],
    h: usize,
    w: usize,
    conf_threshold: f32,
    rule: EdgeRule,
    k: usize,
) -> Vec<bool> {
    check_len("valid_mask points", points.len(), h, w);
    check_len("valid_mask conf_logits", conf_logits.len(), h, w);
    let m: Vec<bool> = conf_logits
        .iter()
        .map(|&x| sigmoid(x) > conf_threshold)
        .collect();
    let edge = match rule {
        EdgeRule::None => return m,
        EdgeRule::Depth { rtol } => {
            let z: Vec<f32> = points.iter().map(|p| p[2]).collect();
            depth_edge(&z, h, w, None, Some(rtol), k, Some(&m))
        }
        EdgeRule::DepthNormal {
            rtol,
            normal_tol_deg,
        } => depth_normal_edge(points, None, h, w, rtol, normal_tol_deg, k, Some(&m)),
    };
    m.iter().zip(&edge).map(|(&ok, &e)| ok && !e).collect()
}

/// The inference scripts' point filter for one view (golden `example_mask`):
/// `sigmoid(conf) > conf_threshold and not depth_normal_edge(points, rtol = 0.03, 5 deg, k = 3,
/// mask = confident)`. The scripts use `conf_threshold = 0.1` ([`DEFAULT_CONF_THRESHOLD`]).
pub fn point_filter_mask(
    local_points: &[[f32; 3]],
    conf_logits: &[f32],
    h: usize,
    w: usize,
    conf_threshold: f32,
) -> Vec<bool> {
    valid_mask(
        local_points,
        conf_logits,
        h,
        w,
        conf_threshold,
        EdgeRule::DepthNormal {
            rtol: DEFAULT_DEPTH_RTOL,
            normal_tol_deg: DEFAULT_NORMAL_TOL_DEG,
        },
        DEFAULT_KERNEL,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::golden::*;

    /// (views, h, w) of a (V, H, W) or (V, H, W, 3) golden tensor.
    fn vhw(st: &crate::golden::SafeTensors, name: &str) -> (usize, usize, usize) {
        let s = shape(st, name);
        assert!(s.len() >= 3, "{name}: shape {s:?}");
        (s[0], s[1], s[2])
    }

    #[test]
    fn golden_depth_edge() {
        let st = open("depth_edge");
        let (v, h, w) = vhw(&st, "input.depth");
        let depth = f32s(&st, "input.depth");
        let mask = bools(&st, "input.mask");
        let cases = scalar_arguments("depth_edge");
        assert_eq!(cases.len(), 3);
        for (out, args) in cases {
            let atol = opt_f32(&args, "atol");
            let rtol = opt_f32(&args, "rtol");
            let k = req_usize(&args, "kernel_size");
            let use_mask = match opt_name(&args, "mask").as_deref() {
                Some("input.mask") => true,
                None => false,
                Some(o) => panic!("unexpected mask {o}"),
            };
            let want = bools(&st, &format!("output.{out}"));
            let mut got = Vec::with_capacity(want.len());
            for view in 0..v {
                let r = view * h * w..(view + 1) * h * w;
                let m = use_mask.then(|| &mask[r.clone()]);
                got.extend(depth_edge(&depth[r], h, w, atol, rtol, k, m));
            }
            assert_bools_eq(&got, &want, &out);
            assert!(
                want.iter().any(|&b| b) && want.iter().any(|&b| !b),
                "{out}: trivial"
            );
        }
    }

    #[test]
    fn golden_points_to_normals() {
        // README: float32 normals, "a tolerance of about 1e-5 is fair" (unit vectors, so abs).
        const TOL: f64 = 1e-5;
        let st = open("points_to_normals");
        let (v, h, w) = vhw(&st, "input.points");
        let points = vec3s(&st, "input.points");
        let mask = bools(&st, "input.mask");
        for (suffix, use_mask) in [("mask", true), ("nomask", false)] {
            let mut normals = Vec::new();
            let mut nmask = Vec::new();
            for view in 0..v {
                let r = view * h * w..(view + 1) * h * w;
                let m = use_mask.then(|| &mask[r.clone()]);
                let (n, nm) = points_to_normals(&points[r], h, w, m);
                normals.extend(n.iter().flat_map(|p| p.map(f64::from)));
                nmask.extend(nm);
            }
            assert_bools_eq(
                &nmask,
                &bools(&st, &format!("output.normal_mask_{suffix}")),
                suffix,
            );
            let want = f64s(&st, &format!("output.normals_{suffix}"));
            let d = max_abs_diff(&normals, &want, suffix);
            println!("points_to_normals {suffix}: max abs diff {d:e}");
            assert!(d <= TOL, "{suffix}: max abs diff {d:e} > {TOL:e}");
        }
    }

    #[test]
    fn golden_normal_edge() {
        let st = open("normal_edge");
        let (v, h, w) = vhw(&st, "input.normals");
        let mask = bools(&st, "input.mask");
        let cases = scalar_arguments("normal_edge");
        assert_eq!(cases.len(), 3);
        for (out, args) in cases {
            let tol = req_f32(&args, "tol_deg");
            let k = req_usize(&args, "kernel_size");
            let nname = opt_name(&args, "normals").unwrap_or_else(|| "input.normals".into());
            let normals = vec3s(&st, &nname);
            let use_mask = opt_name(&args, "mask").is_some();
            let want = bools(&st, &format!("output.{out}"));
            let mut got = Vec::with_capacity(want.len());
            for view in 0..v {
                let r = view * h * w..(view + 1) * h * w;
                let m = use_mask.then(|| &mask[r.clone()]);
                got.extend(normal_edge(&normals[r], h, w, tol, k, m));
            }
            assert_bools_eq(&got, &want, &out);
            assert!(
                want.iter().any(|&b| b) && want.iter().any(|&b| !b),
                "{out}: trivial"
            );
        }
    }

    #[test]
    fn golden_depth_normal_edge() {
        let st = open("depth_normal_edge");
        let (v, h, w) = vhw(&st, "input.points");
        let points = vec3s(&st, "input.points");
        let mask = bools(&st, "input.mask");
        let cases = scalar_arguments("depth_normal_edge");
        assert_eq!(cases.len(), 2);
        for (out, args) in cases {
            let rtol = req_f32(&args, "rtol");
            let tol = req_f32(&args, "normal_tol_deg");
            let k = req_usize(&args, "kernel_size");
            let use_mask = opt_name(&args, "mask").is_some();
            let want = bools(&st, &format!("output.{out}"));
            let mut got = Vec::with_capacity(want.len());
            for view in 0..v {
                let r = view * h * w..(view + 1) * h * w;
                let m = use_mask.then(|| &mask[r.clone()]);
                got.extend(depth_normal_edge(&points[r], None, h, w, rtol, tol, k, m));
            }
            assert_bools_eq(&got, &want, &out);
            assert!(want.iter().any(|&b| b), "{out}: no edges");
        }
    }

    #[test]
    fn golden_example_mask() {
        let st = open("example_mask");
        let ps = shape(&st, "input.local_points");
        assert_eq!(ps.len(), 5, "local_points shape {ps:?}");
        let (b, v, h, w) = (ps[0], ps[1], ps[2], ps[3]);
        assert_eq!(shape(&st, "input.conf"), vec![b, v, h, w, 1]);
        let points = vec3s(&st, "input.local_points");
        let conf = f32s(&st, "input.conf");
        let want = bools(&st, "output.mask");
        let mut got = Vec::with_capacity(want.len());
        for view in 0..b * v {
            let r = view * h * w..(view + 1) * h * w;
            got.extend(point_filter_mask(
                &points[r.clone()],
                &conf[r],
                h,
                w,
                DEFAULT_CONF_THRESHOLD,
            ));
        }
        assert_bools_eq(&got, &want, "example_mask");
        // The same through the general entry point.
        let r = 0..h * w;
        let rule = EdgeRule::DepthNormal {
            rtol: 0.03,
            normal_tol_deg: 5.0,
        };
        let g = valid_mask(&points[r.clone()], &conf[r.clone()], h, w, 0.1, rule, 3);
        assert_bools_eq(&g, &want[r], "valid_mask DepthNormal");
    }

    /// A pinhole point map of the depth `z(row, col)` (f = 20, centre at the middle).
    fn unproject(h: usize, w: usize, z: impl Fn(usize, usize) -> f32) -> Vec<[f32; 3]> {
        let mut out = Vec::with_capacity(h * w);
        for r in 0..h {
            for c in 0..w {
                let d = z(r, c);
                let x = (c as f32 + 0.5 - w as f32 / 2.0) / 20.0;
                let y = (r as f32 + 0.5 - h as f32 / 2.0) / 20.0;
                out.push([x * d, y * d, d]);
            }
        }
        out
    }

    #[test]
    fn planes_have_no_edges() {
        let (h, w) = (12, 16);
        // A constant and a gently tilted depth: no window spans 3% of its depth.
        for tilt in [0.0f32, 0.01] {
            let d: Vec<f32> = (0..h * w).map(|i| 2.0 + tilt * (i % w) as f32).collect();
            for k in [3, 5] {
                let e = depth_edge(&d, h, w, Some(0.2), Some(0.03), k, None);
                assert!(e.iter().all(|&b| !b), "tilt {tilt} k {k}");
            }
        }
        let pts = unproject(h, w, |_, _| 2.0);
        let (n, nm) = points_to_normals(&pts, h, w, None);
        assert!(nm.iter().all(|&b| b));
        for p in &n {
            assert!(
                (p[0].abs() + p[1].abs()) < 1e-6 && (p[2] + 1.0).abs() < 1e-6,
                "{p:?}"
            );
        }
        assert!(normal_edge(&n, h, w, 5.0, 3, Some(&nm)).iter().all(|&b| !b));
        let both = depth_normal_edge(&pts, None, h, w, 0.03, 5.0, 3, None);
        assert!(both.iter().all(|&b| !b));
    }

    #[test]
    fn step_depth_has_edges_exactly_at_the_step() {
        let (h, w) = (6, 10);
        let d: Vec<f32> = (0..h * w)
            .map(|i| if i % w < 5 { 1.0 } else { 2.0 })
            .collect();
        let e = depth_edge(&d, h, w, None, Some(0.03), 3, None);
        for (i, &b) in e.iter().enumerate() {
            assert_eq!(b, matches!(i % w, 4 | 5), "pixel {i}");
        }
        // k = 5 reaches two columns either side.
        let e = depth_edge(&d, h, w, Some(0.5), None, 5, None);
        for (i, &b) in e.iter().enumerate() {
            assert_eq!(b, (3..=6).contains(&(i % w)), "pixel {i}");
        }
    }

    #[test]
    fn masked_zero_depth_is_an_edge_and_empty_windows_are_not() {
        let (h, w) = (5, 5);
        let mut d = vec![1.0f32; h * w];
        d[12] = 0.0;
        let mut m = vec![true; h * w];
        m[12] = false;
        // diff over the valid neighbours is 0, so r = 0 / 0 = NaN -> 0 ...
        assert!(depth_edge(&d, h, w, None, Some(0.03), 3, Some(&m))
            .iter()
            .all(|&b| !b));
        // ... but with a spread among the neighbours, r = diff / 0 = +inf: an edge though masked.
        d[6] = 1.5;
        let e = depth_edge(&d, h, w, None, Some(0.03), 3, Some(&m));
        assert!(e[12]);
        // A window without any valid pixel gives diff = -inf: never an edge.
        let none = vec![false; h * w];
        assert!(depth_edge(&d, h, w, Some(0.0), Some(0.0), 3, Some(&none))
            .iter()
            .all(|&b| !b));
        // NaN in an unmasked window poisons diff, as torch's pooling does: no edge there.
        let mut dn = vec![1.0f32; h * w];
        dn[0] = f32::NAN;
        dn[24] = 5.0;
        let e = depth_edge(&dn, h, w, Some(0.5), None, 3, None);
        assert!(!e[1] && !e[6] && e[18] && e[24]);
    }

    #[test]
    fn crease_gives_normal_edges_along_it() {
        // Two planes meeting at column 8 at about 120 degrees: inverse depth is affine in the
        // normalized image x on each side (that is what makes each side planar).
        let (h, w) = (8, 16);
        let xhat = |c: usize| (c as f32 + 0.5 - w as f32 / 2.0) / 20.0;
        let pts = unproject(h, w, |_, c| 1.0 / (0.3 + 0.5 * (xhat(c) - xhat(8)).abs()));
        let (n, nm) = points_to_normals(&pts, h, w, None);
        let e = normal_edge(&n, h, w, 5.0, 3, Some(&nm));
        for r in 0..h {
            for c in 0..w {
                // Only the crease column's normal differs (1 px), spread by one more by pooling.
                assert_eq!(e[r * w + c], (6..=10).contains(&c), "({r}, {c})");
            }
        }
        // Normals face the camera.
        assert!(n.iter().all(|p| p[2] < 0.0));
    }

    #[test]
    fn valid_mask_rules() {
        let (h, w) = (6, 10);
        let pts = unproject(h, w, |_, c| if c < 5 { 1.0 } else { 2.0 });
        let mut conf = vec![3.0f32; h * w];
        conf[0] = -5.0; // sigmoid(-5) = 0.0067 < 0.1
        let keep = valid_mask(&pts, &conf, h, w, 0.1, EdgeRule::None, 3);
        assert!(!keep[0] && keep[1..].iter().all(|&b| b));
        let keep = valid_mask(&pts, &conf, h, w, 0.1, EdgeRule::Depth { rtol: 0.03 }, 3);
        for (i, &b) in keep.iter().enumerate() {
            assert_eq!(b, i != 0 && !matches!(i % w, 4 | 5), "pixel {i}");
        }
    }
}
