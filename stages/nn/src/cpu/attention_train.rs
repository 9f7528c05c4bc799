//! Attention for training on the CPU in f32: a forward that keeps each query row's
//! log-sum-exp instead of its softmax row, and a backward that recomputes the softmax from it
//! (the flash-attention backward), so no `[L, L]` matrix outlives one block of query rows.
//!
//! Operands are row-strided views into the fused block's token matrices ([`super::fused_block`]):
//! one attention sequence `s` of `L` rows and one head `h` of `d` channels, so q, k, v and the
//! output are read and written in place, without the permutes a `[B, H, L, d]` layout needs.
//! One task per (sequence, head); the blocks of query rows of one task run in order, so the
//! key and value gradients accumulate without races.
//!
//! Backward, per block of query rows with `S = scale·Q·Kᵀ`, `P = exp(S − lse)`, `D = rowsum(dO ⊙ O)`:
//! `dV += Pᵀ·dO`, `dP = dO·Vᵀ`, `dS = P ⊙ (dP − D)`, `dQ = scale·dS·K`, `dK += scale·dSᵀ·Q`.

use rayon::prelude::*;

use super::dense::gemm_strided;

/// Most scores one block of query rows forms (512 KiB of f32; the backward holds two such
/// blocks, P and dP).
const SCORE_BLOCK: usize = 1 << 17;

/// A matrix of `L` rows of `d` values inside a larger row-major buffer: element `(i, j)` at
/// `ptr[i·rs + j]`.
#[derive(Clone, Copy)]
pub(crate) struct Strided {
    pub ptr: *mut f32,
    pub rs: usize,
}

// SAFETY: the kernels below give every task a disjoint set of rows × columns to write, and
// only read what no task writes (see each use).
unsafe impl Send for Strided {}
unsafe impl Sync for Strided {}

impl Strided {
    /// Row `i`, column `j` of the head at channel offset `off` in sequence starting at `row0`.
    fn at(self, row0: usize, off: usize) -> *mut f32 {
        // SAFETY: callers index inside the buffer the view was made from.
        unsafe { self.ptr.add(row0 * self.rs + off) }
    }
}

/// Shapes of one attention call over the token matrix.
#[derive(Clone, Copy, Debug)]
pub(crate) struct AttnShape {
    /// Attention sequences (`B·N` for frame attention, `B` for global).
    pub seqs: usize,
    /// Rows per sequence.
    pub len: usize,
    pub heads: usize,
    pub head_dim: usize,
}

/// Fewest query rows a block takes, however long the sequence: every block packs all of its
/// head's keys again for gemm, so at 8 rows a block (what [`SCORE_BLOCK`] alone gives at 32
/// views, L = 19,104) the packing outweighed the products. 64 rows of scores at that length are
/// 4.9 MB a buffer, which the shared L3 holds.
const MIN_ROWS: usize = 64;

/// `out[n×L] = scale·q[rows base+r0 .. +n]·k[rows base ..]ᵀ` for head `h`.
///
/// # Safety
/// The rows and head must lie inside the views; `out` holds `n·L` floats.
#[allow(clippy::too_many_arguments)]
unsafe fn scaled_scores(
    q: Strided,
    k: Strided,
    base: usize,
    r0: usize,
    h: usize,
    n: usize,
    sh: AttnShape,
    out: &mut [f32],
) {
    let (len, d) = (sh.len, sh.head_dim);
    debug_assert!(out.len() >= n * len);
    // SAFETY: the caller's contract.
    unsafe {
        gemm_strided(
            n,
            len,
            d,
            out.as_mut_ptr(),
            len,
            false,
            (q.at(base + r0, h * d), q.rs, 1),
            (k.at(base, h * d), 1, k.rs),
            (d as f32).sqrt().recip(),
            false,
        );
    }
}

fn rows_per_block(len: usize) -> usize {
    (SCORE_BLOCK / len.max(1))
        .clamp(MIN_ROWS, 512)
        .min(len.max(1))
}

