//! Row-major f32 building blocks for the fused transformer block ([`super::fused_block`]):
//! matrix products through the `gemm` crate (burn flex's own matrix kernels), linear layers,
//! column sums and layer norm, forward and backward.
//!
//! Every matrix here is a contiguous row-major slice; the products take the transposes by
//! strides, so no operand is ever copied into another layout.

use rayon::prelude::*;

/// Rows per parallel task in the element-wise passes (a few hundred KiB of f32 at C = 384).
const ROWS_PER_TASK: usize = 64;

/// `out[m×n] (+)= lhs · rhs`, each operand given by (pointer, row stride, column stride).
///
/// # Safety
/// The pointers must address matrices of the given shapes and strides; `out` must not overlap
/// the operands.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_strided(
    m: usize,
    n: usize,
    k: usize,
    out: *mut f32,
    out_rs: usize,
    accumulate: bool,
    lhs: (*const f32, usize, usize),
    rhs: (*const f32, usize, usize),
    scale: f32,
    parallel: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                // SAFETY: row r of `out` has n elements (caller's contract).
                unsafe { std::slice::from_raw_parts_mut(out.add(r * out_rs), n).fill(0.0) };
            }
        }
        return;
    }
    let par = if parallel {
        gemm::Parallelism::Rayon(0)
    } else {
        gemm::Parallelism::None
    };
    // gemm computes dst = alpha·dst + beta·lhs·rhs (dst read only when `read_dst`); strides
    // are given as (column, row).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out,
            1,
            out_rs as isize,
            accumulate,
            lhs.0,
            lhs.2 as isize,
            lhs.1 as isize,
            rhs.0,
            rhs.2 as isize,
            rhs.1 as isize,
            1.0,
            scale,
            false,
            false,
            false,
            par,
        );
    }
}

/// `out[m×n] (+)= A · B` with `A` `[m×k]` read through strides `a_rs, a_cs` and `B` `[k×n]`
/// through `b_rs, b_cs`, so a transposed operand is the same buffer with its strides swapped.
#[allow(clippy::too_many_arguments)]
fn matmul_strided(
    (m, k, n): (usize, usize, usize),
    a: &[f32],
    (a_rs, a_cs): (usize, usize),
    b: &[f32],
    (b_rs, b_cs): (usize, usize),
    out: &mut [f32],
    acc: bool,
) {
    assert!(a.len() >= m * k && b.len() >= k * n && out.len() >= m * n);
    // SAFETY: the strides address at most m·k (k·n) elements, which the asserts bound; `out`
    // is a distinct &mut.
    unsafe {
        gemm_strided(
            m,
            n,
            k,
            out.as_mut_ptr(),
            n,
            acc,
            (a.as_ptr(), a_rs, a_cs),
            (b.as_ptr(), b_rs, b_cs),
            1.0,
            true,
        )
    }
}

/// `out[m×n] (+)= a[m×k] · b[k×n]`.
pub(crate) fn matmul_nn(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    b: &[f32],
    out: &mut [f32],
    acc: bool,
) {
    matmul_strided((m, k, n), a, (k, 1), b, (n, 1), out, acc)
}

/// `out[m×n] (+)= a[m×k] · b[n×k]ᵀ`.
pub(crate) fn matmul_nt(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    b: &[f32],
    out: &mut [f32],
    acc: bool,
) {
    matmul_strided((m, k, n), a, (k, 1), b, (1, k), out, acc)
}

/// `out[m×n] (+)= a[k×m]ᵀ · b[k×n]` (the weight gradient of a linear layer).
pub(crate) fn matmul_tn(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    b: &[f32],
    out: &mut [f32],
    acc: bool,
) {
    matmul_strided((m, k, n), a, (1, m), b, (n, 1), out, acc)
}

/// `x[rows×c] · w[c×n] + bias` (burn's `Linear` layout: weight `[in, out]`).
pub(crate) fn linear(
    x: &[f32],
    rows: usize,
    c: usize,
    w: &[f32],
    bias: Option<&[f32]>,
    n: usize,
) -> Vec<f32> {
    let mut out = vec![0f32; rows * n];
    if let Some(b) = bias {
        out.par_chunks_mut(n * ROWS_PER_TASK)
            .for_each(|ch| ch.chunks_exact_mut(n).for_each(|r| r.copy_from_slice(b)));
    }
    matmul_nn(rows, c, n, x, w, &mut out, bias.is_some());
    out
}

