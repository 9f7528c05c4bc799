//! Multi-head attention and the pre-norm transformer block shared by every stage.

use burn::module::Module;
use burn::nn::{LayerNorm, Linear};
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::Tensor;

use crate::config::BlockStackConfig;
use crate::layers::{layer_norm, linear, LayerScale, Mlp};
use crate::rope::RopeTables;
use crate::weights::ParamBuilder;

mod fused;

/// Which tokens attend to which.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AttnScope {
    /// Each sequence of the batch `(B·N, T, C)` attends within itself (one view).
    Frame,
    /// The `views` consecutive sequences of each scene attend jointly: `(B, N·T, C)`,
    /// view-major. Only the attention core sees the joint sequence; every other op is per token.
    Global { views: usize },
}

/// Attention: `qkv` Linear(C → 3·H·d), optional per-head q/k LayerNorm over d (shared across
/// heads), optional RoPE on q and k, `softmax(q·kᵀ/√d)·v`, heads concatenated, `proj` (H·d → C).
#[derive(Module, Debug)]
pub struct Attention {
    pub qkv: Linear,
    pub proj: Linear,
    pub q_norm: Option<LayerNorm>,
    pub k_norm: Option<LayerNorm>,
    #[module(skip)]
    pub num_heads: usize,
    #[module(skip)]
    pub head_dim: usize,
    /// The q/k norms' epsilon (burn's `LayerNorm` keeps its own private; the fused block
    /// needs it).
    #[module(skip)]
    pub qk_norm_eps: f64,
}

impl Attention {
    pub fn new(b: &mut ParamBuilder, name: &str, cfg: &BlockStackConfig) -> Self {
        let (c, i, hd) = (cfg.embed_dim, cfg.inner_dim(), cfg.head_dim());
        let qk = |b: &mut ParamBuilder, n: &str| {
            cfg.qk_norm
                .then(|| layer_norm(b, &format!("{name}.{n}"), hd, cfg.qk_norm_eps))
        };
        Self {
            qkv: linear(b, &format!("{name}.qkv"), c, 3 * i, cfg.qkv_bias),
            q_norm: qk(b, "q_norm"),
            k_norm: qk(b, "k_norm"),
            proj: linear(b, &format!("{name}.proj"), i, c, cfg.proj_bias),
            num_heads: cfg.num_heads,
            head_dim: hd,
            qk_norm_eps: cfg.qk_norm_eps,
        }
    }

    /// `x [B·N, T, C]` → `[B·N, T, C]`.
    pub fn forward(&self, x: Tensor<3>, rope: Option<&RopeTables>, scope: AttnScope) -> Tensor<3> {
        let [bn, t, _] = x.dims();
        let (h, d) = (self.num_heads, self.head_dim);
        // qkv output channels are laid out [q|k|v] × heads × head_dim.
        let qkv = self
            .qkv
            .forward(x)
            .reshape([bn, t, 3, h, d])
            .permute([2, 0, 3, 1, 4]); // [3, B·N, H, T, d]
        let take = |i: usize| qkv.clone().narrow(0, i, 1).reshape([bn, h, t, d]);
        let (mut q, mut k, v) = (take(0), take(1), take(2));
        if let Some(n) = &self.q_norm {
            q = n.forward(q);
        }
        if let Some(n) = &self.k_norm {
            k = n.forward(k);
        }
        if let Some(r) = rope {
            q = r.apply(q);
            k = r.apply(k);
        }
        let out = match scope {
            AttnScope::Frame => bounded_attention(q, k, v).swap_dims(1, 2),
            AttnScope::Global { views } => {
                let bsz = bn / views;
                // [B·N, H, T, d] → [B, H, N·T, d], view-major within the joint sequence.
                let joint = |a: Tensor<4>| {
                    a.reshape([bsz, views, h, t, d])
                        .swap_dims(1, 2)
                        .reshape([bsz, h, views * t, d])
                };
                bounded_attention(joint(q), joint(k), joint(v))
                    .reshape([bsz, h, views, t, d])
                    .permute([0, 2, 3, 1, 4]) // [B, N, T, H, d]
                    .reshape([bn, t, h, d])
            }
        };
        self.proj.forward(out.reshape([bn, t, h * d]))
    }
}

/// The largest score matrix one attention call may imply, in bytes (f32 scores).
///
/// Backends with a fused attention kernel (burn `flex` on the CPU; cubecl's flash kernels on
/// GPUs with cooperative-matrix support) never form the scores, but cubecl falls back to a
/// kernel that materialises `[B, H, Lq, Lk]` where it has no flash kernel (e.g. Vulkan without
/// cooperative matrices, lavapipe): pi3's global attention at N = 128 views would need 370 GB
/// there, and one buffer over the device's limit (lavapipe: about 256 MB) fails at N = 8. So
/// calls are split, first over the batch, then over query rows, into pieces whose scores fit
/// this budget. Softmax is per query row, so the pieces give the same rows as one call.
pub const ATTENTION_SCORE_BUDGET: usize = 128 << 20;

