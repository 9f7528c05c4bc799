//! The training cache's per-view codec (format: `schemas/cache.md`).
//!
//! Local points are depth times a ray, and pi3's rays (like any camera's) are a smooth field
//! close to a pinhole, so a view is coded as three quantized integer maps plus a 4-number ray
//! model:
//!
//! - depth: `L = round(ln z / q_z)` on valid pixels (relative precision, any range);
//! - rays: `R = round((x/z - (a_x u + b_x)) / q_r)` and the same for y with `(a_y v + b_y)`,
//!   the residual from a least-squares pinhole fit (zero for an exact pinhole camera);
//! - confidence: `Q = round(sigmoid(logit) * 511)` on every pixel.
//!
//! The ray stream interleaves x and y per pixel.
//!
//! Each map is predicted from its already-coded neighbours (planar `left + up - upleft` for
//! depth and rays, where only valid neighbours count; LOCO-I's median edge detector for the
//! confidence), the residuals are zigzag-mapped to bytes (255 escapes to a 4-byte value), and
//! the byte stream is zstd-compressed. Invalid pixels cost nothing but their mask bit.
//!
//! Error bounds on valid pixels (the cache's contract, tested in this file):
//! every coordinate of a local point within `5e-4 * z` of the teacher's value, and the
//! confidence (after sigmoid) within 1/1022. With `m = max(1, max |x/z|, max |y/z|)`:
//! `q_r = 4.8e-4` and `q_z = 2 ln(1 + 2.4e-4 / m)`, so
//! `|x' - x| / z <= m (e^{q_z/2} - 1) + (q_r/2) e^{q_z/2} <= 4.81e-4`.

use crate::tables::columns::{pack_bits, unpack_bits};

/// Quantization step of the ray residuals (dimensionless, x/z units).
pub const RAY_STEP: f64 = 4.8e-4;
/// Half of the relative budget given to depth, before dividing by the largest ray.
const DEPTH_BUDGET: f64 = 2.4e-4;
/// Confidence levels: sigmoid(logit) * CONF_LEVELS, rounded.
pub const CONF_LEVELS: f64 = 511.0;

/// One view as the codec takes it.
#[derive(Debug, Clone, Copy)]
pub struct ViewMaps<'a> {
    pub width: usize,
    pub height: usize,
    /// Camera-frame points, row-major.
    pub local_points: &'a [[f32; 3]],
    /// Confidence logits.
    pub conf_logits: &'a [f32],
    /// Pixels to keep; a kept pixel needs finite coordinates and z > 0.
    pub mask: &'a [bool],
}

/// A coded view: four byte streams plus the numbers needed to undo the quantization.
#[derive(Debug, Clone, PartialEq)]
pub struct EncodedView {
    pub width: u32,
    pub height: u32,
    /// zstd of the bit-packed mask (pixel i = bit i % 8 of byte i / 8).
    pub mask: Vec<u8>,
    /// zstd of the depth residual stream (valid pixels, row-major).
    pub depth: Vec<u8>,
    /// zstd of the x then y ray residual streams (valid pixels).
    pub rays: Vec<u8>,
    /// zstd of the confidence residual stream (all pixels).
    pub conf: Vec<u8>,
    /// Pinhole ray model `x/z = a_x u + b_x`, `y/z = a_y v + b_y` (u column, v row).
    pub ray_model: [f64; 4],
    /// `q_z`: step of ln z.
    pub depth_step: f64,
    /// `q_r`: step of the ray residuals.
    pub ray_step: f64,
}

impl EncodedView {
    pub fn bytes(&self) -> usize {
        self.mask.len() + self.depth.len() + self.rays.len() + self.conf.len() + 7 * 8
    }
}

/// A decoded view. Invalid pixels hold point (0, 0, 0); their confidence is still coded.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedView {
    pub width: usize,
    pub height: usize,
    pub local_points: Vec<[f32; 3]>,
    /// Confidence in [0, 1] (after sigmoid), every pixel.
    pub conf: Vec<f32>,
    pub mask: Vec<bool>,
}