/// `Σ_i f(i)` over `tasks` per-task partial vectors of width `c`, added in task order, so the
/// result does not depend on how rayon scheduled the tasks (bit-exact resume needs the same
/// gradients from the same inputs).
pub(crate) fn ordered_sum(
    tasks: usize,
    c: usize,
    f: impl Fn(usize, &mut [f32]) + Sync,
) -> Vec<f32> {
    let parts: Vec<Vec<f32>> = (0..tasks)
        .into_par_iter()
        .map(|i| {
            let mut acc = vec![0f32; c];
            f(i, &mut acc);
            acc
        })
        .collect();
    let mut out = vec![0f32; c];
    for p in &parts {
        out.iter_mut().zip(p).for_each(|(o, v)| *o += v);
    }
    out
}

/// Tasks of [`ROWS_PER_TASK`] rows over `rows` rows.
pub(crate) fn row_tasks(rows: usize) -> usize {
    rows.div_ceil(ROWS_PER_TASK)
}

/// The rows of task `i` (of [`row_tasks`]).
pub(crate) fn task_rows(i: usize, rows: usize) -> std::ops::Range<usize> {
    i * ROWS_PER_TASK..((i + 1) * ROWS_PER_TASK).min(rows)
}

/// The backward of `y = x·W (+ b)` with `x [rows×k]`, `W [k×n]` (burn's layout) given `dy
/// [rows×n]`: the bias gradient (when the layer has a bias), `dW = xᵀ·dy` and `dx = dy·Wᵀ`.
pub(crate) fn linear_backward(
    x: &[f32],
    k: usize,
    dy: &[f32],
    n: usize,
    w: &[f32],
    has_bias: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    let rows = dy.len() / n;
    let db = has_bias.then(|| col_sums(dy, n));
    let mut dw = vec![0f32; k * n];
    matmul_tn(k, rows, n, x, dy, &mut dw, false);
    let mut dx = vec![0f32; rows * k];
    matmul_nt(rows, n, k, dy, w, &mut dx, false);
    (db, dw, dx)
}

/// Column sums of `x[rows×c]` (a bias gradient).
pub(crate) fn col_sums(x: &[f32], c: usize) -> Vec<f32> {
    let rows = x.len() / c;
    ordered_sum(row_tasks(rows), c, |t, acc| {
        for r in task_rows(t, rows) {
            acc.iter_mut()
                .zip(&x[r * c..][..c])
                .for_each(|(a, v)| *a += v);
        }
    })
}

/// Column sums of `x ⊙ y`, both `[rows×c]` (the gradient of a per-channel scale).
pub(crate) fn col_dot(x: &[f32], y: &[f32], c: usize) -> Vec<f32> {
    let rows = x.len() / c;
    ordered_sum(row_tasks(rows), c, |t, acc| {
        for r in task_rows(t, rows) {
            let (a, b) = (&x[r * c..][..c], &y[r * c..][..c]);
            for j in 0..c {
                acc[j] += a[j] * b[j];
            }
        }
    })
}