/// `softmax(q·kᵀ/√d)·v` for `q [B, H, Lq, d]`, `k, v [B, H, Lk, d]`, in pieces of at most
/// [`ATTENTION_SCORE_BUDGET`] bytes of scores (see there).
///
/// CPU f32 inference takes [`crate::cpu::attention`], whose memory is bounded by construction.
/// f32 on a GPU takes [`exact_attention`]: cubecl's flash kernels run their tile matmuls on
/// f16 fragments whatever the tensors' dtype (burn-cubecl 0.22.1, `attention/tune.rs`), so an
/// f32 model would get f16-rounded attention (about 1e-3 relative) wherever the autotuner
/// picks them, i.e. on every GPU with f16 cooperative matrices. bf16 / f16 keep burn's fused op,
/// whose fragments are no coarser than the data.
pub fn bounded_attention(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>) -> Tensor<4> {
    if crate::cpu::applies(&q) {
        return crate::cpu::attention::attention(q, k, v);
    }
    if needs_exact_attention(&q) {
        return attention_within(q, k, v, ATTENTION_SCORE_BUDGET, exact_attention);
    }
    let fused = |q, k, v| attention(q, k, v, None, None, AttentionModuleOptions::default());
    attention_within(q, k, v, ATTENTION_SCORE_BUDGET, fused)
}

/// Whether burn's fused attention could round this f32 tensor's attention to f16: an f32
/// tensor off the CPU, outside autodiff (burn's autodiff already composes attention from
/// matmul and softmax: `burn-autodiff` 0.22.1 `attention` calls `attention_fallback`).
fn needs_exact_attention(q: &Tensor<4>) -> bool {
    let dev = q.device();
    q.dtype() == burn::tensor::DType::F32
        && dev != burn::tensor::Device::flex()
        && !dev.is_autodiff()
}

/// `softmax(q·kᵀ/√d)·v` from matmul and softmax in the tensors' own dtype; the scores are
/// formed in full, so callers bound them ([`attention_within`]).
pub fn exact_attention(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>) -> Tensor<4> {
    let scale = (q.dims()[3] as f64).sqrt().recip();
    let scores = q.matmul(k.swap_dims(2, 3)) * scale;
    burn::tensor::activation::softmax(scores, 3).matmul(v)
}

fn attention_within(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    budget: usize,
    call: impl Fn(Tensor<4>, Tensor<4>, Tensor<4>) -> Tensor<4>,
) -> Tensor<4> {
    let [b, h, lq, _] = q.dims();
    let lk = k.dims()[2];
    let row_bytes = h * lk * 4;
    let rows = (budget / row_bytes.max(1)).max(1);
    if b * lq <= rows {
        return call(q, k, v);
    }
    let pieces: Vec<Tensor<4>> = if lq <= rows {
        // Whole sequences, `rows / lq` batch items at a time.
        let step = rows / lq;
        (0..b)
            .step_by(step)
            .map(|i| {
                let n = step.min(b - i);
                call(
                    q.clone().narrow(0, i, n),
                    k.clone().narrow(0, i, n),
                    v.clone().narrow(0, i, n),
                )
            })
            .collect()
    } else {
        // One batch item at a time, `rows` query rows at a time, against all its keys.
        (0..b)
            .map(|i| {
                let (qi, ki, vi) = (
                    q.clone().narrow(0, i, 1),
                    k.clone().narrow(0, i, 1),
                    v.clone().narrow(0, i, 1),
                );
                let rows_out: Vec<Tensor<4>> = (0..lq)
                    .step_by(rows)
                    .map(|j| {
                        call(
                            qi.clone().narrow(2, j, rows.min(lq - j)),
                            ki.clone(),
                            vi.clone(),
                        )
                    })
                    .collect();
                Tensor::cat(rows_out, 2)
            })
            .collect()
    };
    Tensor::cat(pieces, 0)
}

/// Pre-norm block: `x += ls1 ⊙ Attn(LN1(x))`, then `x += ls2 ⊙ MLP(LN2(x))`
/// (without LayerScale when the config has none).
#[derive(Module, Debug)]
pub struct Block {
    pub norm1: LayerNorm,
    pub attn: Attention,
    pub ls1: Option<LayerScale>,
    pub norm2: LayerNorm,
    pub mlp: Mlp,
    pub ls2: Option<LayerScale>,
    /// The pre-norms' epsilon (see [`Attention::qk_norm_eps`]).
    #[module(skip)]
    pub norm_eps: f64,
}

impl Block {
    /// Build block `name` (e.g. `encoder.blocks.0`, `decoder.3`).
    pub fn new(b: &mut ParamBuilder, name: &str, cfg: &BlockStackConfig) -> Self {
        let c = cfg.embed_dim;
        let ls = |b: &mut ParamBuilder, n: &str| {
            cfg.layer_scale
                .then(|| LayerScale::new(b, &format!("{name}.{n}"), c, cfg.layer_scale_init))
        };
        Self {
            norm1: layer_norm(b, &format!("{name}.norm1"), c, cfg.norm_eps),
            attn: Attention::new(b, &format!("{name}.attn"), cfg),
            ls1: ls(b, "ls1"),
            norm2: layer_norm(b, &format!("{name}.norm2"), c, cfg.norm_eps),
            mlp: Mlp::new(
                b,
                &format!("{name}.mlp"),
                c,
                cfg.mlp_hidden_dim(),
                cfg.ffn_bias,
            ),
            ls2: ls(b, "ls2"),
            norm_eps: cfg.norm_eps,
        }
    }

