//! GELU (erf form), `x·Φ(x) = ½·x·erfc(−x/√2)`, on all cores.
//!
//! burn flex evaluates it one element at a time with the C library's scalar `erf`, on the
//! calling thread only: 8% of a pi3 pass on 2 cores, with the other core idle. Here `erfc` is
//! the Chebyshev fit of Press et al. (Numerical Recipes, §6.2: fractional error below 1.2e-7
//! everywhere), `erfc(z) = t·exp(−z² + P(t))` with `t = 1/(1 + z/2)` for `z ≥ 0` and
//! `2 − erfc(−z)` below, so GELU keeps that relative accuracy on both sides (also in the tail
//! `x → −∞`, where `1 + erf` would cancel). Branch-free, vectorised, on rayon in blocks.

use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use super::gelu_one;

/// Values per parallel task.
const BLOCK: usize = 1 << 16;

/// GELU of every element (callers check [`super::applies`]).
pub fn gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let (dev, shape) = (x.device(), x.shape());
    let mut v: Vec<f32> = x
        .into_data()
        .try_into_vec::<f32>()
        .expect("GELU input is f32 (checked by `applies`)");
    gelu_slices(&mut v);
    Tensor::from_data(TensorData::new(v, shape), &dev)
}

/// GELU in place over a slice, in parallel blocks.
pub(crate) fn gelu_slices(v: &mut [f32]) {
    v.par_chunks_mut(BLOCK).for_each(gelu_slice);
}

fn gelu_slice(c: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if super::has_avx2_fma() {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { super::avx2::gelu(c) };
    }
    for x in c {
        *x = gelu_one(*x);
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::activation::gelu as burn_gelu;
    use burn::tensor::{Device, Distribution, Tensor};

    use super::*;

    /// Against the exact value in f64, relative to the value itself (not only to the
    /// largest value: the negative tail must not cancel). Rounding `x/√2` to f32 alone moves
    /// `e^(−z²)` by up to `z²·1.2e-7` relatively (burn's `erf(x/√2)` shares it), so the bound
    /// grows with z².
    #[test]
    fn gelu_is_accurate_relative_to_each_value() {
        let exact = |x: f64| 0.5 * x * erfc_f64(-x / std::f64::consts::SQRT_2);
        let xs: Vec<f32> = (0..)
            .map(|i| -12.0 + i as f32 * 1.3e-3)
            .take_while(|&x| x < 12.0)
            .collect();
        // The portable form and the one this CPU runs (the AVX2 form where it has it).
        let mut sliced = xs.clone();
        gelu_slice(&mut sliced);
        for (form, got) in [
            (
                "portable",
                xs.iter().map(|&x| gelu_one(x)).collect::<Vec<_>>(),
            ),
            ("gelu_slice", sliced),
        ] {
            let mut worst = 0f64;
            for (&x, &g) in xs.iter().zip(&got) {
                let e = exact(x as f64);
                if e != 0.0 {
                    let z2 = (x as f64).powi(2) / 2.0;
                    worst = worst.max(((g as f64 - e) / e).abs() / (1.0 + z2));
                }
            }
            assert!(
                worst < 5e-7,
                "{form}: worst relative error over (1 + z²): {worst:e}"
            );
        }
        let mut special = [0.0, f32::NAN, 100.0, -100.0, 0.0, 0.0, 0.0, 0.0, f32::NAN];
        gelu_slice(&mut special);
        for got in [
            [
                gelu_one(0.0),
                gelu_one(f32::NAN),
                gelu_one(100.0),
                gelu_one(-100.0),
            ],
            [special[0], special[1], special[2], special[3]],
        ] {
            assert_eq!(got[0], 0.0);
            assert!(got[1].is_nan());
            assert_eq!(got[2], 100.0);
            assert_eq!(got[3], -0.0);
        }
        assert!(special[8].is_nan(), "the scalar tail keeps NaN too");
    }

    /// erfc in f64 by its continued fraction (x > 2) or series (below): a reference with
    /// errors far below f32's.
    fn erfc_f64(x: f64) -> f64 {
        if x < 0.0 {
            return 2.0 - erfc_f64(-x);
        }
        if x < 2.0 {
            // erf(x) = 2/√π · Σ (−1)ⁿ x^(2n+1) / (n! (2n+1))
            let (mut term, mut sum, mut n) = (x, x, 0.0);
            while term.abs() > 1e-18 * sum.abs() {
                n += 1.0;
                term *= -x * x / n;
                sum += term / (2.0 * n + 1.0);
            }
            return 1.0 - 2.0 / std::f64::consts::PI.sqrt() * sum;
        }
        // erfc(x) = e^(−x²)/√π · 1/(x + ½/(x + 1/(x + 3/2/(x + ...))))
        let mut f = x;
        for k in (1..200).rev() {
            f = x + (k as f64 / 2.0) / f;
        }
        (-x * x).exp() / std::f64::consts::PI.sqrt() / f
    }

    #[test]
    fn matches_burns_gelu_on_a_tensor() {
        let dev = Device::flex();
        let x = Tensor::<3>::random([3, 70_001, 2], Distribution::Normal(0.0, 3.0), &dev);
        let ours = gelu(x.clone());
        assert_eq!(ours.dims(), [3, 70_001, 2]);
        let worst = (ours - burn_gelu(x)).abs().max().into_scalar::<f32>();
        assert!(worst < 1e-5, "max difference {worst}");
    }
}
