//! Image preprocessing of the pi3 teacher (`load_images_as_tensor` in the reference), golden-tested
//! against `tests/golden/metrics/preprocess_*.safetensors`.
//!
//! 1. One target size is chosen from the **first** view only ([`Resolution::target_size`]):
//!    either the pixel-budget rule ([`crate::io::resolution::budget_target_size`]) or a
//!    fixed size that must be a multiple of the 14-pixel patch.
//! 2. Every view is resized straight to that size with PIL-compatible LANCZOS
//!    ([`resize_lanczos_u8`]): no crop, no padding, views of another aspect are stretched.
//! 3. Each view becomes float32 `v / 255` in CHW layout ([`to_chw_f32`]), stacked to `[N, 3, H, W]`
//!    ([`preprocess_views`]). ImageNet normalisation is left to the model.

use rayon::prelude::*;

use crate::io::resolution::{Resolution, ResolutionError};

/// Why a set of views cannot become a model input.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PreprocessError {
    #[error("preprocess_views: no images")]
    NoImages,
    #[error("preprocess_views: view {view} is {width}x{height} but holds {len} bytes (expected {expected} RGB bytes, non-empty)")]
    BadView {
        view: usize,
        width: u32,
        height: u32,
        len: usize,
        expected: usize,
    },
    #[error(transparent)]
    Resolution(#[from] ResolutionError),
}

#[cfg(test)]
use crate::io::resolution::{budget_target_size, PI3_PATCH, PI3_PIXEL_BUDGET};

/// Fixed-point precision of PIL's 8-bit resampling weights: 32 bits minus 8 for the sample and
/// 2 of headroom, because Lanczos weights are partly negative and their partial sums can leave
/// `[0, 1]`.
const PRECISION_BITS: u32 = 22;

/// Lanczos-3 support radius in input pixels at scale 1.
const LANCZOS_SUPPORT: f64 = 3.0;

fn sinc(x: f64) -> f64 {
    if x == 0.0 {
        1.0
    } else {
        let x = x * std::f64::consts::PI;
        x.sin() / x
    }
}

/// `sinc(x)·sinc(x/3)` on the half-open window `[-3, 3)`, as PIL defines it.
fn lanczos3(x: f64) -> f64 {
    if (-LANCZOS_SUPPORT..LANCZOS_SUPPORT).contains(&x) {
        sinc(x) * sinc(x / 3.0)
    } else {
        0.0
    }
}

/// Per-output-index tap windows and fixed-point weights for one axis, computed once per resize.
struct Taps {
    /// First input index of each output index's window.
    start: Vec<usize>,
    /// Number of taps of each window (at most `stride`).
    len: Vec<usize>,
    /// Weights, `stride` slots per output index, in units of `2^-PRECISION_BITS`.
    weights: Vec<i32>,
    stride: usize,
}

impl Taps {
    /// PIL's antialiased windowing for an `n_in → n_out` axis. With `scale = n_in / n_out`, the
    /// kernel is stretched by `max(scale, 1)` (so downscaling low-passes), output `i` is centred
    /// at `(i + 0.5)·scale`, taps falling outside the image are dropped rather than replicated,
    /// and the remaining float weights are renormalised to sum 1 before being rounded (half away
    /// from zero) to fixed point. The float arithmetic follows PIL's order of operations so that
    /// the integer weights, and hence the output bytes, agree.
    fn lanczos(n_in: usize, n_out: usize) -> Self {
        let scale = n_in as f64 / n_out as f64;
        let filterscale = scale.max(1.0);
        let support = LANCZOS_SUPPORT * filterscale;
        let inv = 1.0 / filterscale;
        let stride = support.ceil() as usize * 2 + 1;
        let mut start = Vec::with_capacity(n_out);
        let mut len = Vec::with_capacity(n_out);
        let mut weights = vec![0i32; n_out * stride];
        let mut buf = vec![0f64; stride];
        let one = f64::from(1u32 << PRECISION_BITS);
        for i in 0..n_out {
            let center = (i as f64 + 0.5) * scale;
            // Truncation toward zero, then clamping, as C's `(int)` cast followed by the bounds
            // checks; anything below zero ends up at zero either way.
            let lo = ((center - support + 0.5) as i64).max(0) as usize;
            let hi = ((center + support + 0.5) as i64).clamp(0, n_in as i64) as usize;
            let n = hi.saturating_sub(lo).min(stride);
            let mut sum = 0.0;
            for (t, w) in buf[..n].iter_mut().enumerate() {
                *w = lanczos3(((lo + t) as f64 - center + 0.5) * inv);
                sum += *w;
            }
            let row = &mut weights[i * stride..i * stride + n];
            for (dst, &w) in row.iter_mut().zip(&buf[..n]) {
                let w = if sum != 0.0 { w / sum } else { w };
                let f = w * one;
                *dst = if f >= 0.0 {
                    (f + 0.5) as i32
                } else {
                    (f - 0.5) as i32
                };
            }
            start.push(lo);
            len.push(n);
        }
        Taps {
            start,
            len,
            weights,
            stride,
        }
    }