/// Codec failures name what is wrong; callers add the sample and view.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    #[error("maps do not match {width}x{height}: {what}")]
    Shape {
        width: usize,
        height: usize,
        what: String,
    },
    #[error("pixel ({row}, {col}) is kept but its point {point:?} is not finite with z > 0")]
    BadPoint {
        row: usize,
        col: usize,
        point: [f32; 3],
    },
    #[error("confidence logit at ({row}, {col}) is NaN")]
    BadConf { row: usize, col: usize },
    #[error("corrupt `{stream}` stream: {why}")]
    Corrupt { stream: &'static str, why: String },
}

#[cfg(test)]
fn sigmoid(x: f32) -> f64 {
    1.0 / (1.0 + (-(x as f64)).exp())
}

/// Least squares `y = a t + b`; a = 0 when t does not vary.
#[derive(Default)]
struct LineFit {
    n: f64,
    st: f64,
    sy: f64,
    stt: f64,
    sty: f64,
}

impl LineFit {
    fn add(&mut self, t: f64, y: f64) {
        self.n += 1.0;
        self.st += t;
        self.sy += y;
        self.stt += t * t;
        self.sty += t * y;
    }
    fn solve(&self) -> (f64, f64) {
        if self.n == 0.0 {
            return (0.0, 0.0);
        }
        let var = self.stt - self.st * self.st / self.n;
        if var <= 1e-9 * self.n.max(1.0) {
            return (0.0, self.sy / self.n);
        }
        let a = (self.sty - self.st * self.sy / self.n) / var;
        (a, (self.sy - a * self.st) / self.n)
    }
}

/// How a value is predicted from its coded neighbours.
#[derive(Clone, Copy)]
enum Predictor {
    /// `left + up - upleft` (exact on affine ramps: depth and rays of smooth surfaces).
    Planar,
    /// LOCO-I median edge detector (sharp steps: confidence).
    Med,
}

/// The prediction of pixel `i` from its kept, already coded neighbours (`last` = the previous
/// kept value in scan order). Shared by encoder and decoder, so both see the same predictions.
#[inline]
fn predict(vals: &[i32], mask: &[bool], w: usize, i: usize, last: i32, p: Predictor) -> i32 {
    let (u, v) = (i % w, i / w);
    let left = (u > 0 && mask[i - 1]).then(|| vals[i - 1]);
    let up = (v > 0 && mask[i - w]).then(|| vals[i - w]);
    let ul = (u > 0 && v > 0 && mask[i - w - 1]).then(|| vals[i - w - 1]);
    match (left, up, ul) {
        (Some(a), Some(b), Some(c)) => match p {
            Predictor::Planar => a.saturating_add(b).saturating_sub(c),
            Predictor::Med => {
                if c >= a.max(b) {
                    a.min(b)
                } else if c <= a.min(b) {
                    a.max(b)
                } else {
                    a + b - c
                }
            }
        },
        (Some(a), _, _) => a,
        (None, Some(b), _) => b,
        _ => last,
    }
}

/// Residual bytes: zigzag(r) < 255 as one byte, else 255 and the value in `esc`.
struct ResidualWriter {
    main: Vec<u8>,
    esc: Vec<u8>,
}

impl ResidualWriter {
    fn with_capacity(n: usize) -> Self {
        ResidualWriter {
            main: Vec::with_capacity(n),
            esc: Vec::new(),
        }
    }
    #[inline]
    fn push(&mut self, r: i64) {
        let z = ((r << 1) ^ (r >> 63)) as u64;
        if z < 255 {
            self.main.push(z as u8);
        } else {
            self.main.push(255);
            // Residuals of i32 maps fit in 33 bits; 8 bytes keeps it simple and rare.
            self.esc.extend_from_slice(&z.to_le_bytes());
        }
    }
    fn finish(mut self, level: i32) -> Vec<u8> {
        self.main.extend_from_slice(&self.esc);
        zstd::bulk::compress(&self.main, level).expect("zstd compression of an in-memory buffer")
    }
}

struct ResidualReader<'a> {
    main: &'a [u8],
    esc: &'a [u8],
    i: usize,
    e: usize,
    stream: &'static str,
}

