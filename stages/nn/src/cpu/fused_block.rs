//! The pre-norm transformer block ([`crate::block::Block`]) as one CPU f32 operation, forward
//! and backward, on row-major token matrices `[M, C]` (`M = B·N·T` rows).
//!
//! Why: composed from burn's ops, the block's backward is where a training step went (31 of
//! 35 s for `ott3r_small` at 518x224, 4 views): autodiff's attention is matmul + softmax with
//! the `[L, L]` scores of every head kept for the backward, layer norm and GELU are chains of
//! element-wise ops each with its own saved tensor and fresh buffer, and every head split is a
//! permute copied back and forth. Here the attention keeps each row's log-sum-exp only
//! ([`super::attention_train`]), q/k/v are read in place from the `qkv` matrix by strides, and
//! the backward recomputes what is cheap (both layer norm outputs, GELU, the normed and
//! rotated q and k) instead of storing it.
//!
//! Forward, with `a = LN(x)` per row over C:
//! `qkv = a1·Wqkv + b`, per (row, head) `q' = rope(qn(q))`, `k' = rope(kn(k))`,
//! `o = softmax(q'·k'ᵀ/√d)·v` within each attention sequence, `y = o·Wp + bp`,
//! `x1 = x + ls1 ⊙ y`, `h = LN2(x1)·W1 + b1`, `z = gelu(h)·W2 + b2`, `out = x1 + ls2 ⊙ z`.
//! Linear weights are burn's `[in, out]`.

use rayon::prelude::*;

use super::attention_train::{self, AttnShape, Strided};
use super::dense::{
    col_dot, layer_norm, layer_norm_backward, layer_norm_with, linear, linear_backward, norm_row,
    norm_row_backward, ordered_sum, row_stats, row_tasks, task_rows, SyncPtr,
};
use super::phase::{lap, start, Phase};

/// Sizes of one block call.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Dims {
    /// Token rows `B·N·T`.
    pub rows: usize,
    /// Tokens per view `T` (the RoPE tables' length: a row's position is `row mod T`).
    pub tokens: usize,
    /// Rows per attention sequence (`T` for frame attention, `N·T` for global).
    pub seq_len: usize,
    pub embed: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub hidden: usize,
}

impl Dims {
    fn inner(&self) -> usize {
        self.heads * self.head_dim
    }
}

/// A layer norm's gain and bias.
#[derive(Clone, Copy)]
pub(crate) struct Norm<'a> {
    pub gain: &'a [f32],
    pub bias: &'a [f32],
}

/// The block's parameters as host slices.
#[derive(Clone, Copy)]
pub(crate) struct Weights<'a> {
    pub norm1: Norm<'a>,
    pub norm_eps: f32,
    pub qkv_w: &'a [f32],
    pub qkv_b: Option<&'a [f32]>,
    pub q_norm: Option<Norm<'a>>,
    pub k_norm: Option<Norm<'a>>,
    pub qk_eps: f32,
    /// RoPE `COS`, `SIN` tables `[T, d]`.
    pub rope: Option<(&'a [f32], &'a [f32])>,
    pub proj_w: &'a [f32],
    pub proj_b: Option<&'a [f32]>,
    pub ls1: Option<&'a [f32]>,
    pub norm2: Norm<'a>,
    pub fc1_w: &'a [f32],
    pub fc1_b: Option<&'a [f32]>,
    pub fc2_w: &'a [f32],
    pub fc2_b: Option<&'a [f32]>,
    pub ls2: Option<&'a [f32]>,
}

impl Weights<'_> {
    /// Whether q and k are transformed (normed or rotated) before the attention core.
    fn transforms_qk(&self) -> bool {
        self.q_norm.is_some() || self.k_norm.is_some() || self.rope.is_some()
    }
}