    fn window(&self, i: usize) -> (usize, &[i32]) {
        let o = i * self.stride;
        (self.start[i], &self.weights[o..o + self.len[i]])
    }
}

/// Rounding offset added before the final shift (half of one output LSB).
const ROUND_HALF: i32 = 1 << (PRECISION_BITS - 1);

/// Fixed-point accumulator back to a byte: floor division by `2^PRECISION_BITS` (arithmetic
/// shift, so negative overshoot floors too), then clamping to `[0, 255]`.
#[inline]
fn clip8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Resizes an interleaved 8-bit image (`h0` rows of `w0` pixels of `channels` bytes) to
/// `w1 × h1` with PIL's `Image.resize(..., LANCZOS)` semantics, so that pi3 sees the same input
/// bytes as in the reference.
///
/// - Separable Lanczos, `a = 3`, with PIL's antialiased windowing (see `Taps::lanczos`).
/// - The horizontal pass runs first and its result is rounded and clipped to u8 before the
///   vertical pass, which rounds and clips again; that intermediate quantisation is part of the
///   result (a one-shot float resize differs by several LSB).
/// - Weights and sums use PIL's 22-bit fixed point: the sum starts at one half LSB, each tap
///   adds `sample · weight`, the result is shifted down and clamped.
/// - An axis whose size does not change is not resampled, as in PIL.
///
/// Channels are independent, so any channel count works (PIL pads RGB to four bytes, which does
/// not change the values). Panics if `src.len() != w0·h0·channels` or if an output side is zero
/// while the input is not empty.
pub fn resize_lanczos_u8(src: &[u8], w0: u32, h0: u32, channels: u32, w1: u32, h1: u32) -> Vec<u8> {
    let size = [w0, h0, channels, w1, h1].map(|v| v as usize);
    resize_with(src, size, horizontal_pass, vertical_pass)
}

/// [`resize_lanczos_u8`] with the first version's per-pixel horizontal pass: the baseline of
/// `cargo bench -p ott3r --bench resize` and the oracle of the unit tests (the same bytes).
#[doc(hidden)]
pub fn resize_lanczos_u8_per_pixel(
    src: &[u8],
    w0: u32,
    h0: u32,
    channels: u32,
    w1: u32,
    h1: u32,
) -> Vec<u8> {
    let size = [w0, h0, channels, w1, h1].map(|v| v as usize);
    resize_with(
        src,
        size,
        per_pixel::horizontal_pass,
        per_pixel::vertical_pass,
    )
}

/// One pass: `(src, in-axis size, other size, channels, out-axis size)`.
type Pass = fn(&[u8], usize, usize, usize, usize) -> Vec<u8>;

fn resize_with(
    src: &[u8],
    [w0, h0, ch, w1, h1]: [usize; 5],
    horizontal: Pass,
    vertical: Pass,
) -> Vec<u8> {
    assert_eq!(
        src.len(),
        w0 * h0 * ch,
        "resize_lanczos_u8: buffer of {} bytes is not {w0}x{h0}x{ch}",
        src.len()
    );
    if w1 * h1 * ch == 0 {
        return Vec::new();
    }
    assert!(
        w0 * h0 * ch > 0,
        "resize_lanczos_u8: cannot resize an empty {w0}x{h0}x{ch} image to {w1}x{h1}"
    );
    match (w1 != w0, h1 != h0) {
        (false, false) => src.to_vec(),
        (true, false) => horizontal(src, w0, h0, ch, w1),
        (false, true) => vertical(src, w1, h0, ch, h1),
        (true, true) => vertical(&horizontal(src, w0, h0, ch, w1), w1, h0, ch, h1),
    }
}

