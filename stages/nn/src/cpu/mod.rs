//! CPU kernels for inference in f32, where burn flex's generic ones leave most of the time on
//! the table (measured: `cargo bench -p ott3r-nn --bench kernels`): attention
//! ([`attention::attention`]) and GELU ([`gelu::gelu`]).
//!
//! They work on the tensors' host data and return new tensors, so they have no backward pass:
//! [`applies`] keeps them to the flex device without autodiff (training keeps burn's ops) and
//! to f32 (other precisions keep burn's). The inner loops have a portable form and an AVX2 +
//! FMA form in intrinsics ([`avx2`]), taken where the CPU has them.

pub mod attention;
mod attention_train;
#[cfg(target_arch = "x86_64")]
mod avx2;
mod dense;
pub mod fused_block;
pub mod gelu;
pub mod phase;

use burn::tensor::{DType, Device, Tensor, TensorData};

/// Whether the kernels here serve a tensor: on burn flex, without autodiff, in f32.
pub fn applies<const D: usize>(x: &Tensor<D>) -> bool {
    let dev = x.device();
    dev == Device::flex() && !dev.is_autodiff() && x.dtype() == DType::F32
}

/// Whether this CPU runs the AVX2 + FMA versions.
pub(crate) fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

pub(crate) fn f32s(d: &TensorData) -> &[f32] {
    d.as_slice::<f32>()
        .expect("CPU kernel inputs are f32 (checked by `applies`)")
}

/// ln 2 in two parts (the high part has trailing zero bits, so `n · EXP_LN2_HI` is exact).
pub(crate) const EXP_LN2_HI: f32 = 0.693_145_75;
pub(crate) const EXP_LN2_LO: f32 = 1.428_606_8e-6;
/// Taylor coefficients of `e^r` from r⁷ down to r⁰, for Horner's rule.
pub(crate) const EXP_TAYLOR: [f32; 8] = [
    1.0 / 5040.0,
    1.0 / 720.0,
    1.0 / 120.0,
    1.0 / 24.0,
    1.0 / 6.0,
    0.5,
    1.0,
    1.0,
];

/// `e^x` for `x` in [−87, 88] within about 2 ulp; 0 below −87, where `e^x` < 2e-38 (f32's
/// subnormals are not worth their cost here).
///
/// `e^x = 2^n · e^r` with `n = round(x / ln 2)`, `r = x − n·ln 2 ∈ [−ln2/2, ln2/2]` (ln 2
/// split in two parts so `r` is exact in f32), and `e^r` from its Taylor series to r⁷ (the
/// next term is below 5e-9 of the result). Branch-free, so loops over it vectorise.
#[inline(always)]
pub(crate) fn exp_f32(x: f32) -> f32 {
    let below = x < -87.0;
    let x = if below { -87.0 } else { x };
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = (x - n * EXP_LN2_HI) - n * EXP_LN2_LO;
    let mut p = EXP_TAYLOR[0];
    for &c in &EXP_TAYLOR[1..] {
        p = p * r + c;
    }
    // 2^n for n in [−126, 127]: the exponent field alone.
    let two_n = f32::from_bits(((n as i32 + 127) as u32) << 23);
    if below {
        0.0
    } else {
        p * two_n
    }
}

/// The scalar GELU kernel, shared by [`gelu`]'s portable loop and [`avx2`]'s tail (kept here
/// so neither module imports the other).
///
/// The polynomial `P(t)` of the erfc fit (Numerical Recipes `erfcc`), highest power first.
pub(crate) const ERFC_CHEBYSHEV: [f32; 10] = [
    0.170_872_77,
    -0.822_152_23,
    1.488_515_9,
    -1.135_204,
    0.278_868_07,
    -0.186_288_06,
    0.096_784_18,
    0.374_091_96,
    1.000_023_7,
    -1.265_512_2,
];

/// `erfc(−x/√2)` from the Chebyshev fit, and `z² = x²/2` (GELU and its derivative share both).
#[inline(always)]
fn erfc_of_minus_x_over_sqrt2(x: f32) -> (f32, f32) {
    let z = -x * std::f32::consts::FRAC_1_SQRT_2;
    let a = z.abs();
    let t = 1.0 / (1.0 + 0.5 * a);
    let mut p = ERFC_CHEBYSHEV[0];
    for &c in &ERFC_CHEBYSHEV[1..] {
        p = p * t + c;
    }
    let tail = t * exp_f32(-a * a + p);
    (if z >= 0.0 { tail } else { 2.0 - tail }, a * a)
}

/// `½·x·erfc(−x/√2)`.
#[inline(always)]
pub(crate) fn gelu_one(x: f32) -> f32 {
    0.5 * x * erfc_of_minus_x_over_sqrt2(x).0
}

/// `GELU′(x) = Φ(x) + x·φ(x)`, Φ from the same erfc fit as [`gelu_one`].
#[inline(always)]
pub(crate) fn gelu_grad_one(x: f32) -> f32 {
    let (erfc, z2) = erfc_of_minus_x_over_sqrt2(x);
    0.5 * erfc + x * 0.398_942_3 * exp_f32(-z2)
}

/// `row ← exp(row − shift)`; returns `Σ row`.
pub(crate) fn exp_shifted_sum(row: &mut [f32], shift: f32) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { avx2::exp_shifted_sum(row, shift) };
    }
    let mut sum = 0f32;
    for x in row.iter_mut() {
        *x = exp_f32(*x - shift);
        sum += *x;
    }
    sum
}

/// `dg ← dg ⊙ GELU′(h)`.
pub(crate) fn gelu_grad_mul(h: &[f32], dg: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { avx2::gelu_grad_mul(h, dg) };
    }
    for (g, &x) in dg.iter_mut().zip(h) {
        *g *= gelu_grad_one(x);
    }
}

/// GELU of every element of a slice in place, on all cores.
pub(crate) fn gelu_in_place(v: &mut [f32]) {
    gelu::gelu_slices(v);
}

/// A small deterministic generator for the kernels' tests: uniform in [−0.5, 0.5).
#[cfg(test)]
pub(crate) fn lcg(seed: &mut u64) -> f32 {
    *seed = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    ((*seed >> 40) as f32 / (1u64 << 24) as f32) - 0.5
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_exponential_is_within_two_ulp() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x <= 88.0 {
            let (ours, exact) = (exp_f32(x) as f64, (x as f64).exp());
            worst = worst.max(((ours - exact) / exact).abs());
            x += 1e-3;
        }
        assert!(worst < 2.5e-7, "worst relative error {worst:e}");
        assert_eq!(exp_f32(0.0), 1.0);
        assert_eq!(exp_f32(-87.5), 0.0);
        assert_eq!(exp_f32(-1e4), 0.0);
        assert!(exp_f32(f32::NAN).is_nan(), "NaN stays NaN");
    }

    #[test]
    fn serves_only_cpu_f32_inference() {
        let dev = Device::flex();
        let q = Tensor::<4>::zeros([1, 1, 2, 2], &dev);
        assert!(applies(&q));
        assert!(!applies(&q.clone().cast(DType::F16)));
        #[cfg(feature = "autodiff")]
        assert!(!applies(&Tensor::<4>::zeros(
            [1, 1, 2, 2],
            &dev.clone().autodiff()
        )));
    }
}