/// What the forward keeps for the backward (about `7·C + hidden` floats a row at C = I).
#[derive(Default)]
pub(crate) struct Saved {
    stats1: Vec<[f32; 2]>,
    qkv: Vec<f32>,
    /// Per (row, head): q's then k's (mean, rstd) of the q/k norm.
    qk_stats: Vec<[f32; 2]>,
    o: Vec<f32>,
    lse: Vec<f32>,
    /// The attention branch before LayerScale (only with LayerScale: its gain's gradient).
    y: Option<Vec<f32>>,
    x1: Vec<f32>,
    stats2: Vec<[f32; 2]>,
    h: Vec<f32>,
    z: Option<Vec<f32>>,
}

impl Saved {
    /// Bytes held.
    pub(crate) fn bytes(&self) -> usize {
        let f = |v: &Vec<f32>| v.len() * 4;
        (self.stats1.len() + self.qk_stats.len() + self.stats2.len()) * 8
            + f(&self.qkv)
            + f(&self.o)
            + f(&self.lse)
            + f(&self.x1)
            + f(&self.h)
            + self.y.as_ref().map_or(0, f)
            + self.z.as_ref().map_or(0, f)
    }
}

impl std::fmt::Debug for Saved {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "fused_block::Saved({} bytes)", self.bytes())
    }
}

/// Every gradient of the block; `None` where the parameter does not exist.
#[derive(Debug)]
pub(crate) struct Grads {
    pub x: Vec<f32>,
    pub norm1: [Vec<f32>; 2],
    pub qkv_w: Vec<f32>,
    pub qkv_b: Option<Vec<f32>>,
    pub q_norm: Option<[Vec<f32>; 2]>,
    pub k_norm: Option<[Vec<f32>; 2]>,
    pub proj_w: Vec<f32>,
    pub proj_b: Option<Vec<f32>>,
    pub ls1: Option<Vec<f32>>,
    pub norm2: [Vec<f32>; 2],
    pub fc1_w: Vec<f32>,
    pub fc1_b: Option<Vec<f32>>,
    pub fc2_w: Vec<f32>,
    pub fc2_b: Option<Vec<f32>>,
    pub ls2: Option<Vec<f32>>,
}

/// `dst += ls ⊙ src` per row (or `dst += src` without LayerScale), on all cores.
fn add_scaled(dst: &mut [f32], src: &[f32], ls: Option<&[f32]>, c: usize) {
    dst.par_chunks_mut(c * 64)
        .zip(src.par_chunks(c * 64))
        .for_each(|(d, s)| match ls {
            Some(g) => d
                .chunks_exact_mut(c)
                .zip(s.chunks_exact(c))
                .for_each(|(dr, sr)| {
                    for j in 0..c {
                        dr[j] += g[j] * sr[j];
                    }
                }),
            None => d.iter_mut().zip(s).for_each(|(a, b)| *a += b),
        });
}

/// `out = t ⊙ COS + rot(t) ⊙ SIN`, `rot([t0, t1, t2, t3]) = [−t1, t0, −t3, t2]` by quarters.
#[inline]
fn rope_row(t: &[f32], cos: &[f32], sin: &[f32], out: &mut [f32]) {
    let q = t.len() / 4;
    for j in 0..q {
        let (a0, a1, a2, a3) = (t[j], t[q + j], t[2 * q + j], t[3 * q + j]);
        out[j] = a0 * cos[j] - a1 * sin[j];
        out[q + j] = a1 * cos[q + j] + a0 * sin[q + j];
        out[2 * q + j] = a2 * cos[2 * q + j] - a3 * sin[2 * q + j];
        out[3 * q + j] = a3 * cos[3 * q + j] + a2 * sin[3 * q + j];
    }
}

/// The transpose of [`rope_row`]: `dt = g ⊙ COS + rotᵀ(g ⊙ SIN)`,
/// `rotᵀ([s0, s1, s2, s3]) = [s1, −s0, s3, −s2]`.
#[inline]
fn rope_row_backward(g: &[f32], cos: &[f32], sin: &[f32], out: &mut [f32]) {
    let q = g.len() / 4;
    for j in 0..q {
        let (g0, g1, g2, g3) = (g[j], g[q + j], g[2 * q + j], g[3 * q + j]);
        out[j] = g0 * cos[j] + g1 * sin[q + j];
        out[q + j] = g1 * cos[q + j] - g0 * sin[j];
        out[2 * q + j] = g2 * cos[2 * q + j] + g3 * sin[3 * q + j];
        out[3 * q + j] = g3 * cos[3 * q + j] - g2 * sin[2 * q + j];
    }
}