/// Rows per block of the horizontal pass. The block is transposed so that each tap multiplies
/// `ROWS x channels` contiguous samples by one weight (a vector operation held in registers),
/// where the per-pixel form multiplies `channels` samples (scalar).
const ROWS: usize = 16;

/// The horizontal pass on blocks of rows. Integer sums do not depend on their order, so the
/// bytes are those of the per-pixel form (and PIL's) exactly. Layouts other than 1, 3 and 4
/// channels keep the per-pixel form.
fn horizontal_pass(src: &[u8], w0: usize, h: usize, ch: usize, w1: usize) -> Vec<u8> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked on the line above).
        return unsafe { horizontal_pass_avx2(src, w0, h, ch, w1) };
    }
    horizontal_any(src, w0, h, ch, w1)
}

/// The same code compiled for AVX2 (8 lanes of 32-bit multiply), chosen at run time: the
/// portable build's SSE2 has no 32-bit multiply.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn horizontal_pass_avx2(src: &[u8], w0: usize, h: usize, ch: usize, w1: usize) -> Vec<u8> {
    horizontal_any(src, w0, h, ch, w1)
}

#[inline(always)]
fn horizontal_any(src: &[u8], w0: usize, h: usize, ch: usize, w1: usize) -> Vec<u8> {
    match ch {
        1 => horizontal_blocks::<1, ROWS>(src, w0, h, w1),
        3 => horizontal_blocks::<3, { 3 * ROWS }>(src, w0, h, w1),
        4 => horizontal_blocks::<4, { 4 * ROWS }>(src, w0, h, w1),
        _ => per_pixel::horizontal_pass(src, w0, h, ch, w1),
    }
}

/// `C` channels, `L = ROWS * C` lanes: the accumulator is a fixed-size array, so a tap is a
/// few vector multiply-adds with no loop of its own.
#[inline(always)]
fn horizontal_blocks<const C: usize, const L: usize>(
    src: &[u8],
    w0: usize,
    h: usize,
    w1: usize,
) -> Vec<u8> {
    let taps = Taps::lanczos(w0, w1);
    let mut out = vec![0u8; w1 * h * C];
    // Column x of the block: its rows' samples, row after row (bytes: a quarter of the
    // memory traffic of widened samples; the widening is one instruction per tap).
    let mut cols = vec![[0u8; L]; w0];
    for r0 in (0..h).step_by(ROWS) {
        let rows = ROWS.min(h - r0);
        for r in 0..rows {
            let row = &src[(r0 + r) * w0 * C..(r0 + r + 1) * w0 * C];
            for (col, px) in cols.iter_mut().zip(row.chunks_exact(C)) {
                col[r * C..(r + 1) * C].copy_from_slice(px);
            }
        }
        for x in 0..w1 {
            let (lo, wts) = taps.window(x);
            let mut acc = [ROUND_HALF; L];
            for (col, &k) in cols[lo..].iter().zip(wts) {
                for (a, &v) in acc.iter_mut().zip(col) {
                    *a += i32::from(v) * k;
                }
            }
            for r in 0..rows {
                let o = ((r0 + r) * w1 + x) * C;
                for (d, &a) in out[o..o + C].iter_mut().zip(&acc[r * C..(r + 1) * C]) {
                    *d = clip8(a);
                }
            }
        }
    }
    out
}

/// The vertical pass already runs over whole rows; compiled for AVX2 where the CPU has it.
fn vertical_pass(src: &[u8], w: usize, h0: usize, ch: usize, h1: usize) -> Vec<u8> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked on the line above).
        return unsafe { vertical_pass_avx2(src, w, h0, ch, h1) };
    }
    per_pixel::vertical_pass(src, w, h0, ch, h1)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn vertical_pass_avx2(src: &[u8], w: usize, h0: usize, ch: usize, h1: usize) -> Vec<u8> {
    per_pixel::vertical_pass(src, w, h0, ch, h1)
}