impl<'a> ResidualReader<'a> {
    fn new(raw: &'a [u8], n: usize, stream: &'static str) -> Result<Self, CodecError> {
        if raw.len() < n {
            return Err(CodecError::Corrupt {
                stream,
                why: format!("{} bytes for {n} values", raw.len()),
            });
        }
        Ok(ResidualReader {
            main: &raw[..n],
            esc: &raw[n..],
            i: 0,
            e: 0,
            stream,
        })
    }
    #[inline]
    fn next(&mut self) -> Result<i64, CodecError> {
        let b = self.main[self.i];
        self.i += 1;
        let z = if b < 255 {
            b as u64
        } else {
            let s = self
                .esc
                .get(self.e..self.e + 8)
                .ok_or(CodecError::Corrupt {
                    stream: self.stream,
                    why: "escape values run out".into(),
                })?;
            self.e += 8;
            u64::from_le_bytes(s.try_into().expect("8 bytes"))
        };
        Ok(((z >> 1) as i64) ^ -((z & 1) as i64))
    }
}

fn unzstd(b: &[u8], cap: usize, stream: &'static str) -> Result<Vec<u8>, CodecError> {
    zstd::bulk::decompress(b, cap).map_err(|e| CodecError::Corrupt {
        stream,
        why: e.to_string(),
    })
}

/// Per-map coding state: the quantized values so far and the last kept value (the
/// prediction when a pixel has no kept neighbour).
struct MapState {
    vals: Vec<i32>,
    last: i32,
}

impl MapState {
    fn new(n: usize) -> Self {
        MapState {
            vals: vec![0; n],
            last: 0,
        }
    }
    #[inline]
    fn code(
        &mut self,
        i: usize,
        q: i32,
        mask: &[bool],
        w: usize,
        p: Predictor,
        out: &mut ResidualWriter,
    ) {
        let pred = predict(&self.vals, mask, w, i, self.last, p);
        out.push(q as i64 - pred as i64);
        self.vals[i] = q;
        self.last = q;
    }
    #[inline]
    fn decode(
        &mut self,
        i: usize,
        mask: &[bool],
        w: usize,
        p: Predictor,
        r: &mut ResidualReader,
    ) -> Result<i32, CodecError> {
        let pred = predict(&self.vals, mask, w, i, self.last, p);
        let v = i32::try_from(pred as i64 + r.next()?).map_err(|_| CodecError::Corrupt {
            stream: r.stream,
            why: "value out of range".into(),
        })?;
        self.vals[i] = v;
        self.last = v;
        Ok(v)
    }
}