/// q' and k' `[M, I]` from `qkv`: per (row, head) the q/k norm (statistics written to `stats`
/// when given, read from it otherwise) and RoPE.
fn transform_qk(
    qkv: &[f32],
    w: &Weights,
    d: &Dims,
    stats: &mut [[f32; 2]],
    fresh_stats: bool,
) -> (Vec<f32>, Vec<f32>) {
    let (i, hd, heads) = (d.inner(), d.head_dim, d.heads);
    let mut qr = vec![0f32; d.rows * i];
    let mut kr = vec![0f32; d.rows * i];
    let (qp, kp, sp) = (
        SyncPtr(qr.as_mut_ptr()),
        SyncPtr(kr.as_mut_ptr()),
        SyncPtr(stats.as_mut_ptr() as *mut f32),
    );
    (0..row_tasks(d.rows)).into_par_iter().for_each(|t| {
        let mut normed = vec![0f32; hd];
        for r in task_rows(t, d.rows) {
            let pos = r % d.tokens;
            for (which, norm, dst) in [(0, w.q_norm, qp), (1, w.k_norm, kp)] {
                for h in 0..heads {
                    let src = &qkv[r * 3 * i + which * i + h * hd..][..hd];
                    // SAFETY: this task alone writes rows task_rows(t) of q', k' and their
                    // statistics.
                    let out = unsafe {
                        std::slice::from_raw_parts_mut(dst.get().add(r * i + h * hd), hd)
                    };
                    let st = unsafe {
                        &mut *(sp.get().add(2 * ((r * 2 + which) * heads + h)) as *mut [f32; 2])
                    };
                    let n: &[f32] = match norm {
                        Some(nm) => {
                            if fresh_stats {
                                let (m, s) = row_stats(src, w.qk_eps);
                                *st = [m, s];
                            }
                            norm_row(src, st[0], st[1], nm.gain, nm.bias, &mut normed);
                            &normed
                        }
                        None => src,
                    };
                    match w.rope {
                        Some((cos, sin)) => {
                            rope_row(n, &cos[pos * hd..][..hd], &sin[pos * hd..][..hd], out)
                        }
                        None => out.copy_from_slice(n),
                    }
                }
            }
        }
    });
    (qr, kr)
}

