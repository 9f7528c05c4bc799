//! 2D rotary position embedding (RoPE2D, "rotate-half" layout).
//!
//! A head vector of size d is split in two halves of size D = d/2: the first half is rotated
//! by the token's y position, the second by its x position. Inside one half, with frequencies
//! f_k = base^(−2k/D), k = 0..D/2−1, channel j and channel j+D/2 are a pair rotated by
//! θ = pos·f_j:
//!   out_j       = t_j cos θ − t_{j+D/2} sin θ
//!   out_{j+D/2} = t_{j+D/2} cos θ + t_j sin θ.
//! Written for the full head vector: `out = t ⊙ COS + rot(t) ⊙ SIN`, where with quarters
//! `t = [q0, q1, q2, q3]`, `rot(t) = [−q1, q0, −q3, q2]`, and the per-token tables are
//! `COS = [cos θy (twice), cos θx (twice)]`, same for SIN.

use burn::tensor::{DType, Device, Tensor, TensorData};

/// Token positions (y, x) for one view: `num_special` tokens at (0, 0) (RoPE is the identity
/// there), then the h×w patch grid row-major with patch (r, c) at (r+1, c+1).
pub fn grid_positions(num_special: usize, h: usize, w: usize) -> Vec<[i64; 2]> {
    let mut pos = vec![[0, 0]; num_special];
    for r in 0..h {
        for c in 0..w {
            pos.push([r as i64 + 1, c as i64 + 1]);
        }
    }
    pos
}

/// Precomputed `COS` and `SIN` tables `[1, 1, T, d]` for one token sequence.
#[derive(Debug, Clone)]
pub struct RopeTables {
    pub cos: Tensor<4>,
    pub sin: Tensor<4>,
    pub head_dim: usize,
}

impl RopeTables {
    /// Tables for `positions` and head size `head_dim` (multiple of 4), frequency `base`.
    ///
    /// In f32 mode the angles are formed in f32 exactly as the reference builds its tables
    /// (`inv_freq = 1/base^(2k/D)`, `θ = pos·inv_freq`, both float32); in f64 mode in f64.
    pub fn new(
        positions: &[[i64; 2]],
        head_dim: usize,
        base: f64,
        device: &Device,
        dtype: DType,
    ) -> Self {
        assert!(
            head_dim.is_multiple_of(4),
            "RoPE2D needs head_dim divisible by 4, got {head_dim}"
        );
        let d_half = head_dim / 2;
        let n_freq = d_half / 2;
        let t = positions.len();
        let mut cos = Vec::with_capacity(t * head_dim);
        let mut sin = Vec::with_capacity(t * head_dim);
        let f64_mode = dtype == DType::F64;
        for p in positions {
            for axis in 0..2 {
                for _rep in 0..2 {
                    for k in 0..n_freq {
                        let (c, s) = if f64_mode {
                            let inv = 1.0 / base.powf((2 * k) as f64 / d_half as f64);
                            let a = p[axis] as f64 * inv;
                            (a.cos(), a.sin())
                        } else {
                            let inv = 1.0f32 / (base as f32).powf((2 * k) as f32 / d_half as f32);
                            let a = p[axis] as f32 * inv;
                            (a.cos() as f64, a.sin() as f64)
                        };
                        cos.push(c);
                        sin.push(s);
                    }
                }
            }
        }
        let mk = |v: Vec<f64>| {
            Tensor::<4>::from_data(TensorData::new(v, [1, 1, t, head_dim]), (device, dtype))
        };
        Self {
            cos: mk(cos),
            sin: mk(sin),
            head_dim,
        }
    }

    /// Rotate `x [B, H, T, d]` (T and d must match the tables).
    pub fn apply(&self, x: Tensor<4>) -> Tensor<4> {
        let q = self.head_dim / 4;
        let [b, h, t, d] = x.dims();
        let parts = x.clone().reshape([b, h, t, 4, q]);
        let q0 = parts.clone().narrow(3, 0, 1);
        let q1 = parts.clone().narrow(3, 1, 1);
        let q2 = parts.clone().narrow(3, 2, 1);
        let q3 = parts.narrow(3, 3, 1);
        let rot = Tensor::cat(vec![q1.neg(), q0, q3.neg(), q2], 3).reshape([b, h, t, d]);
        x * self.cos.clone() + rot * self.sin.clone()
    }
}
