//! The AVX2 + FMA forms of the kernels' inner loops, in explicit intrinsics.
//!
//! The portable loops (with [`super::exp_f32`]) do not vectorise: Rust's saturating `as i32`
//! cast and `floor` kept the compiled exponential scalar (`vcvttss2si` and `cmov` per element,
//! no FMA, seen in the disassembly of the release build), so softmax and GELU ran one element
//! at a time in spite of eight-lane source. Here each step is one instruction on eight lanes.
//!
//! Every function needs a CPU with AVX2 and FMA ([`super::has_avx2_fma`]), hence `unsafe`.

use std::arch::x86_64::*;

use super::{exp_f32, ERFC_CHEBYSHEV, EXP_LN2_HI, EXP_LN2_LO, EXP_TAYLOR};

/// `e^x` on eight lanes, the algorithm of [`exp_f32`]: 0 below −87, NaN kept; for
/// `x ≤ 88` (softmax and GELU only pass arguments ≤ 1.3).
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn exp8(x: __m256) -> __m256 {
    let below = _mm256_cmp_ps::<_CMP_LT_OQ>(x, _mm256_set1_ps(-87.0));
    // `max` returns its second operand when either is NaN: a NaN argument stays NaN.
    let x = _mm256_max_ps(_mm256_set1_ps(-87.0), x);
    let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
        x,
        _mm256_set1_ps(std::f32::consts::LOG2_E),
    ));
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(EXP_LN2_HI), x);
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(EXP_LN2_LO), r);
    let mut p = _mm256_set1_ps(EXP_TAYLOR[0]);
    for &c in &EXP_TAYLOR[1..] {
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
    }
    // 2^n from the exponent field; n ∈ [−126, 127] (a NaN's lanes give 1.0 here, and p is NaN).
    let biased = _mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127));
    let two_n = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(biased));
    _mm256_andnot_ps(below, _mm256_mul_ps(p, two_n))
}

/// `row ← exp(row − max(row))`; returns `1 / Σ row`. A NaN score is skipped by the max and
/// kept by the exponential (its row's sum, and so the row's output, become NaN).
#[target_feature(enable = "avx2,fma")]
pub(crate) fn softmax_numerators(row: &mut [f32]) -> f32 {
    let (body, tail) = row.split_at_mut(row.len() / 8 * 8);
    let mut vmax = _mm256_set1_ps(f32::NEG_INFINITY);
    for c in body.chunks_exact(8) {
        // SAFETY: `c` holds 8 floats.
        let x = unsafe { _mm256_loadu_ps(c.as_ptr()) };
        // `max(x, m)` returns m when x is NaN.
        vmax = _mm256_max_ps(x, vmax);
    }
    let mut lanes = [0f32; 8];
    // SAFETY: `lanes` holds 8 floats.
    unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), vmax) };
    let mut max = lanes.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for &x in tail.iter() {
        max = max.max(x);
    }
    // Safe to call: this function is compiled for the same target features.
    exp_shifted_sum(row, max).recip()
}

/// `row ← exp(row − shift)`; returns `Σ row` (attention's softmax numerators from a known
/// row maximum or log-sum-exp).
#[target_feature(enable = "avx2,fma")]
pub(crate) fn exp_shifted_sum(row: &mut [f32], shift: f32) -> f32 {
    let (body, tail) = row.split_at_mut(row.len() / 8 * 8);
    let vs = _mm256_set1_ps(shift);
    let (mut s0, mut s1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
    let mut pairs = body.chunks_exact_mut(16);
    for c in &mut pairs {
        // SAFETY: `c` holds 16 floats.
        unsafe {
            let e0 = exp8(_mm256_sub_ps(_mm256_loadu_ps(c.as_ptr()), vs));
            let e1 = exp8(_mm256_sub_ps(_mm256_loadu_ps(c.as_ptr().add(8)), vs));
            _mm256_storeu_ps(c.as_mut_ptr(), e0);
            _mm256_storeu_ps(c.as_mut_ptr().add(8), e1);
            s0 = _mm256_add_ps(s0, e0);
            s1 = _mm256_add_ps(s1, e1);
        }
    }
    for c in pairs.into_remainder().chunks_exact_mut(8) {
        // SAFETY: `c` holds 8 floats.
        unsafe {
            let e = exp8(_mm256_sub_ps(_mm256_loadu_ps(c.as_ptr()), vs));
            _mm256_storeu_ps(c.as_mut_ptr(), e);
            s0 = _mm256_add_ps(s0, e);
        }
    }
    let mut lanes = [0f32; 8];
    // SAFETY: `lanes` holds 8 floats.
    unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), _mm256_add_ps(s0, s1)) };
    let mut sum: f32 = lanes.iter().sum();
    for x in tail.iter_mut() {
        *x = exp_f32(*x - shift);
        sum += *x;
    }
    sum
}