/// The block's output, and what the backward needs when `save`.
pub(crate) fn forward(x: &[f32], w: &Weights, d: &Dims, save: bool) -> (Vec<f32>, Option<Saved>) {
    let (m, c, i, hid) = (d.rows, d.embed, d.inner(), d.hidden);
    assert_eq!(x.len(), m * c, "fused block: input is not [rows, C]");
    let mut t = start();
    let (a1, stats1) = layer_norm(x, c, w.norm1.gain, w.norm1.bias, w.norm_eps);
    t = lap(Phase::Norm, t);
    let mut qkv = linear(&a1, m, c, w.qkv_w, w.qkv_b, 3 * i);
    t = lap(Phase::Qkv, t);
    drop(a1);
    let mut qk_stats = vec![[0f32; 2]; m * 2 * d.heads];
    let sh = AttnShape {
        seqs: m / d.seq_len,
        len: d.seq_len,
        heads: d.heads,
        head_dim: d.head_dim,
    };
    let mut o = vec![0f32; m * i];
    let mut lse = vec![0f32; m * d.heads];
    let v = Strided {
        ptr: qkv[2 * i..].as_mut_ptr(),
        rs: 3 * i,
    };
    let out_view = Strided {
        ptr: o.as_mut_ptr(),
        rs: i,
    };
    if w.transforms_qk() {
        let (mut qr, mut kr) = transform_qk(&qkv, w, d, &mut qk_stats, true);
        t = lap(Phase::QkTransform, t);
        let (q, k) = (
            Strided {
                ptr: qr.as_mut_ptr(),
                rs: i,
            },
            Strided {
                ptr: kr.as_mut_ptr(),
                rs: i,
            },
        );
        // SAFETY: q', k' [M, I], v inside qkv [M, 3I], o [M, I], lse [M·H]; distinct buffers.
        unsafe { attention_train::forward(q, k, v, out_view, lse.as_mut_ptr(), sh) };
        t = lap(Phase::Attention, t);
    } else {
        let base = qkv.as_mut_ptr();
        let (q, k) = (
            Strided {
                ptr: base,
                rs: 3 * i,
            },
            Strided {
                ptr: unsafe { base.add(i) },
                rs: 3 * i,
            },
        );
        // SAFETY: q, k, v are column ranges of qkv, only read; o and lse are separate.
        unsafe { attention_train::forward(q, k, v, out_view, lse.as_mut_ptr(), sh) };
        t = lap(Phase::Attention, t);
    }
    let y = linear(&o, m, i, w.proj_w, w.proj_b, c);
    t = lap(Phase::Proj, t);
    let mut x1 = x.to_vec();
    add_scaled(&mut x1, &y, w.ls1, c);
    t = lap(Phase::Residual, t);
    let (a2, stats2) = layer_norm(&x1, c, w.norm2.gain, w.norm2.bias, w.norm_eps);
    t = lap(Phase::Norm, t);
    let h = linear(&a2, m, c, w.fc1_w, w.fc1_b, hid);
    t = lap(Phase::Mlp, t);
    drop(a2);
    let mut g = h.clone();
    super::gelu_in_place(&mut g);
    t = lap(Phase::Gelu, t);
    let z = linear(&g, m, hid, w.fc2_w, w.fc2_b, c);
    t = lap(Phase::Mlp, t);
    drop(g);
    let mut out = x1.clone();
    add_scaled(&mut out, &z, w.ls2, c);
    lap(Phase::Residual, t);
    let saved = save.then(|| Saved {
        stats1,
        qkv,
        qk_stats,
        o,
        lse,
        y: w.ls1.is_some().then_some(y),
        x1,
        stats2,
        h,
        z: w.ls2.is_some().then_some(z),
    });
    (out, saved)
}

/// `v ⊙ ls` per row (a copy), or `v` itself without LayerScale.
fn scaled(v: &[f32], ls: Option<&[f32]>, c: usize) -> Vec<f32> {
    let mut out = v.to_vec();
    if let Some(g) = ls {
        out.par_chunks_mut(c * 64).for_each(|ch| {
            ch.chunks_exact_mut(c)
                .for_each(|r| r.iter_mut().zip(g).for_each(|(a, b)| *a *= b))
        });
    }
    out
}

