//! Attention for inference on the CPU in f32: `softmax(q·kᵀ/√d)·v` in blocks of query rows.
//!
//! burn flex's flash kernel walks the keys in tiles of 64, re-packs the query block for every
//! tile and runs its online softmax one score at a time with the C library's scalar `expf`:
//! on pi3 at 518x224 it took about a quarter of a pass for a tenth of the FLOPs. Here each
//! task takes one head and a block of query rows, forms that block's scores against all keys
//! (one gemm call, at most [`SCORE_BLOCK`] floats, so they stay in cache), exponentiates them
//! with a polynomial on eight lanes (AVX2 + FMA where the CPU has them), and
//! multiplies by v (one more gemm call). Blocks of all heads run in parallel on rayon.
//!
//! Used by [`crate::block::bounded_attention`] where [`super::applies`].

use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use super::exp_f32;

/// Most scores one block forms (1 MiB of f32). Every block packs all of its head's keys
/// again for gemm, so small blocks cost more than they gain from cache: on the 2-core dev
/// machine (512 KiB L2 per core) 2^16 scores per block were 1.0-1.4x slower than 2^18 at pi3's
/// shapes, and 2^19 no faster (kernels bench).
pub const SCORE_BLOCK: usize = 1 << 18;

/// `softmax(q·kᵀ/√d)·v` for `q [B, H, Lq, d]`, `k [B, H, Lk, d]`, `v [B, H, Lk, dv]`.
pub fn attention(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>) -> Tensor<4> {
    let [b, h, lq, d] = q.dims();
    let [kb, kh, lk, kd] = k.dims();
    let [vb, vh, vl, dv] = v.dims();
    assert!(
        [kb, kh, kd] == [b, h, d] && [vb, vh, vl] == [b, h, lk],
        "attention shapes: q {:?}, k {:?}, v {:?}",
        q.dims(),
        k.dims(),
        v.dims()
    );
    let dev = q.device();
    let (qd, kd_, vd) = (q.into_data(), k.into_data(), v.into_data());
    let (qs, ks, vs) = (super::f32s(&qd), super::f32s(&kd_), super::f32s(&vd));
    let mut out = vec![0f32; b * h * lq * dv];
    let rows = (SCORE_BLOCK / lk.max(1)).max(8).min(lq).max(1);
    let scale = (d as f32).sqrt().recip();
    if lk > 0 && lq > 0 {
        out.par_chunks_mut(lq * dv).enumerate().for_each(|(i, o)| {
            let (q, k, v) = (
                &qs[i * lq * d..][..lq * d],
                &ks[i * lk * d..][..lk * d],
                &vs[i * lk * dv..][..lk * dv],
            );
            o.par_chunks_mut(rows * dv).enumerate().for_each_init(
                || vec![0f32; rows * lk],
                |scores, (j, o)| {
                    let r0 = j * rows;
                    let n = o.len() / dv;
                    block(
                        &q[r0 * d..(r0 + n) * d],
                        k,
                        v,
                        o,
                        scores,
                        Dims {
                            rows: n,
                            lk,
                            d,
                            dv,
                            scale,
                        },
                    );
                },
            );
        });
    }
    Tensor::from_data(TensorData::new(out, [b, h, lq, dv]), &dev)
}

#[derive(Clone, Copy)]
struct Dims {
    rows: usize,
    lk: usize,
    d: usize,
    dv: usize,
    scale: f32,
}

