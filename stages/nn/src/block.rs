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
            AttnScope::Frame => {
                attention(q, k, v, None, None, AttentionModuleOptions::default()).swap_dims(1, 2)
            }
            AttnScope::Global { views } => {
                let bsz = bn / views;
                // [B·N, H, T, d] → [B, H, N·T, d], view-major within the joint sequence.
                let joint = |a: Tensor<4>| {
                    a.reshape([bsz, views, h, t, d])
                        .swap_dims(1, 2)
                        .reshape([bsz, h, views * t, d])
                };
                attention(
                    joint(q),
                    joint(k),
                    joint(v),
                    None,
                    None,
                    AttentionModuleOptions::default(),
                )
                .reshape([bsz, h, views, t, d])
                .permute([0, 2, 3, 1, 4]) // [B, N, T, H, d]
                .reshape([bn, t, h, d])
            }
        };
        self.proj.forward(out.reshape([bn, t, h * d]))
    }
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
        }
    }

    /// `x [B·N, T, C]` → `[B·N, T, C]`.
    pub fn forward(&self, x: Tensor<3>, rope: Option<&RopeTables>, scope: AttnScope) -> Tensor<3> {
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