/// The gradients of [`forward`] at `x` given the output's gradient `dout`.
pub(crate) fn backward(x: &[f32], w: &Weights, d: &Dims, saved: Saved, dout: &[f32]) -> Grads {
    let (m, c, i, hd, heads) = (d.rows, d.embed, d.inner(), d.head_dim, d.heads);
    assert_eq!(
        dout.len(),
        m * c,
        "fused block: output gradient is not [rows, C]"
    );
    let Saved {
        stats1,
        mut qkv,
        mut qk_stats,
        mut o,
        lse,
        y,
        x1,
        stats2,
        h,
        z,
    } = saved;
    let (mlp, dx1, mut t) = mlp_backward(dout, w, d, x1, &stats2, h, z);

    // Attention branch: x1 = x + ls1 ⊙ y.
    let ls1 = y.as_ref().map(|y| col_dot(&dx1, y, c));
    drop(y);
    let dy = scaled(&dx1, w.ls1, c);
    t = lap(Phase::ResidualBack, t);
    let (proj_b, proj_w, mut d_o) = linear_backward(&o, i, &dy, c, w.proj_w, w.proj_b.is_some());
    t = lap(Phase::ProjBack, t);
    drop(dy);

    let sh = AttnShape {
        seqs: m / d.seq_len,
        len: d.seq_len,
        heads,
        head_dim: hd,
    };
    let mut dqkv = vec![0f32; m * 3 * i];
    let dbase = dqkv.as_mut_ptr();
    let attn = AttnBack {
        v: view(qkv[2 * i..].as_mut_ptr(), 3 * i),
        o: view(o.as_mut_ptr(), i),
        lse: lse.as_ptr(),
        d_o: view(d_o.as_mut_ptr(), i),
        // SAFETY: the offsets stay inside dqkv [M, 3I].
        dv: view(unsafe { dbase.add(2 * i) }, 3 * i),
        sh,
    };
    let (mut q_norm, mut k_norm) = (None, None);
    if w.transforms_qk() {
        let (mut qr, mut kr) = transform_qk(&qkv, w, d, &mut qk_stats, false);
        t = lap(Phase::QkTransformBack, t);
        let (mut dqr, mut dkr) = (vec![0f32; m * i], vec![0f32; m * i]);
        // SAFETY: all views address [M, I] or [M, 3I] buffers of this function; the
        // gradients' regions are distinct from each other and from the inputs.
        unsafe {
            attn.run(
                [view(qr.as_mut_ptr(), i), view(kr.as_mut_ptr(), i)],
                [view(dqr.as_mut_ptr(), i), view(dkr.as_mut_ptr(), i)],
            )
        };
        drop((qr, kr, o, d_o, lse));
        t = lap(Phase::AttentionBack, t);
        // SAFETY: dqkv is [M, 3I]; nothing else reads or writes it during the call.
        let sums =
            unsafe { qk_transform_backward(&qkv, &qk_stats, &dqr, &dkr, w, d, SyncPtr(dbase)) };
        t = lap(Phase::QkTransformBack, t);
        (q_norm, k_norm) = qk_norm_grads(&sums, w, hd);
    } else {
        let qb = qkv.as_mut_ptr();
        // SAFETY: q, k, v are column ranges of qkv (read only); dq, dk, dv disjoint column
        // ranges of dqkv.
        unsafe {
            attn.run(
                [view(qb, 3 * i), view(qb.add(i), 3 * i)],
                [view(dbase, 3 * i), view(dbase.add(i), 3 * i)],
            )
        };
        drop((o, d_o, lse));
        t = lap(Phase::AttentionBack, t);
    }
    drop((qkv, qk_stats));

    let (qkv_b, qkv_w, norm1, dx) = input_backward(x, w, d, &stats1, dqkv, dx1, t);
    Grads {
        x: dx,
        norm1,
        qkv_w,
        qkv_b,
        q_norm,
        k_norm,
        proj_w,
        proj_b,
        ls1,
        norm2: mlp.norm2,
        fc1_w: mlp.fc1_w,
        fc1_b: mlp.fc1_b,
        fc2_w: mlp.fc2_w,
        fc2_b: mlp.fc2_b,
        ls2: mlp.ls2,
    }
}

/// The views of the attention backward that do not depend on the q/k transform.
#[derive(Clone, Copy)]
struct AttnBack {
    v: Strided,
    o: Strided,
    lse: *const f32,
    d_o: Strided,
    dv: Strided,
    sh: AttnShape,
}

impl AttnBack {
    /// [`attention_train::backward`] with these views, `q`, `k` and their gradients' views.
    ///
    /// # Safety
    /// As [`attention_train::backward`].
    unsafe fn run(self, [q, k]: [Strided; 2], [dq, dk]: [Strided; 2]) {
        // SAFETY: the caller's.
        unsafe {
            attention_train::backward(
                q, k, self.v, self.o, self.lse, self.d_o, dq, dk, self.dv, self.sh,
            )
        }
    }
}