/// Encodes one view with zstd level `level` (3 is a good trade-off; see the cache bench).
///
/// One row-major pass quantizes and codes every map: a prediction only looks at the left,
/// upper and upper-left pixels, which are already coded.
pub fn encode(m: &ViewMaps, level: i32) -> Result<EncodedView, CodecError> {
    let (w, h) = (m.width, m.height);
    let n = w * h;
    let shape = |what: String| CodecError::Shape {
        width: w,
        height: h,
        what,
    };
    if m.local_points.len() != n {
        return Err(shape(format!("{} points", m.local_points.len())));
    }
    if m.conf_logits.len() != n {
        return Err(shape(format!("{} confidences", m.conf_logits.len())));
    }
    if m.mask.len() != n {
        return Err(shape(format!("{} mask values", m.mask.len())));
    }
    // Ray fit and the largest ray on kept pixels.
    let (mut fx, mut fy) = (LineFit::default(), LineFit::default());
    let mut ray_max = 1.0f64;
    for (i, p) in m.local_points.iter().enumerate() {
        if m.conf_logits[i].is_nan() {
            return Err(CodecError::BadConf {
                row: i / w,
                col: i % w,
            });
        }
        if !m.mask[i] {
            continue;
        }
        if !(p.iter().all(|v| v.is_finite()) && p[2] > 0.0) {
            return Err(CodecError::BadPoint {
                row: i / w,
                col: i % w,
                point: *p,
            });
        }
        let inv_z = 1.0 / p[2] as f64;
        let (rx, ry) = (p[0] as f64 * inv_z, p[1] as f64 * inv_z);
        fx.add((i % w) as f64, rx);
        fy.add((i / w) as f64, ry);
        ray_max = ray_max.max(rx.abs()).max(ry.abs());
    }
    let (ax, bx) = fx.solve();
    let (ay, by) = fy.solve();
    let q_z = 2.0 * (DEPTH_BUDGET / ray_max).ln_1p();
    let q_r = RAY_STEP;
    let (inv_qz, inv_qr) = (1.0 / q_z, 1.0 / q_r);

    let valid = m.mask.iter().filter(|&&b| b).count();
    let (mut dw, mut rw, mut cw) = (
        ResidualWriter::with_capacity(valid),
        ResidualWriter::with_capacity(2 * valid),
        ResidualWriter::with_capacity(n),
    );
    let (mut lz, mut rxq, mut ryq, mut cq) = (
        MapState::new(n),
        MapState::new(n),
        MapState::new(n),
        MapState::new(n),
    );
    for i in 0..n {
        // f32 is plenty: its error (1e-7) is far below the 1/1022 quantization step.
        let c = (CONF_LEVELS as f32 / (1.0 + (-m.conf_logits[i]).exp())).round() as i32;
        cq.code(i, c, FullMask::get(), w, Predictor::Med, &mut cw);
        if m.mask[i] {
            let p = m.local_points[i];
            let z = p[2] as f64;
            let inv_z = 1.0 / z;
            let (u, v) = ((i % w) as f64, (i / w) as f64);
            lz.code(
                i,
                (z.ln() * inv_qz).round() as i32,
                m.mask,
                w,
                Predictor::Planar,
                &mut dw,
            );
            rxq.code(
                i,
                ((p[0] as f64 * inv_z - (ax * u + bx)) * inv_qr).round() as i32,
                m.mask,
                w,
                Predictor::Planar,
                &mut rw,
            );
            ryq.code(
                i,
                ((p[1] as f64 * inv_z - (ay * v + by)) * inv_qr).round() as i32,
                m.mask,
                w,
                Predictor::Planar,
                &mut rw,
            );
        }
    }
    let mask = zstd::bulk::compress(&pack_bits(m.mask), level)
        .expect("zstd compression of an in-memory buffer");
    Ok(EncodedView {
        width: w as u32,
        height: h as u32,
        mask,
        depth: dw.finish(level),
        rays: rw.finish(level),
        conf: cw.finish(level),
        ray_model: [ax, bx, ay, by],
        depth_step: q_z,
        ray_step: q_r,
    })
}

/// An all-true mask as long as any view (the confidence map codes every pixel).
struct FullMask;

impl FullMask {
    fn get() -> &'static [bool] {
        static ALL: std::sync::OnceLock<Vec<bool>> = std::sync::OnceLock::new();
        // 4096 x 4096 views at most share it; `predict` only reads indices below i.
        ALL.get_or_init(|| vec![true; 1 << 24])
    }
}