/// The first version's passes, portable: the per-pixel horizontal pass is the baseline and
/// oracle of the blocked one.
mod per_pixel {
    use super::{clip8, Taps, ROUND_HALF};

    pub(super) fn horizontal_pass(
        src: &[u8],
        w0: usize,
        h: usize,
        ch: usize,
        w1: usize,
    ) -> Vec<u8> {
        let taps = Taps::lanczos(w0, w1);
        let mut out = vec![0u8; w1 * h * ch];
        let rows = src.chunks_exact(w0 * ch).zip(out.chunks_exact_mut(w1 * ch));
        // A compile-time channel count keeps all channels of a pixel in registers; the common
        // layouts get their own instance.
        match ch {
            1 => rows.for_each(|(s, o)| horizontal_row::<1>(&taps, s, o)),
            3 => rows.for_each(|(s, o)| horizontal_row::<3>(&taps, s, o)),
            4 => rows.for_each(|(s, o)| horizontal_row::<4>(&taps, s, o)),
            _ => rows.for_each(|(s, o)| horizontal_row_any(&taps, ch, s, o)),
        }
        out
    }

    fn horizontal_row<const C: usize>(taps: &Taps, src_row: &[u8], out_row: &mut [u8]) {
        for (x, out_px) in out_row.chunks_exact_mut(C).enumerate() {
            let (lo, w) = taps.window(x);
            let mut acc = [ROUND_HALF; C];
            for (px, &k) in src_row[lo * C..].chunks_exact(C).zip(w) {
                for (a, &v) in acc.iter_mut().zip(px) {
                    *a += i32::from(v) * k;
                }
            }
            for (o, a) in out_px.iter_mut().zip(acc) {
                *o = clip8(a);
            }
        }
    }

    fn horizontal_row_any(taps: &Taps, ch: usize, src_row: &[u8], out_row: &mut [u8]) {
        for (x, out_px) in out_row.chunks_exact_mut(ch).enumerate() {
            let (lo, w) = taps.window(x);
            let win = &src_row[lo * ch..(lo + w.len()) * ch];
            for (c, o) in out_px.iter_mut().enumerate() {
                let acc = win
                    .chunks_exact(ch)
                    .zip(w)
                    .fold(ROUND_HALF, |a, (px, &k)| a + i32::from(px[c]) * k);
                *o = clip8(acc);
            }
        }
    }

    #[inline(always)]
    pub(super) fn vertical_pass(src: &[u8], w: usize, h0: usize, ch: usize, h1: usize) -> Vec<u8> {
        let taps = Taps::lanczos(h0, h1);
        let row_len = w * ch;
        let mut out = vec![0u8; row_len * h1];
        // Whole rows are accumulated at once so the inner loop runs over contiguous memory.
        let mut acc = vec![0i32; row_len];
        for (y, out_row) in out.chunks_exact_mut(row_len).enumerate() {
            let (lo, wts) = taps.window(y);
            acc.fill(ROUND_HALF);
            for (t, &k) in wts.iter().enumerate() {
                let r = (lo + t) * row_len;
                for (a, &v) in acc.iter_mut().zip(&src[r..r + row_len]) {
                    *a += i32::from(v) * k;
                }
            }
            for (o, &a) in out_row.iter_mut().zip(&acc) {
                *o = clip8(a);
            }
        }
        out
    }
}

/// Interleaved RGB (`h` rows of `w` pixels, 3 bytes each) to planar float CHW, each byte `v`
/// becoming `v / 255` (the reference's `ToTensor`). Panics if `img_u8_hwc.len() != w·h·3`.
pub fn to_chw_f32(img_u8_hwc: &[u8], w: u32, h: u32) -> Vec<f32> {
    let plane = w as usize * h as usize;
    assert_eq!(
        img_u8_hwc.len(),
        plane * 3,
        "to_chw_f32: buffer of {} bytes is not {w}x{h}x3",
        img_u8_hwc.len()
    );
    let mut out = vec![0f32; plane * 3];
    let (r, gb) = out.split_at_mut(plane);
    let (g, b) = gb.split_at_mut(plane);
    for (i, px) in img_u8_hwc.chunks_exact(3).enumerate() {
        r[i] = f32::from(px[0]) / 255.0;
        g[i] = f32::from(px[1]) / 255.0;
        b[i] = f32::from(px[2]) / 255.0;
    }
    out
}