/// The q and k norms' [gain, bias] gradients from [`qk_transform_backward`]'s sums.
type NormGrads = Option<[Vec<f32>; 2]>;
fn qk_norm_grads(sums: &[f32], w: &Weights, hd: usize) -> (NormGrads, NormGrads) {
    let (mut q_norm, mut k_norm) = (None, None);
    if w.q_norm.is_some() {
        q_norm = Some([sums[..hd].to_vec(), sums[hd..2 * hd].to_vec()]);
    }
    if w.k_norm.is_some() {
        k_norm = Some([sums[2 * hd..3 * hd].to_vec(), sums[3 * hd..].to_vec()]);
    }
    (q_norm, k_norm)
}

/// Back through the QKV projection and the first norm into the block's input: the
/// projection's bias and weight gradients, the norm's [gain, bias] gradients and `dx`.
fn input_backward(
    x: &[f32],
    w: &Weights,
    d: &Dims,
    stats1: &[[f32; 2]],
    dqkv: Vec<f32>,
    dx1: Vec<f32>,
    mut t: Option<std::time::Instant>,
) -> (Option<Vec<f32>>, Vec<f32>, [Vec<f32>; 2], Vec<f32>) {
    let (c, i) = (d.embed, d.inner());
    let a1 = layer_norm_with(x, c, w.norm1.gain, w.norm1.bias, stats1);
    t = lap(Phase::NormBack, t);
    let (qkv_b, qkv_w, da1) = linear_backward(&a1, c, &dqkv, 3 * i, w.qkv_w, w.qkv_b.is_some());
    drop(a1);
    t = lap(Phase::QkvBack, t);
    drop(dqkv);
    let mut dx = dx1;
    let (g1, b1) = layer_norm_backward(x, c, w.norm1.gain, stats1, &da1, &mut dx);
    lap(Phase::NormBack, t);
    (qkv_b, qkv_w, [g1, b1], dx)
}

fn view(ptr: *mut f32, rs: usize) -> Strided {
    Strided { ptr, rs }
}

/// The MLP branch's parameter gradients.
struct MlpGrads {
    ls2: Option<Vec<f32>>,
    norm2: [Vec<f32>; 2],
    fc1_w: Vec<f32>,
    fc1_b: Option<Vec<f32>>,
    fc2_w: Vec<f32>,
    fc2_b: Option<Vec<f32>>,
}

/// Back through the MLP branch, out = x1 + ls2 ⊙ z: its parameters' gradients and the
/// gradient at x1 (the phase timer goes on from the returned lap).
fn mlp_backward(
    dout: &[f32],
    w: &Weights,
    d: &Dims,
    x1: Vec<f32>,
    stats2: &[[f32; 2]],
    h: Vec<f32>,
    z: Option<Vec<f32>>,
) -> (MlpGrads, Vec<f32>, Option<std::time::Instant>) {
    let (c, hid) = (d.embed, d.hidden);
    let mut t = start();
    let ls2 = z.as_ref().map(|z| col_dot(dout, z, c));
    drop(z);
    let dz = scaled(dout, w.ls2, c);
    t = lap(Phase::ResidualBack, t);
    let mut g = h.clone();
    super::gelu_in_place(&mut g);
    t = lap(Phase::GeluBack, t);
    let (fc2_b, fc2_w, mut dh) = linear_backward(&g, hid, &dz, c, w.fc2_w, w.fc2_b.is_some());
    drop(g);
    t = lap(Phase::MlpBack, t);
    drop(dz);
    super::gelu_grad_mul(&h, &mut dh);
    t = lap(Phase::GeluBack, t);
    drop(h);
    let a2 = layer_norm_with(&x1, c, w.norm2.gain, w.norm2.bias, stats2);
    t = lap(Phase::NormBack, t);
    let (fc1_b, fc1_w, da2) = linear_backward(&a2, c, &dh, hid, w.fc1_w, w.fc1_b.is_some());
    drop(a2);
    t = lap(Phase::MlpBack, t);
    drop(dh);
    let mut dx1 = dout.to_vec();
    let (g2, b2) = layer_norm_backward(&x1, c, w.norm2.gain, stats2, &da2, &mut dx1);
    t = lap(Phase::NormBack, t);
    drop((da2, x1));
    let grads = MlpGrads {
        ls2,
        norm2: [g2, b2],
        fc1_w,
        fc1_b,
        fc2_w,
        fc2_b,
    };
    (grads, dx1, t)
}