    /// `x [B·N, T, C]` → `[B·N, T, C]`.
    ///
    /// On burn flex in f32 (with or without autodiff) the block runs as one fused operation
    /// ([`fused`]); elsewhere as burn's ops ([`Block::forward_composed`]).
    pub fn forward(&self, x: Tensor<3>, rope: Option<&RopeTables>, scope: AttnScope) -> Tensor<3> {
        if fused::applies(&x) {
            return fused::forward(self, x, rope, scope);
        }
        self.forward_composed(x, rope, scope)
    }

    /// The block from burn's ops (every backend; the reference for the fused one).
    pub fn forward_composed(
        &self,
        x: Tensor<3>,
        rope: Option<&RopeTables>,
        scope: AttnScope,
    ) -> Tensor<3> {
        let scale = |ls: &Option<LayerScale>, y: Tensor<3>| match ls {
            Some(ls) => ls.forward(y),
            None => y,
        };
        let a = self
            .attn
            .forward(self.norm1.forward(x.clone()), rope, scope);
        let x = x + scale(&self.ls1, a);
        let m = self.mlp.forward(self.norm2.forward(x.clone()));
        x + scale(&self.ls2, m)
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::{DType, Device, Distribution, Tensor};

    use super::*;

    /// Pieces over the batch and over query rows give what one call gives.
    #[test]
    fn split_attention_matches_one_call() {
        let dev = Device::flex();
        let r = |s: [usize; 4]| Tensor::<4>::random(s, Distribution::Normal(0.0, 1.0), &dev);
        let (q, k, v) = (r([5, 2, 37, 8]), r([5, 2, 41, 8]), r([5, 2, 41, 8]));
        let fused = |q, k, v| attention(q, k, v, None, None, AttentionModuleOptions::default());
        let whole = attention_within(q.clone(), k.clone(), v.clone(), usize::MAX, fused)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let row = 2 * 41 * 4;
        // 37 rows of 5 items: 2 items a piece (batch split), then 10 rows a piece (row split).
        for budget in [2 * 37 * row, 10 * row, row] {
            let split = attention_within(q.clone(), k.clone(), v.clone(), budget, fused)
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            let worst = whole
                .iter()
                .zip(&split)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(worst <= 1e-6, "budget {budget}: max difference {worst}");
            let exact = attention_within(q.clone(), k.clone(), v.clone(), budget, exact_attention)
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            let worst = whole
                .iter()
                .zip(&exact)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(
                worst <= 1e-5,
                "budget {budget}: composed attention differs by {worst}"
            );
        }
    }

    /// The composed attention is what the GPU's f32 path runs: large scores (softmax must
    /// subtract the row max) and f64 against an f64 reference written out in loops.
    #[test]
    fn exact_attention_matches_the_definition() {
        let dev = Device::flex();
        let (lq, lk, d) = (5, 7, 4);
        let r = |s: [usize; 4], sd| {
            Tensor::<4>::random(s, Distribution::Normal(0.0, sd), (&dev, DType::F64))
        };
        let (q, k, v) = (
            r([1, 1, lq, d], 6.0),
            r([1, 1, lk, d], 6.0),
            r([1, 1, lk, d], 1.0),
        );
        let got = exact_attention(q.clone(), k.clone(), v.clone())
            .into_data()
            .try_to_vec::<f64>()
            .unwrap();
        let [q, k, v] = [q, k, v].map(|t| t.into_data().try_to_vec::<f64>().unwrap());
        for i in 0..lq {
            let s: Vec<f64> = (0..lk)
                .map(|j| {
                    (0..d).map(|c| q[i * d + c] * k[j * d + c]).sum::<f64>() / (d as f64).sqrt()
                })
                .collect();
            let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
            let z: f64 = e.iter().sum();
            for c in 0..d {
                let want = (0..lk).map(|j| e[j] / z * v[j * d + c]).sum::<f64>();
                assert!(
                    (got[i * d + c] - want).abs() < 1e-12,
                    "row {i} col {c}: {} vs {want}",
                    got[i * d + c]
                );
            }
        }
    }

    /// Which attention a tensor gets: the flex CPU never takes the composed path (it has
    /// [`crate::cpu::attention`] for f32 inference and burn's exact kernel otherwise).
    #[test]
    fn only_f32_off_the_cpu_needs_the_composed_attention() {
        let q = Tensor::<4>::zeros([1, 1, 2, 4], &Device::flex());
        assert!(!needs_exact_attention(&q));
        assert!(!needs_exact_attention(&q.clone().cast(DType::BF16)));
    }
}
