//! Antialiased bicubic resize of the ViT position-embedding grid, as PIL /
//! `F.interpolate(mode="bicubic", antialias=True, align_corners=False)` does it.
//!
//! The resize is separable and linear in the grid, so it is expressed as two small weight
//! matrices (computed on the host, they depend only on the sizes) applied with matmuls: the
//! position embedding stays a trainable parameter with gradients flowing through the resize.

use burn::tensor::{DType, Device, Tensor, TensorData};

/// Cubic convolution kernel with a = −0.5:
/// `(1.5|x| − 2.5)|x|² + 1` for |x| < 1, `(((|x| − 5)|x| + 8)|x| − 4)·(−0.5)` for 1 ≤ |x| < 2,
/// 0 otherwise.
fn cubic(x: f64) -> f64 {
    let a = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * a
    } else {
        0.0
    }
}

/// Row-major `[out_len, in_len]` resize matrix for one axis.
///
/// Scale s = in/out; support = 2s if s ≥ 1 else 2; the kernel argument is scaled by
/// 1/s if s ≥ 1 else 1. Output i has centre c = (i + 0.5)·s, taps j in
/// [max(trunc(c − support + 0.5), 0), min(trunc(c + support + 0.5), in)), weights
/// `cubic((j − c + 0.5)·invscale)` renormalised to sum 1 (out-of-range taps are dropped).
pub fn aa_bicubic_matrix(in_len: usize, out_len: usize) -> Vec<f64> {
    let s = in_len as f64 / out_len as f64;
    let (support, invscale) = if s >= 1.0 {
        (2.0 * s, 1.0 / s)
    } else {
        (2.0, 1.0)
    };
    let mut m = vec![0.0; out_len * in_len];
    for i in 0..out_len {
        let c = (i as f64 + 0.5) * s;
        let lo = ((c - support + 0.5).trunc() as i64).max(0) as usize;
        let hi = ((c + support + 0.5).trunc() as i64).min(in_len as i64) as usize;
        let row = &mut m[i * in_len..(i + 1) * in_len];
        let mut total = 0.0;
        for j in lo..hi {
            let w = cubic((j as f64 - c + 0.5) * invscale);
            row[j] = w;
            total += w;
        }
        if total != 0.0 {
            row[lo..hi].iter_mut().for_each(|w| *w /= total);
        }
    }
    m
}

/// Resize `grid [M0, M1, C]` to `[h, w, C]`: `out[i, j] = Σ_ab Wy[i, a] Wx[j, b] grid[a, b]`.
pub fn resize_grid(
    grid: Tensor<3>,
    h: usize,
    w: usize,
    device: &Device,
    dtype: DType,
) -> Tensor<3> {
    let [m0, m1, c] = grid.dims();
    let mat = |i: usize, o: usize| {
        Tensor::<2>::from_data(
            TensorData::new(aa_bicubic_matrix(i, o), [o, i]),
            (device, dtype),
        )
    };
    // Columns (x) first, like the reference's horizontal-then-vertical separable passes.
    let wx = mat(m1, w).unsqueeze::<3>().repeat_dim(0, m0); // [M0, w, M1]
    let cols = wx.matmul(grid); // [M0, w, C]
    let wy = mat(m0, h); // [h, M0]
    wy.matmul(cols.reshape([m0, w * c])).reshape([h, w, c])
}