/// Back through RoPE and the q/k norms: the gradients `dqr`, `dkr` of the transformed q and
/// k into `dqkv`'s q and k columns; returns the norms' gain and bias gradients as
/// [qg | qb | kg | kb], summed over the row tasks in order.
///
/// # Safety
/// `dqkv` addresses an [M, 3I] buffer that nothing else touches during the call.
unsafe fn qk_transform_backward(
    qkv: &[f32],
    qk_stats: &[[f32; 2]],
    dqr: &[f32],
    dkr: &[f32],
    w: &Weights,
    d: &Dims,
    dq_ptr: SyncPtr,
) -> Vec<f32> {
    let (m, i, hd, heads) = (d.rows, d.inner(), d.head_dim, d.heads);
    ordered_sum(row_tasks(m), 4 * hd, |t, acc| {
        let mut dn = vec![0f32; hd];
        let (mut dgn, mut dbn) = (vec![0f32; hd], vec![0f32; hd]);
        for r in task_rows(t, m) {
            let pos = r % d.tokens;
            for (which, norm, grad) in [(0, w.q_norm, &dqr), (1, w.k_norm, &dkr)] {
                for hh in 0..heads {
                    let gsrc = &grad[r * i + hh * hd..][..hd];
                    match w.rope {
                        Some((cos, sin)) => rope_row_backward(
                            gsrc,
                            &cos[pos * hd..][..hd],
                            &sin[pos * hd..][..hd],
                            &mut dn,
                        ),
                        None => dn.copy_from_slice(gsrc),
                    }
                    // SAFETY: task t alone writes rows task_rows(t) of dqkv's q, k columns.
                    let dst = unsafe {
                        std::slice::from_raw_parts_mut(
                            dq_ptr.get().add(r * 3 * i + which * i + hh * hd),
                            hd,
                        )
                    };
                    match norm {
                        Some(nm) => {
                            let [mu, rs] = qk_stats[(r * 2 + which) * heads + hh];
                            let src = &qkv[r * 3 * i + which * i + hh * hd..][..hd];
                            dgn.fill(0.0);
                            dbn.fill(0.0);
                            norm_row_backward(
                                src, mu, rs, nm.gain, &dn, dst, false, &mut dgn, &mut dbn,
                            );
                            let off = which * 2 * hd;
                            acc[off..off + hd]
                                .iter_mut()
                                .zip(&dgn)
                                .for_each(|(a, b)| *a += b);
                            acc[off + hd..off + 2 * hd]
                                .iter_mut()
                                .zip(&dbn)
                                .for_each(|(a, b)| *a += b);
                        }
                        None => dst.copy_from_slice(&dn),
                    }
                }
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rope_backward_is_the_transpose() {
        // <rope(t), g> = <t, ropeᵀ(g)> for random t, g and tables.
        let n = 8;
        let f = |k: usize| ((k * 7919 % 113) as f32 / 113.0) - 0.5;
        let (t, g): (Vec<f32>, Vec<f32>) =
            ((0..n).map(f).collect(), (0..n).map(|k| f(k + 50)).collect());
        let (cos, sin): (Vec<f32>, Vec<f32>) = (
            (0..n).map(|k| f(k + 9)).collect(),
            (0..n).map(|k| f(k + 77)).collect(),
        );
        let (mut a, mut b) = (vec![0f32; n], vec![0f32; n]);
        rope_row(&t, &cos, &sin, &mut a);
        rope_row_backward(&g, &cos, &sin, &mut b);
        let lhs: f32 = a.iter().zip(&g).map(|(x, y)| x * y).sum();
        let rhs: f32 = t.iter().zip(&b).map(|(x, y)| x * y).sum();
        assert!((lhs - rhs).abs() < 1e-6, "{lhs} vs {rhs}");
    }
}