/// Decodes one view (the inverse of [`encode`] within the bounds in the module docs).
pub fn decode(e: &EncodedView) -> Result<DecodedView, CodecError> {
    let (w, h) = (e.width as usize, e.height as usize);
    let n = w * h;
    if n > FullMask::get().len() {
        return Err(CodecError::Corrupt {
            stream: "size",
            why: format!("{w}x{h} is larger than 4096 x 4096"),
        });
    }
    if !(e.depth_step > 0.0
        && e.depth_step.is_finite()
        && e.ray_step > 0.0
        && e.ray_step.is_finite())
    {
        return Err(CodecError::Corrupt {
            stream: "steps",
            why: format!("depth_step {} ray_step {}", e.depth_step, e.ray_step),
        });
    }
    let bits = unzstd(&e.mask, n.div_ceil(8), "mask")?;
    let mask = unpack_bits(&bits, n).ok_or(CodecError::Corrupt {
        stream: "mask",
        why: format!("{} bytes for {n} pixels", bits.len()),
    })?;
    let valid = mask.iter().filter(|&&b| b).count();
    // Worst case per value: 1 byte + 8 escape bytes.
    let (draw, rraw, craw) = (
        unzstd(&e.depth, 9 * valid, "depth")?,
        unzstd(&e.rays, 18 * valid, "rays")?,
        unzstd(&e.conf, 9 * n, "conf")?,
    );
    let (mut dr, mut rr, mut cr) = (
        ResidualReader::new(&draw, valid, "depth")?,
        ResidualReader::new(&rraw, 2 * valid, "rays")?,
        ResidualReader::new(&craw, n, "conf")?,
    );
    let (mut lz, mut rxq, mut ryq, mut cq) = (
        MapState::new(n),
        MapState::new(n),
        MapState::new(n),
        MapState::new(n),
    );
    let [ax, bx, ay, by] = e.ray_model;
    let mut pts = vec![[0.0f32; 3]; n];
    let mut conf = vec![0.0f32; n];
    let inv_levels = 1.0 / CONF_LEVELS;
    for i in 0..n {
        conf[i] =
            (cq.decode(i, FullMask::get(), w, Predictor::Med, &mut cr)? as f64 * inv_levels) as f32;
        if mask[i] {
            let l = lz.decode(i, &mask, w, Predictor::Planar, &mut dr)?;
            let qx = rxq.decode(i, &mask, w, Predictor::Planar, &mut rr)?;
            let qy = ryq.decode(i, &mask, w, Predictor::Planar, &mut rr)?;
            let (u, v) = ((i % w) as f64, (i / w) as f64);
            let z = (l as f64 * e.depth_step).exp();
            let rx = ax * u + bx + qx as f64 * e.ray_step;
            let ry = ay * v + by + qy as f64 * e.ray_step;
            pts[i] = [(rx * z) as f32, (ry * z) as f32, z as f32];
        }
    }
    Ok(DecodedView {
        width: w,
        height: h,
        local_points: pts,
        conf,
        mask,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// Max over kept pixels and coordinates of |decoded - original| / z, and the max
    /// confidence error.
    fn errors(m: &ViewMaps, d: &DecodedView) -> (f64, f64) {
        assert_eq!(d.mask, m.mask);
        let mut pe = 0.0f64;
        for i in 0..m.mask.len() {
            if m.mask[i] {
                let (p, q) = (m.local_points[i], d.local_points[i]);
                for c in 0..3 {
                    pe = pe.max((p[c] as f64 - q[c] as f64).abs() / p[2] as f64);
                }
            }
        }
        let ce = (0..m.mask.len())
            .map(|i| (sigmoid(m.conf_logits[i]) - d.conf[i] as f64).abs())
            .fold(0.0, f64::max);
        (pe, ce)
    }

    fn round_trip(
        w: usize,
        h: usize,
        pts: &[[f32; 3]],
        conf: &[f32],
        mask: &[bool],
    ) -> (EncodedView, f64, f64) {
        let m = ViewMaps {
            width: w,
            height: h,
            local_points: pts,
            conf_logits: conf,
            mask,
        };
        let e = encode(&m, 3).unwrap();
        let d = decode(&e).unwrap();
        let (pe, ce) = errors(&m, &d);
        assert!(pe <= 5e-4, "point error {pe} / z exceeds 5e-4");
        assert!(ce <= 1.0 / 512.0, "confidence error {ce} exceeds 1/512");
        (e, pe, ce)
    }

    /// A pinhole view of a tilted plane with a bump, depth `scale` metres.
    fn pinhole(w: usize, h: usize, scale: f32) -> (Vec<[f32; 3]>, Vec<f32>) {
        let (f, cx, cy) = (0.9 * w as f32, w as f32 / 2.0, h as f32 / 2.0);
        let mut pts = Vec::new();
        let mut conf = Vec::new();
        for v in 0..h {
            for u in 0..w {
                let z =
                    scale * (1.0 + 0.3 * (u as f32 / w as f32) + 0.05 * ((v as f32) * 0.2).sin());
                pts.push([(u as f32 - cx) / f * z, (v as f32 - cy) / f * z, z]);
                conf.push(3.0 - 6.0 * (u as f32 / w as f32));
            }
        }
        (pts, conf)
    }

    #[test]
    fn synthetic_views_round_trip_within_bounds_and_compress() {
        let (w, h) = (98, 42);
        let (pts, conf) = pinhole(w, h, 2.0);
        let mask: Vec<bool> = (0..w * h).map(|i| i % 17 != 0).collect();
        let (e, pe, _) = round_trip(w, h, &pts, &conf, &mask);
        // An exact pinhole: rays code to (nearly) nothing, depth to a few bits per pixel.
        let raw = w * h * 16;
        assert!(e.bytes() * 8 < raw, "{} bytes for {raw} raw", e.bytes());
        assert!(pe > 0.0);
    }

    #[test]
    fn random_views_round_trip_within_bounds() {
        let mut rng = Rng::new(7);
        for trial in 0..20 {
            let (w, h) = (
                1 + (rng.next_u64() % 40) as usize,
                1 + (rng.next_u64() % 30) as usize,
            );
            let n = w * h;
            let mut pts = Vec::with_capacity(n);
            let mut conf = Vec::with_capacity(n);
            let mut mask = Vec::with_capacity(n);
            for _ in 0..n {
                // Depth spanning 1e-3 .. 1e3, rays up to +-3 (wide angle), logits +-20.
                let z = 10f64.powf(rng.uniform(-3.0, 3.0)) as f32;
                let (rx, ry) = (rng.uniform(-3.0, 3.0) as f32, rng.uniform(-3.0, 3.0) as f32);
                pts.push([rx * z, ry * z, z]);
                conf.push(rng.uniform(-20.0, 20.0) as f32);
                mask.push(rng.uniform(0.0, 1.0) < 0.8);
            }
            let (_, pe, ce) = round_trip(w, h, &pts, &conf, &mask);
            assert!(pe.is_finite() && ce.is_finite(), "trial {trial}");
        }
    }

    #[test]
    fn degenerate_masks_round_trip() {
        let (w, h) = (16, 8);
        let (pts, conf) = pinhole(w, h, 1.0);
        // All invalid: only the confidence and the mask are coded.
        round_trip(w, h, &pts, &conf, &vec![false; w * h]);
        // A single valid pixel (no ray fit possible: a = 0, b = its ray).
        let mut one = vec![false; w * h];
        one[37] = true;
        round_trip(w, h, &pts, &conf, &one);
        // One valid column.
        let col: Vec<bool> = (0..w * h).map(|i| i % w == 5).collect();
        round_trip(w, h, &pts, &conf, &col);
        // Depth 1e-3 and 1e3 in one view.
        let mut far = pts.clone();
        for (i, p) in far.iter_mut().enumerate() {
            let s = if i % 2 == 0 { 1e-3 } else { 1e3 };
            *p = [p[0] * s, p[1] * s, p[2] * s];
        }
        round_trip(w, h, &far, &conf, &vec![true; w * h]);
    }

    #[test]
    fn bad_input_is_named_and_corruption_detected() {
        let (w, h) = (8, 4);
        let (mut pts, mut conf) = pinhole(w, h, 1.0);
        let mask = vec![true; w * h];
        pts[9][1] = f32::NAN;
        let m = ViewMaps {
            width: w,
            height: h,
            local_points: &pts,
            conf_logits: &conf,
            mask: &mask,
        };
        assert!(matches!(
            encode(&m, 3),
            Err(CodecError::BadPoint { row: 1, col: 1, .. })
        ));
        pts[9] = [0.0, 0.0, -1.0];
        let m = ViewMaps {
            width: w,
            height: h,
            local_points: &pts,
            conf_logits: &conf,
            mask: &mask,
        };
        assert!(matches!(
            encode(&m, 3),
            Err(CodecError::BadPoint { row: 1, col: 1, .. })
        ));
        // Not kept: a bad point there is fine.
        let mut mask2 = mask.clone();
        mask2[9] = false;
        let m = ViewMaps {
            width: w,
            height: h,
            local_points: &pts,
            conf_logits: &conf,
            mask: &mask2,
        };
        let e = encode(&m, 3).unwrap();
        conf[3] = f32::NAN;
        let m = ViewMaps {
            width: w,
            height: h,
            local_points: &pts,
            conf_logits: &conf,
            mask: &mask2,
        };
        assert_eq!(encode(&m, 3), Err(CodecError::BadConf { row: 0, col: 3 }));
        let m = ViewMaps {
            width: w + 1,
            height: h,
            local_points: &pts,
            conf_logits: &conf,
            mask: &mask2,
        };
        assert!(matches!(encode(&m, 3), Err(CodecError::Shape { .. })));
        let mut broken = e.clone();
        broken.depth.truncate(broken.depth.len() / 2);
        assert!(matches!(
            decode(&broken),
            Err(CodecError::Corrupt {
                stream: "depth",
                ..
            })
        ));
        let mut broken = e;
        broken.mask = vec![1, 2, 3];
        assert!(matches!(
            decode(&broken),
            Err(CodecError::Corrupt { stream: "mask", .. })
        ));
    }
}