/// Mean and `1/√(var + eps)` of one row (biased variance, two passes: the mean first, so a
/// large offset does not cancel the variance).
#[inline]
pub(crate) fn row_stats(x: &[f32], eps: f32) -> (f32, f32) {
    let n = x.len() as f32;
    let mean = x.iter().sum::<f32>() / n;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// `out = (x − mean)·rstd·g + b` for one row.
#[inline]
pub(crate) fn norm_row(x: &[f32], mean: f32, rstd: f32, g: &[f32], b: &[f32], out: &mut [f32]) {
    for j in 0..x.len() {
        out[j] = (x[j] - mean) * rstd * g[j] + b[j];
    }
}

/// The input gradient of one row's layer norm given `dy` (written to `dx`, or added when
/// `add`), with the row's contributions to the gain and bias gradients added to `dg`, `db`.
#[inline]
#[allow(clippy::too_many_arguments)]
pub(crate) fn norm_row_backward(
    x: &[f32],
    mean: f32,
    rstd: f32,
    g: &[f32],
    dy: &[f32],
    dx: &mut [f32],
    add: bool,
    dg: &mut [f32],
    db: &mut [f32],
) {
    let n = x.len() as f32;
    let (mut s1, mut s2) = (0f32, 0f32);
    for j in 0..x.len() {
        let xh = (x[j] - mean) * rstd;
        let d = dy[j] * g[j];
        s1 += d;
        s2 += d * xh;
        dg[j] += dy[j] * xh;
        db[j] += dy[j];
    }
    let (m1, m2) = (s1 / n, s2 / n);
    for j in 0..x.len() {
        let xh = (x[j] - mean) * rstd;
        let v = rstd * (dy[j] * g[j] - m1 - xh * m2);
        if add {
            dx[j] += v;
        } else {
            dx[j] = v;
        }
    }
}

/// Layer norm over rows of `c`: returns the output and each row's (mean, rstd).
pub(crate) fn layer_norm(
    x: &[f32],
    c: usize,
    g: &[f32],
    b: &[f32],
    eps: f32,
) -> (Vec<f32>, Vec<[f32; 2]>) {
    let rows = x.len() / c;
    let mut out = vec![0f32; x.len()];
    let mut stats = vec![[0f32; 2]; rows];
    out.par_chunks_mut(c * ROWS_PER_TASK)
        .zip(stats.par_chunks_mut(ROWS_PER_TASK))
        .zip(x.par_chunks(c * ROWS_PER_TASK))
        .for_each(|((o, s), xi)| {
            for ((or, sr), xr) in o.chunks_exact_mut(c).zip(s).zip(xi.chunks_exact(c)) {
                let (m, r) = row_stats(xr, eps);
                *sr = [m, r];
                norm_row(xr, m, r, g, b, or);
            }
        });
    (out, stats)
}

/// The layer norm output again from its input and saved statistics (backward recomputation).
pub(crate) fn layer_norm_with(
    x: &[f32],
    c: usize,
    g: &[f32],
    b: &[f32],
    stats: &[[f32; 2]],
) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    out.par_chunks_mut(c * ROWS_PER_TASK)
        .zip(stats.par_chunks(ROWS_PER_TASK))
        .zip(x.par_chunks(c * ROWS_PER_TASK))
        .for_each(|((o, s), xi)| {
            for ((or, sr), xr) in o.chunks_exact_mut(c).zip(s).zip(xi.chunks_exact(c)) {
                norm_row(xr, sr[0], sr[1], g, b, or);
            }
        });
    out
}

/// Layer norm backward over rows of `c`: adds the input gradient into `dx` and returns the
/// gain and bias gradients (summed in task order, see [`ordered_sum`]).
pub(crate) fn layer_norm_backward(
    x: &[f32],
    c: usize,
    g: &[f32],
    stats: &[[f32; 2]],
    dy: &[f32],
    dx: &mut [f32],
) -> (Vec<f32>, Vec<f32>) {
    let rows = x.len() / c;
    let dx_ptr = SyncPtr(dx.as_mut_ptr());
    // One partial of width 2c per task: [dg | db].
    let both = ordered_sum(row_tasks(rows), 2 * c, |t, acc| {
        let (dg, db) = acc.split_at_mut(c);
        for r in task_rows(t, rows) {
            // SAFETY: task t alone writes rows task_rows(t) of dx.
            let dxr = unsafe { std::slice::from_raw_parts_mut(dx_ptr.get().add(r * c), c) };
            let [m, s] = stats[r];
            norm_row_backward(
                &x[r * c..][..c],
                m,
                s,
                g,
                &dy[r * c..][..c],
                dxr,
                true,
                dg,
                db,
            );
        }
    });
    let (dg, db) = both.split_at(c);
    (dg.to_vec(), db.to_vec())
}

/// A raw pointer that tasks writing disjoint parts of one buffer may share.
#[derive(Clone, Copy)]
pub(crate) struct SyncPtr(pub *mut f32);
// SAFETY: every use gives each task a disjoint region (see the callers).
unsafe impl Send for SyncPtr {}
unsafe impl Sync for SyncPtr {}