/// `dg ← dg ⊙ GELU′(h)` with `GELU′(h) = Φ(h) + h·φ(h)`, Φ from the erfc fit of
/// [`super::gelu_one`] and `φ(h) = e^(−h²/2)/√(2π)`.
#[target_feature(enable = "avx2,fma")]
pub(crate) fn gelu_grad_mul(h: &[f32], dg: &mut [f32]) {
    let n = h.len().min(dg.len()) / 8 * 8;
    let sign = _mm256_set1_ps(-0.0);
    let one = _mm256_set1_ps(1.0);
    let half = _mm256_set1_ps(0.5);
    let inv_sqrt_2pi = _mm256_set1_ps(0.398_942_3);
    for i in (0..n).step_by(8) {
        // SAFETY: i + 8 <= n <= both lengths.
        unsafe {
            let x = _mm256_loadu_ps(h.as_ptr().add(i));
            let z = _mm256_mul_ps(x, _mm256_set1_ps(-std::f32::consts::FRAC_1_SQRT_2));
            let a = _mm256_andnot_ps(sign, z);
            let t = _mm256_div_ps(one, _mm256_fmadd_ps(half, a, one));
            let mut p = _mm256_set1_ps(ERFC_CHEBYSHEV[0]);
            for &k in &ERFC_CHEBYSHEV[1..] {
                p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(k));
            }
            let tail_v = _mm256_mul_ps(t, exp8(_mm256_fnmadd_ps(a, a, p)));
            let nonneg = _mm256_cmp_ps::<_CMP_GE_OQ>(z, _mm256_setzero_ps());
            let erfc = _mm256_blendv_ps(_mm256_sub_ps(_mm256_set1_ps(2.0), tail_v), tail_v, nonneg);
            let cdf = _mm256_mul_ps(half, erfc);
            // e^(−h²/2) = e^(−a²).
            let pdf = _mm256_mul_ps(
                inv_sqrt_2pi,
                exp8(_mm256_mul_ps(_mm256_sub_ps(_mm256_setzero_ps(), a), a)),
            );
            let d = _mm256_fmadd_ps(x, pdf, cdf);
            let g = _mm256_loadu_ps(dg.as_ptr().add(i));
            _mm256_storeu_ps(dg.as_mut_ptr().add(i), _mm256_mul_ps(g, d));
        }
    }
    for i in n..h.len().min(dg.len()) {
        dg[i] *= super::gelu_grad_one(h[i]);
    }
}

/// GELU `½·x·erfc(−x/√2)` in place, the algorithm of [`super::gelu_one`].
#[target_feature(enable = "avx2,fma")]
pub(crate) fn gelu(c: &mut [f32]) {
    let (body, tail) = c.split_at_mut(c.len() / 8 * 8);
    let sign = _mm256_set1_ps(-0.0);
    let one = _mm256_set1_ps(1.0);
    let half = _mm256_set1_ps(0.5);
    for ch in body.chunks_exact_mut(8) {
        // SAFETY: `ch` holds 8 floats.
        let x = unsafe { _mm256_loadu_ps(ch.as_ptr()) };
        let z = _mm256_mul_ps(x, _mm256_set1_ps(-std::f32::consts::FRAC_1_SQRT_2));
        let a = _mm256_andnot_ps(sign, z);
        // A true division: a reciprocal estimate would cost the fit its 1.2e-7.
        let t = _mm256_div_ps(one, _mm256_fmadd_ps(half, a, one));
        let mut p = _mm256_set1_ps(ERFC_CHEBYSHEV[0]);
        for &k in &ERFC_CHEBYSHEV[1..] {
            p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(k));
        }
        let tail_v = _mm256_mul_ps(t, exp8(_mm256_fnmadd_ps(a, a, p)));
        // erfc(z) = tail for z ≥ 0, 2 − tail below (a NaN z compares false: 2 − NaN is NaN).
        let nonneg = _mm256_cmp_ps::<_CMP_GE_OQ>(z, _mm256_setzero_ps());
        let erfc = _mm256_blendv_ps(_mm256_sub_ps(_mm256_set1_ps(2.0), tail_v), tail_v, nonneg);
        let y = _mm256_mul_ps(_mm256_mul_ps(half, x), erfc);
        // SAFETY: as above.
        unsafe { _mm256_storeu_ps(ch.as_mut_ptr(), y) };
    }
    for x in tail {
        *x = super::gelu_one(*x);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn exp_lanes(xs: &[f32; 8]) -> [f32; 8] {
        let mut out = [0f32; 8];
        // SAFETY: only called when the CPU has AVX2 + FMA; both arrays hold 8 floats.
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), exp8(_mm256_loadu_ps(xs.as_ptr()))) };
        out
    }

    #[test]
    fn the_eight_lane_exponential_is_within_two_ulp() {
        if !super::super::has_avx2_fma() {
            eprintln!("skipped: this CPU has no AVX2 + FMA");
            return;
        }
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x <= 88.0 {
            let xs: [f32; 8] = std::array::from_fn(|i| x + i as f32 * 1.25e-4);
            for (got, &x) in exp_lanes(&xs).iter().zip(&xs) {
                let exact = (x as f64).exp();
                worst = worst.max(((*got as f64 - exact) / exact).abs());
            }
            x += 1e-3;
        }
        assert!(worst < 2.5e-7, "worst relative error {worst:e}");
        let got = exp_lanes(&[
            0.0,
            -87.5,
            -1e4,
            f32::NAN,
            f32::NEG_INFINITY,
            1.0,
            -1.0,
            88.0,
        ]);
        assert_eq!(got[..3], [1.0, 0.0, 0.0]);
        assert!(got[3].is_nan(), "NaN stays NaN");
        assert_eq!(got[4], 0.0);
        assert!(
            (got[5] - std::f32::consts::E).abs() < 1e-6
                && (got[6] - 1.0 / std::f32::consts::E).abs() < 1e-7
        );
        assert!(got[7].is_finite());
    }
}