/// The reference loader's whole image path for a set of views: `images` are `(RGB HWC bytes,
/// width, height)`. The target size comes from the **first** view via `res`; every view is
/// LANCZOS-resized to it (views already at that size are used as they are) and converted to
/// `v / 255`. Returns the flat `[N, 3, H, W]` tensor and `(W, H)`.
pub fn preprocess_views(
    images: &[(Vec<u8>, u32, u32)],
    res: &Resolution,
) -> Result<(Vec<f32>, u32, u32), PreprocessError> {
    let (_, fw, fh) = images.first().ok_or(PreprocessError::NoImages)?;
    for (i, (buf, w, h)) in images.iter().enumerate() {
        let want = *w as usize * *h as usize * 3;
        if *w == 0 || *h == 0 || buf.len() != want {
            return Err(PreprocessError::BadView {
                view: i,
                width: *w,
                height: *h,
                len: buf.len(),
                expected: want,
            });
        }
    }
    let (tw, th) = res.target_size(*fw, *fh)?;
    // Views in parallel: the decode before is, and a serial resize left the other cores idle
    // between a sample's decode and its forward pass.
    let planes: Vec<Vec<f32>> = images
        .par_iter()
        .map(|(buf, w, h)| {
            if (*w, *h) == (tw, th) {
                to_chw_f32(buf, tw, th)
            } else {
                to_chw_f32(&resize_lanczos_u8(buf, *w, *h, 3, tw, th), tw, th)
            }
        })
        .collect();
    Ok((planes.concat(), tw, th))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::safetensors::SafeTensors;

    /// Root of the golden data (layout of `shared/golden/`): `$OTT3R_GOLDEN`, else the repo
    /// copy, since users' clones have no `../shared`.
    fn golden_file(rel: &str) -> std::path::PathBuf {
        let root = std::env::var_os("OTT3R_GOLDEN")
            .map(std::path::PathBuf::from)
            .unwrap_or_else(|| concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/golden").into());
        root.join(rel)
    }

    fn golden(rel: &str) -> SafeTensors {
        let path = golden_file(rel);
        SafeTensors::open(&path).unwrap_or_else(|e| {
            panic!(
                "golden file {} is required (set OTT3R_GOLDEN to its root): {e}",
                path.display()
            )
        })
    }

    #[test]
    fn target_size_table_matches_reference() {
        let st = golden("metrics/preprocess_target_size.safetensors");
        let name = "table_Worig_Horig_Wtarget_Htarget";
        let shape = st.shape(name).unwrap();
        assert_eq!(shape.len(), 2, "{name}: shape {shape:?}");
        assert_eq!(shape[1], 4, "{name}: shape {shape:?}");
        assert!(shape[0] > 0, "{name}: empty table");
        let table = st.i64s(name).unwrap();
        let u = |v: i64| u32::try_from(v).unwrap();
        for row in table.chunks_exact(4) {
            let got = budget_target_size(u(row[0]), u(row[1]), PI3_PIXEL_BUDGET, PI3_PATCH);
            assert_eq!(
                got,
                (u(row[2]), u(row[3])),
                "{}x{}: got {got:?}",
                row[0],
                row[1]
            );
        }
    }

    #[test]
    fn readme_examples() {
        for ((w, h), want) in [
            ((1920, 1080), (672, 378)),
            ((640, 480), (574, 434)),
            ((512, 512), (504, 504)),
            ((300, 200), (616, 406)),
            ((14, 14), (504, 504)),
            ((1000, 1), (15974, 14)),
        ] {
            assert_eq!(
                budget_target_size(w, h, PI3_PIXEL_BUDGET, 14),
                want,
                "{w}x{h}"
            );
        }
        // An extreme aspect rounds the short side to zero patches, which is forced up to one.
        let (w, h) = budget_target_size(100_000, 1, PI3_PIXEL_BUDGET, 14);
        assert_eq!(h, 14);
        assert!(w % 14 == 0 && w > 0);
    }

    /// Golden bytes of one `[3, H, W]` view back to HWC u8; every value is exactly `k/255`.
    fn chw_to_hwc_u8(chw: &[f64], w: usize, h: usize) -> Vec<u8> {
        let plane = w * h;
        let mut out = vec![0u8; plane * 3];
        for c in 0..3 {
            for i in 0..plane {
                let v = chw[c * plane + i] * 255.0;
                let k = v.round();
                assert!(
                    (v - k).abs() < 1e-3 && (0.0..=255.0).contains(&k),
                    "not k/255: {v}"
                );
                out[i * 3 + c] = k as u8;
            }
        }
        out
    }

    /// (values differing, largest difference in LSB).
    fn lsb_diff(a: &[u8], b: &[u8]) -> (usize, u8) {
        assert_eq!(a.len(), b.len());
        a.iter().zip(b).fold((0, 0), |(n, m), (&x, &y)| {
            let d = x.abs_diff(y);
            (n + usize::from(d != 0), m.max(d))
        })
    }

    #[test]
    fn lanczos_resize_matches_pil() {
        let st = golden("metrics/preprocess_resize.safetensors");
        let load = |name: &str| {
            let s = st.shape(name).unwrap();
            assert_eq!(s.len(), 3, "{name}: shape {s:?}");
            assert_eq!(s[2], 3, "{name}: shape {s:?}");
            let (h, w) = (u32::try_from(s[0]).unwrap(), u32::try_from(s[1]).unwrap());
            (st.u8s(name).unwrap(), w, h)
        };
        let images = vec![
            load("input.image0_uint8_HWC"),
            load("input.image1_uint8_HWC"),
        ];
        // The budget is the golden set's (`preprocess_resize_pixel_limit` in its manifest), the
        // expected size the shape of its output.
        let manifest: serde_json::Value =
            serde_json::from_slice(&std::fs::read(golden_file("metrics/manifest.json")).unwrap())
                .unwrap();
        let pixels = manifest["preprocess_resize_pixel_limit"]
            .as_u64()
            .expect("metrics/manifest.json: preprocess_resize_pixel_limit");
        let res = Resolution::Budget { pixels };
        let (tw, th) = res.target_size(images[0].1, images[0].2).unwrap();
        let out_shape = st.shape("output.imgs").unwrap();
        assert_eq!(
            out_shape,
            vec![images.len(), 3, th as usize, tw as usize],
            "target from the first image under the budget: output.imgs shape"
        );
        let want = st.f64s("output.imgs").unwrap();
        let plane = 3 * tw as usize * th as usize;

        let (tensor, w, h) = preprocess_views(&images, &res).unwrap();
        assert_eq!((w, h), (tw, th));
        assert_eq!(tensor.len(), want.len());

        for (i, (buf, w0, h0)) in images.iter().enumerate() {
            let ref_u8 = chw_to_hwc_u8(&want[i * plane..(i + 1) * plane], tw as usize, th as usize);
            let ours = resize_lanczos_u8(buf, *w0, *h0, 3, tw, th);
            let (n, max) = lsb_diff(&ours, &ref_u8);
            eprintln!(
                "view {i} ({w0}x{h0} -> {tw}x{th}): {n} of {} values differ, max {max} LSB",
                ours.len()
            );
            assert_eq!(
                (n, max),
                (0, 0),
                "view {i}: PIL LANCZOS bytes must match exactly"
            );
            // The float tensor is exactly the bytes over 255.
            let chw = to_chw_f32(&ours, tw, th);
            assert_eq!(&tensor[i * plane..(i + 1) * plane], &chw[..]);
            for (a, b) in chw.iter().zip(&want[i * plane..(i + 1) * plane]) {
                assert_eq!(f64::from(*a), *b);
            }
        }
    }

    /// Deterministic test pattern with structure in both axes.
    fn pattern(w: u32, h: u32, ch: u32) -> Vec<u8> {
        (0..w * h * ch)
            .map(|i| ((i.wrapping_mul(2_654_435_761) >> 13) % 256) as u8)
            .collect()
    }

    #[test]
    fn the_blocked_passes_give_the_per_pixel_bytes() {
        // Down and up, both axes or one, heights below, at and above a block of rows, every
        // channel layout (the generic one included), and a high-contrast pattern whose
        // Lanczos overshoot exercises the clamping.
        let sizes = [
            ((640, 480), (112, 84)),
            ((640, 480), (518, 392)),
            ((37, 5), (11, 3)),
            ((16, 16), (16, 7)),
            ((9, 33), (31, 33)),
            ((50, 17), (13, 40)),
        ];
        for ((w0, h0), (w1, h1)) in sizes {
            for ch in [1, 3, 4, 5] {
                let img = pattern(w0, h0, ch);
                let want = resize_lanczos_u8_per_pixel(&img, w0, h0, ch, w1, h1);
                let got = resize_lanczos_u8(&img, w0, h0, ch, w1, h1);
                assert_eq!(got.len(), want.len());
                assert!(
                    got == want,
                    "{w0}x{h0}x{ch} -> {w1}x{h1}: {:?} bytes differ",
                    lsb_diff(&got, &want)
                );
            }
        }
    }

    #[test]
    fn same_size_is_identity() {
        let img = pattern(23, 17, 3);
        assert_eq!(resize_lanczos_u8(&img, 23, 17, 3, 23, 17), img);
        // With only one axis changing, the other must not be touched.
        let img = pattern(20, 9, 1);
        let down = resize_lanczos_u8(&img, 20, 9, 1, 20, 4);
        assert_eq!(down.len(), 20 * 4);
        let (t, _, _) = preprocess_views(
            &[(pattern(28, 14, 3), 28, 14)],
            &Resolution::Fixed {
                width: 28,
                height: 14,
            },
        )
        .unwrap();
        assert_eq!(t, to_chw_f32(&pattern(28, 14, 3), 28, 14));
    }

    #[test]
    fn constant_image_stays_constant() {
        for v in [0u8, 1, 77, 128, 254, 255] {
            let img = vec![v; 31 * 19 * 3];
            for (w1, h1) in [(7, 5), (100, 60), (31, 50), (12, 19), (1, 1)] {
                let out = resize_lanczos_u8(&img, 31, 19, 3, w1, h1);
                assert_eq!(out.len(), (w1 * h1 * 3) as usize);
                assert!(out.iter().all(|&x| x == v), "{v} -> {w1}x{h1}");
            }
        }
    }

    #[test]
    fn weights_sum_to_one_in_fixed_point() {
        for (n_in, n_out) in [(200, 126), (37, 126), (29, 84), (5, 3), (3, 5), (1000, 7)] {
            let t = Taps::lanczos(n_in, n_out);
            for i in 0..n_out {
                let (lo, w) = t.window(i);
                assert!(lo + w.len() <= n_in && !w.is_empty());
                let s: i32 = w.iter().sum();
                assert!(
                    (s - (1 << PRECISION_BITS)).abs() <= w.len() as i32,
                    "{n_in}->{n_out}"
                );
            }
        }
    }

    #[test]
    fn fixed_resolution_validation() {
        let ok = Resolution::Fixed {
            width: 518,
            height: 294,
        };
        assert_eq!(ok.target_size(1000, 10), Ok((518, 294)));
        for (width, height) in [(500, 294), (518, 300), (0, 14), (14, 0)] {
            let r = Resolution::Fixed { width, height };
            let e = r.validate().unwrap_err().to_string();
            assert!(e.contains("multiple of the 14-pixel patch"), "{e}");
            assert!(r.target_size(100, 100).is_err());
            let imgs = [(vec![0u8; 100 * 100 * 3], 100, 100)];
            assert!(preprocess_views(&imgs, &r).is_err());
        }
        assert!(Resolution::Budget { pixels: 0 }.validate().is_err());
        assert_eq!(
            Resolution::default().target_size(1920, 1080),
            Ok((672, 378))
        );
    }

    #[test]
    fn preprocess_views_rejects_bad_input() {
        let res = Resolution::default();
        assert!(preprocess_views(&[], &res).is_err());
        let e = preprocess_views(&[(vec![0; 10], 4, 4)], &res)
            .unwrap_err()
            .to_string();
        assert!(e.contains("view 0"), "{e}");
    }

    #[test]
    fn chw_layout() {
        let img = [255u8, 0, 51, 0, 255, 102];
        let t = to_chw_f32(&img, 2, 1);
        assert_eq!(t, vec![1.0, 0.0, 0.0, 1.0, 0.2, 0.4]);
    }
}