impl SyncPtr {
    /// The pointer (a method, so closures capture the whole `Sync` wrapper, not the field).
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::cpu::lcg;

    /// The three products against a triple loop, on shapes that are not multiples of the
    /// kernels' tiles, plain and accumulating.
    #[test]
    fn products_match_the_definition() {
        let mut s = 3u64;
        let (m, k, n) = (13, 7, 5);
        let a: Vec<f32> = (0..m * k).map(|_| lcg(&mut s)).collect();
        let b: Vec<f32> = (0..k * n).map(|_| lcg(&mut s)).collect();
        let want: Vec<f32> = (0..m * n)
            .map(|i| (0..k).map(|p| a[i / n * k + p] * b[p * n + i % n]).sum())
            .collect();
        let close = |x: &[f32], y: &[f32]| x.iter().zip(y).all(|(p, q)| (p - q).abs() < 1e-5);
        let mut out = vec![0f32; m * n];
        matmul_nn(m, k, n, &a, &b, &mut out, false);
        assert!(close(&out, &want));
        matmul_nn(m, k, n, &a, &b, &mut out, true);
        assert!(close(
            &out,
            &want.iter().map(|x| 2.0 * x).collect::<Vec<_>>()
        ));
        // bᵀ stored [n×k]; aᵀ stored [k×m].
        let bt: Vec<f32> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
        let at: Vec<f32> = (0..k * m).map(|i| a[(i % m) * k + i / m]).collect();
        let mut out = vec![0f32; m * n];
        matmul_nt(m, k, n, &a, &bt, &mut out, false);
        assert!(close(&out, &want));
        let mut out = vec![0f32; m * n];
        matmul_tn(m, k, n, &at, &b, &mut out, false);
        assert!(close(&out, &want));
    }

    /// Layer norm backward against central differences of the forward in f64.
    #[test]
    fn layer_norm_backward_matches_differences() {
        let mut s = 11u64;
        let (rows, c) = (3, 9);
        let x: Vec<f32> = (0..rows * c).map(|_| 2.0 * lcg(&mut s) + 0.3).collect();
        let g: Vec<f32> = (0..c).map(|_| 1.0 + lcg(&mut s)).collect();
        let b: Vec<f32> = (0..c).map(|_| lcg(&mut s)).collect();
        let w: Vec<f32> = (0..rows * c).map(|_| lcg(&mut s)).collect();
        let eps = 1e-5;
        let loss = |x: &[f32], g: &[f32], b: &[f32]| -> f64 {
            let (y, _) = layer_norm(x, c, g, b, eps);
            y.iter()
                .zip(&w)
                .map(|(p, q)| f64::from(*p) * f64::from(*q))
                .sum()
        };
        let (_, stats) = layer_norm(&x, c, &g, &b, eps);
        let mut dx = vec![0f32; x.len()];
        let (dg, db) = layer_norm_backward(&x, c, &g, &stats, &w, &mut dx);
        let h = 1e-2f32;
        let fd = |f: &dyn Fn(f32) -> f64| (f(h) - f(-h)) / (2.0 * f64::from(h));
        for i in [0, 5, 13, 26] {
            let num = fd(&|e| {
                let mut xp = x.clone();
                xp[i] += e;
                loss(&xp, &g, &b)
            });
            assert!(
                (num - f64::from(dx[i])).abs() < 2e-3,
                "dx[{i}]: {num} vs {}",
                dx[i]
            );
        }
        for j in [0, 4, 8] {
            let num = fd(&|e| {
                let mut gp = g.clone();
                gp[j] += e;
                loss(&x, &gp, &b)
            });
            assert!(
                (num - f64::from(dg[j])).abs() < 2e-3,
                "dg[{j}]: {num} vs {}",
                dg[j]
            );
            let num = fd(&|e| {
                let mut bp = b.clone();
                bp[j] += e;
                loss(&x, &g, &bp)
            });
            assert!(
                (num - f64::from(db[j])).abs() < 2e-3,
                "db[{j}]: {num} vs {}",
                db[j]
            );
        }
    }
}