/// One head's block of `rows` query rows: `o = softmax(scale·q·kᵀ)·v`.
fn block(q: &[f32], k: &[f32], v: &[f32], o: &mut [f32], scores: &mut [f32], m: Dims) {
    let s = &mut scores[..m.rows * m.lk];
    // gemm computes dst = alpha·dst + beta·(lhs·rhs); strides are (column, row).
    unsafe {
        gemm::gemm(
            m.rows,
            m.lk,
            m.d,
            s.as_mut_ptr(),
            1,
            m.lk as isize,
            false,
            q.as_ptr(),
            1,
            m.d as isize,
            // kᵀ: element (i, j) of the [d, Lk] matrix is k[j·d + i].
            k.as_ptr(),
            m.d as isize,
            1,
            0.0,
            m.scale,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    let inv_sums: Vec<f32> = s.chunks_exact_mut(m.lk).map(softmax_numerators).collect();
    unsafe {
        gemm::gemm(
            m.rows,
            m.dv,
            m.lk,
            o.as_mut_ptr(),
            1,
            m.dv as isize,
            false,
            s.as_ptr(),
            1,
            m.lk as isize,
            v.as_ptr(),
            1,
            m.dv as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    for (row, inv) in o.chunks_exact_mut(m.dv).zip(inv_sums) {
        for x in row {
            *x *= inv;
        }
    }
}

/// `row ← exp(row − max(row))`; returns `1 / Σ row`.
fn softmax_numerators(row: &mut [f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if super::has_avx2_fma() {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { super::avx2::softmax_numerators(row) };
    }
    softmax_numerators_portable(row)
}

/// The form for CPUs without AVX2 + FMA (and the reference for the tests).
fn softmax_numerators_portable(row: &mut [f32]) -> f32 {
    // NaN scores are skipped by the max (`>` is false) and kept by the exponential.
    let max = row
        .iter()
        .fold(f32::NEG_INFINITY, |m, &x| if x > m { x } else { m });
    let mut sum = 0f32;
    for x in row.iter_mut() {
        *x = exp_f32(*x - max);
        sum += *x;
    }
    sum.recip()
}

#[cfg(test)]
mod tests {
    use burn::tensor::module::attention as burn_attention;
    use burn::tensor::ops::AttentionModuleOptions;
    use burn::tensor::{Device, Distribution, Tensor};

    use super::super::applies;
    use super::*;

    /// The AVX2 form against the portable one, on rows whose lengths are not multiples of
    /// the lanes, with NaN skipped by the max and kept by its own exponential.
    #[test]
    fn both_softmax_forms_agree() {
        let mut seed = 7u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 60.0
        };
        for len in [1, 7, 8, 15, 16, 17, 33, 1000] {
            let row: Vec<f32> = (0..len).map(|_| next()).collect();
            let (mut a, mut b) = (row.clone(), row.clone());
            let (sa, sb) = (
                softmax_numerators(&mut a),
                softmax_numerators_portable(&mut b),
            );
            assert!(
                (sa - sb).abs() <= 1e-6 * sb.abs(),
                "len {len}: 1/sum {sa} vs {sb}"
            );
            for (x, y) in a.iter().zip(&b) {
                assert!(
                    (x - y).abs() <= 4e-7 * y.abs().max(f32::MIN_POSITIVE),
                    "len {len}: {x} vs {y}"
                );
            }
        }
        let mut r = vec![1.0f32; 19];
        r[3] = f32::NAN;
        r[17] = f32::NAN;
        let inv = softmax_numerators(&mut r);
        assert!(inv.is_nan() && r[3].is_nan() && r[17].is_nan());
        assert_eq!(r[0], 1.0, "the max skips NaN: the other scores are exp(0)");
    }

    /// Against burn's op, on shapes whose rows and keys are not multiples of the blocks or
    /// lanes, with large scores (softmax must subtract the row max) and blocks split over
    /// query rows (a key length large enough that a block holds fewer rows than Lq).
    #[test]
    fn matches_burns_attention() {
        let dev = Device::flex();
        for (b, h, lq, lk, d, dv, sd) in [
            (2, 3, 37, 41, 8, 8, 1.0),
            (1, 2, 30, 9000, 16, 12, 4.0),
            (1, 1, 1, 1, 4, 4, 1.0),
        ] {
            let r = |s: [usize; 4], sd: f64| {
                Tensor::<4>::random(s, Distribution::Normal(0.0, sd), &dev)
            };
            let (q, k, v) = (
                r([b, h, lq, d], sd),
                r([b, h, lk, d], sd),
                r([b, h, lk, dv], 1.0),
            );
            assert!(applies(&q));
            let ours = attention(q.clone(), k.clone(), v.clone());
            let theirs = burn_attention(q, k, v, None, None, AttentionModuleOptions::default());
            assert_eq!(ours.dims(), [b, h, lq, dv]);
            let scale = theirs.clone().abs().max().into_scalar::<f32>();
            let worst = (ours - theirs).abs().max().into_scalar::<f32>() / scale;
            // The golden parity bound is 1e-5 of the largest value; two f32 softmaxes over
            // 9000 keys with large scores agree to about 1.5e-6.
            assert!(
                worst < 5e-6,
                "[{b},{h},{lq},{lk},{d}]: max difference {worst} of the largest value"
            );
        }
    }
}
