//! AdamW (decoupled weight decay) and global-norm gradient clipping on host copies of the
//! parameters.
//!
//! Done on the host rather than with burn-optim so that every operation is bitwise
//! reproducible for any thread count (the element-wise updates run in parallel chunks, which
//! changes no result; the norm is a sequential sum), and the moments are ordinary `f32` vectors
//! that a checkpoint stores and restores exactly.

use rayon::prelude::*;

/// Elements per parallel task of the element-wise updates.
const CHUNK: usize = 1 << 15;

/// Per-parameter Adam moments (visit order, model layout) and the number of updates done.
#[derive(Debug, Clone, PartialEq)]
pub struct AdamW {
    /// First moments `m`.
    pub m: Vec<Vec<f32>>,
    /// Second moments `v`.
    pub v: Vec<Vec<f32>>,
    /// Updates applied so far (`t` of the bias correction is `steps + 1` for the next one).
    pub steps: usize,
}

/// Hyperparameters of one update.
#[derive(Debug, Clone, Copy)]
pub struct AdamWStep {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl AdamW {
    /// Zero moments for parameters of the given element counts.
    pub fn new(sizes: impl IntoIterator<Item = usize>) -> Self {
        let (m, v): (Vec<_>, Vec<_>) = sizes
            .into_iter()
            .map(|n| (vec![0.0f32; n], vec![0.0f32; n]))
            .unzip();
        Self { m, v, steps: 0 }
    }

    /// One AdamW update (PyTorch's `torch.optim.AdamW`), element-wise, with `t = steps + 1`:
    ///
    /// ```text
    /// p ← p · (1 − lr · wd)                       (decoupled weight decay)
    /// m ← β1 · m + (1 − β1) · g
    /// v ← β2 · v + (1 − β2) · g²
    /// p ← p − lr · (m / (1 − β1ᵗ)) / (√(v / (1 − β2ᵗ)) + eps)
    /// ```
    ///
    /// Arithmetic in `f64`, stored as `f32`. Weight decay applies to every parameter (as
    /// `AdamW(model.parameters())`).
    pub fn update(&mut self, params: &mut [Vec<f32>], grads: &[Vec<f32>], h: AdamWStep) {
        let t = (self.steps + 1) as i32;
        let bc1 = 1.0 - h.beta1.powi(t);
        let bc2 = 1.0 - h.beta2.powi(t);
        let decay = 1.0 - h.lr * h.weight_decay;
        // Element-wise, so splitting each tensor over the cores changes no bit of the result.
        let one = |p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]| {
            for i in 0..p.len() {
                let gi = f64::from(g[i]);
                let mi = h.beta1 * f64::from(m[i]) + (1.0 - h.beta1) * gi;
                let vi = h.beta2 * f64::from(v[i]) + (1.0 - h.beta2) * gi * gi;
                m[i] = mi as f32;
                v[i] = vi as f32;
                // The update uses the stored (f32-rounded) moments, so a run resumed from a
                // checkpoint computes exactly what the uninterrupted run does.
                let (mi, vi) = (f64::from(m[i]), f64::from(v[i]));
                let pi = f64::from(p[i]) * decay - h.lr * (mi / bc1) / ((vi / bc2).sqrt() + h.eps);
                p[i] = pi as f32;
            }
        };
        for ((p, g), (m, v)) in params
            .iter_mut()
            .zip(grads)
            .zip(self.m.iter_mut().zip(self.v.iter_mut()))
        {
            p.par_chunks_mut(CHUNK)
                .zip(g.par_chunks(CHUNK))
                .zip(m.par_chunks_mut(CHUNK).zip(v.par_chunks_mut(CHUNK)))
                .for_each(|((p, g), (m, v))| one(p, g, m, v));
        }
        self.steps += 1;
    }
}

/// Global L2 norm `‖g‖ = √(Σ_params Σ_i g_i²)` (accumulated in `f64`).
pub fn global_norm(grads: &[Vec<f32>]) -> f64 {
    grads
        .iter()
        .flat_map(|g| g.iter())
        .map(|&x| f64::from(x) * f64::from(x))
        .sum::<f64>()
        .sqrt()
}

/// Scale the gradients so their global norm is at most `max_norm` (PyTorch's
/// `clip_grad_norm_`: factor `min(1, max_norm / (‖g‖ + 1e-6))`). Returns the factor applied.
pub fn clip(grads: &mut [Vec<f32>], norm: f64, max_norm: f64) -> f64 {
    let f = (max_norm / (norm + 1e-6)).min(1.0);
    if f < 1.0 {
        for g in grads.iter_mut() {
            g.par_chunks_mut(CHUNK)
                .for_each(|c| c.iter_mut().for_each(|x| *x = (f64::from(*x) * f) as f32));
        }
    }
    f
}