/// `o = softmax(scale·q·kᵀ)·v` per (sequence, head); `lse[row·heads + h]` gets each row's
/// log-sum-exp of the scaled scores. Head `h` of q, k, v, o sits at channel `h·d` of its view.
///
/// # Safety
/// The views must address `seqs·len` rows holding every head; `o` and `lse` must not overlap
/// the inputs.
pub(crate) unsafe fn forward(
    q: Strided,
    k: Strided,
    v: Strided,
    o: Strided,
    lse: *mut f32,
    sh: AttnShape,
) {
    let AttnShape {
        seqs,
        len,
        heads,
        head_dim: d,
    } = sh;
    let rows = rows_per_block(len);
    let lse = Strided {
        ptr: lse,
        rs: heads,
    };
    (0..seqs * heads).into_par_iter().for_each_init(
        || vec![0f32; rows * len],
        |scores, task| {
            let (s, h) = (task / heads, task % heads);
            let base = s * len;
            for r0 in (0..len).step_by(rows) {
                let n = rows.min(len - r0);
                let sc = &mut scores[..n * len];
                // SAFETY: rows base+r0.. of head h are inside the views; this task alone
                // writes rows base.. of head h of `o` and `lse`.
                unsafe { scaled_scores(q, k, base, r0, h, n, sh, sc) };
                for (i, row) in sc.chunks_exact_mut(len).enumerate() {
                    let max = row
                        .iter()
                        .fold(f32::NEG_INFINITY, |m, &x| if x > m { x } else { m });
                    let sum = super::exp_shifted_sum(row, max);
                    let inv = sum.recip();
                    row.iter_mut().for_each(|x| *x *= inv);
                    // SAFETY: see above.
                    unsafe { *lse.at(base + r0 + i, h) = max + sum.ln() };
                }
                unsafe {
                    gemm_strided(
                        n,
                        d,
                        len,
                        o.at(base + r0, h * d),
                        o.rs,
                        false,
                        (sc.as_ptr(), len, 1),
                        (v.at(base, h * d), v.rs, 1),
                        1.0,
                        false,
                    );
                }
            }
        },
    );
}

/// The gradients of [`forward`]: `dq`, `dk`, `dv` are overwritten (zeroed here first).
///
/// # Safety
/// As [`forward`]; `dq`, `dk`, `dv` must be distinct from every input and from each other.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn backward(
    q: Strided,
    k: Strided,
    v: Strided,
    o: Strided,
    lse: *const f32,
    d_o: Strided,
    dq: Strided,
    dk: Strided,
    dv: Strided,
    sh: AttnShape,
) {
    let AttnShape {
        seqs,
        len,
        heads,
        head_dim: d,
    } = sh;
    let scale = (d as f32).sqrt().recip();
    let rows = rows_per_block(len);
    let lse = Strided {
        ptr: lse as *mut f32,
        rs: heads,
    };
    (0..seqs * heads).into_par_iter().for_each_init(
        || (vec![0f32; rows * len], vec![0f32; rows * len]),
        |(p_buf, dp_buf), task| {
            let (s, h) = (task / heads, task % heads);
            let base = s * len;
            // This task owns rows base..base+len, columns h·d.. of dq, dk, dv.
            // SAFETY: inside this task's region.
            unsafe { zero_rows([dk, dv], base, len, h * d, d) };
            for r0 in (0..len).step_by(rows) {
                let n = rows.min(len - r0);
                let (p, dp) = (&mut p_buf[..n * len], &mut dp_buf[..n * len]);
                // SAFETY (all calls below): reads of q, k, v, o, d_o, lse inside the views;
                // writes only to this task's region of dq, dk, dv.
                unsafe { scaled_scores(q, k, base, r0, h, n, sh, p) };
                unsafe { probabilities(p, len, lse, base + r0, h) };
                unsafe {
                    // dV += Pᵀ·dO
                    gemm_strided(
                        len,
                        d,
                        n,
                        dv.at(base, h * d),
                        dv.rs,
                        true,
                        (p.as_ptr(), 1, len),
                        (d_o.at(base + r0, h * d), d_o.rs, 1),
                        1.0,
                        false,
                    );
                    // dP = dO·Vᵀ
                    gemm_strided(
                        n,
                        len,
                        d,
                        dp.as_mut_ptr(),
                        len,
                        false,
                        (d_o.at(base + r0, h * d), d_o.rs, 1),
                        (v.at(base, h * d), 1, v.rs),
                        1.0,
                        false,
                    );
                }
                unsafe { softmax_backward(p, dp, len, d_o, o, (base + r0, h * d), d) };
                unsafe {
                    // dQ = scale·dS·K
                    gemm_strided(
                        n,
                        d,
                        len,
                        dq.at(base + r0, h * d),
                        dq.rs,
                        false,
                        (p.as_ptr(), len, 1),
                        (k.at(base, h * d), k.rs, 1),
                        scale,
                        false,
                    );
                    // dK += scale·dSᵀ·Q
                    gemm_strided(
                        len,
                        d,
                        n,
                        dk.at(base, h * d),
                        dk.rs,
                        true,
                        (p.as_ptr(), 1, len),
                        (q.at(base + r0, h * d), q.rs, 1),
                        scale,
                        false,
                    );
                }
            }
        },
    );
}

/// P = exp(S − lse) in place of the scores `p`, rows of `len` columns from row `row` of
/// head `h`'s `lse`.
///
/// # Safety
/// The block's rows of `lse` must be inside the view.
#[inline]
unsafe fn probabilities(p: &mut [f32], len: usize, lse: Strided, row: usize, h: usize) {
    for (i, r) in p.chunks_exact_mut(len).enumerate() {
        let l = unsafe { *lse.at(row + i, h) };
        super::exp_shifted_sum(r, l);
    }
}

/// Zeroes `n` rows from `row`, `d` columns from `col`, of each view.
///
/// # Safety
/// The region must be inside each view and owned by the caller.
#[inline]
unsafe fn zero_rows(views: [Strided; 2], row: usize, n: usize, col: usize, d: usize) {
    for i in 0..n {
        for view in views {
            // SAFETY: the caller's region.
            unsafe { std::slice::from_raw_parts_mut(view.at(row + i, col), d).fill(0.0) };
        }
    }
}

/// dS = P ⊙ (dP − D) in place of `p`, for a block of rows of `len` columns each from row
/// `at.0`: `D` is a row's `rowsum(dO ⊙ O)` over the head's `d` columns from `at.1`.
///
/// # Safety
/// The block's rows of `d_o` and `o` must be inside the views.
#[inline]
unsafe fn softmax_backward(
    p: &mut [f32],
    dp: &[f32],
    len: usize,
    d_o: Strided,
    o: Strided,
    at: (usize, usize),
    d: usize,
) {
    let (row, col) = at;
    for i in 0..p.len() / len {
        // D = rowsum(dO ⊙ O) for this row.
        let (dor, or) = unsafe {
            (
                std::slice::from_raw_parts(d_o.at(row + i, col), d),
                std::slice::from_raw_parts(o.at(row + i, col), d),
            )
        };
        let dsum: f32 = dor.iter().zip(or).map(|(a, b)| a * b).sum();
        let (pr, dpr) = (&mut p[i * len..][..len], &dp[i * len..][..len]);
        for (x, &g) in pr.iter_mut().zip(dpr) {
            *x *= g - dsum;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::cpu::lcg;

    /// Forward and backward against a direct f64 evaluation (scores, softmax, its Jacobian),
    /// on two sequences of two heads whose length spans several blocks of query rows.
    #[test]
    fn matches_the_definition_in_f64() {
        let (seqs, len, heads, d) = (2, 1100, 2, 4);
        let c = heads * d;
        let rows = seqs * len;
        assert!(
            rows_per_block(len) < len,
            "the test must span several blocks"
        );
        let mut s = 5u64;
        let mut mk = |sd: f32| {
            (0..rows * c)
                .map(|_| sd * lcg(&mut s))
                .collect::<Vec<f32>>()
        };
        let (mut q, mut k, mut v, mut g) = (mk(6.0), mk(6.0), mk(2.0), mk(1.0));
        let (mut o, mut lse) = (vec![0f32; rows * c], vec![0f32; rows * heads]);
        let sh = AttnShape {
            seqs,
            len,
            heads,
            head_dim: d,
        };
        let view = |b: &mut Vec<f32>| Strided {
            ptr: b.as_mut_ptr(),
            rs: c,
        };
        unsafe {
            forward(
                view(&mut q),
                view(&mut k),
                view(&mut v),
                view(&mut o),
                lse.as_mut_ptr(),
                sh,
            )
        };
        let (mut dq, mut dk, mut dv) = (
            vec![0f32; rows * c],
            vec![1f32; rows * c],
            vec![1f32; rows * c],
        );
        unsafe {
            backward(
                view(&mut q),
                view(&mut k),
                view(&mut v),
                view(&mut o),
                lse.as_ptr(),
                view(&mut g),
                view(&mut dq),
                view(&mut dk),
                view(&mut dv),
                sh,
            )
        };
        let scale = 1.0 / (d as f64).sqrt();
        let f = |x: f32| f64::from(x);
        let (mut wdq, mut wdk, mut wdv) = (
            vec![0f64; rows * c],
            vec![0f64; rows * c],
            vec![0f64; rows * c],
        );
        for sq in 0..seqs {
            for h in 0..heads {
                let at = |i: usize, j: usize| (sq * len + i) * c + h * d + j;
                for i in 0..len {
                    let sc: Vec<f64> = (0..len)
                        .map(|t| {
                            (0..d).map(|j| f(q[at(i, j)]) * f(k[at(t, j)])).sum::<f64>() * scale
                        })
                        .collect();
                    let m = sc.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let z: f64 = sc.iter().map(|x| (x - m).exp()).sum();
                    let p: Vec<f64> = sc.iter().map(|x| (x - m).exp() / z).collect();
                    let got_lse = f(lse[(sq * len + i) * heads + h]);
                    assert!((got_lse - (m + z.ln())).abs() < 1e-4, "lse row {i}");
                    for j in 0..d {
                        let want: f64 = (0..len).map(|t| p[t] * f(v[at(t, j)])).sum();
                        assert!((f(o[at(i, j)]) - want).abs() < 1e-4, "o[{i},{j}]");
                    }
                    // dP_t = g_i · v_t; dS = P ⊙ (dP − Σ P dP)
                    let dp: Vec<f64> = (0..len)
                        .map(|t| (0..d).map(|j| f(g[at(i, j)]) * f(v[at(t, j)])).sum())
                        .collect();
                    let dsum: f64 = (0..len).map(|t| p[t] * dp[t]).sum();
                    for t in 0..len {
                        let ds = p[t] * (dp[t] - dsum) * scale;
                        for j in 0..d {
                            wdq[at(i, j)] += ds * f(k[at(t, j)]);
                            wdk[at(t, j)] += ds * f(q[at(i, j)]);
                            wdv[at(t, j)] += p[t] * f(g[at(i, j)]);
                        }
                    }
                }
            }
        }
        for (name, got, want) in [("dq", &dq, &wdq), ("dk", &dk, &wdk), ("dv", &dv, &wdv)] {
            let top = want.iter().fold(0f64, |m, x| m.max(x.abs()));
            let worst = got
                .iter()
                .zip(want.iter())
                .map(|(a, b)| (f(*a) - b).abs())
                .fold(0f64, f64::max);
            assert!(
                worst < 1e-4 * top.max(1.0),
                "{name}: worst {worst} of {top}"
            );
        }
    }
}
