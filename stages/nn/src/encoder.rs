//! DINOv2-style ViT encoder with a cls token and register tokens.
//!
//! `[B', 3, H, W]` → patch embedding (Conv2d p×p, stride p) → `[B', P, C]` (row-major tokens)
//! → prepend cls, add the position embedding (cls entry + grid resized to (h, w)) → insert the
//! registers after cls (no position embedding) → `[cls, regs, patches]` → blocks → LayerNorm →
//! patch tokens `[B', P, C]`.

use burn::module::{Module, Param};
use burn::nn::LayerNorm;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::Tensor;

use crate::block::{AttnScope, Block};
use crate::config::EncoderConfig;
use crate::layers::layer_norm;
use crate::pos_embed::resize_grid;
use crate::probe::Probe;
use crate::weights::{Init, ParamBuilder};

/// Patch embedding: Conv2d(3 → C, kernel = stride = p), with bias (`{name}.proj.*`).
#[derive(Module, Debug)]
pub struct PatchEmbed {
    /// `[C, 3, p, p]`, PyTorch layout.
    pub weight: Param<Tensor<4>>,
    pub bias: Param<Tensor<1>>,
    #[module(skip)]
    pub patch: usize,
}

impl PatchEmbed {
    pub fn new(b: &mut ParamBuilder, name: &str, in_ch: usize, dim: usize, patch: usize) -> Self {
        let fan_in = (in_ch * patch * patch) as f64;
        Self {
            weight: b.param(
                &format!("{name}.proj.weight"),
                [dim, in_ch, patch, patch],
                Init::Normal(fan_in.sqrt().recip()),
            ),
            bias: b.param(&format!("{name}.proj.bias"), [dim], Init::Const(0.0)),
            patch,
        }
    }

    /// `[B', 3, H, W]` → `[B', h·w, C]`, token = row·w + col.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<3> {
        let p = self.patch;
        let y = conv2d(
            x,
            self.weight.val(),
            Some(self.bias.val()),
            ConvOptions::new([p, p], [0, 0], [1, 1], 1),
        ); // [B', C, h, w]
        y.flatten::<3>(2, 3).swap_dims(1, 2)
    }
}

/// The ViT encoder (`encoder.*`).
#[derive(Module, Debug)]
pub struct VitEncoder {
    pub patch_embed: PatchEmbed,
    /// `[1, 1, C]`
    pub cls_token: Param<Tensor<3>>,
    /// `[1, 1 + M0·M1, C]`: entry 0 for cls, then the stored M0×M1 grid.
    pub pos_embed: Param<Tensor<3>>,
    /// `[1, R, C]`
    pub register_tokens: Option<Param<Tensor<3>>>,
    pub blocks: Vec<Block>,
    pub norm: LayerNorm,
    #[module(skip)]
    pub pos_grid: [usize; 2],
    #[module(skip)]
    pub num_register_tokens: usize,
}

/// Encoder outputs.
pub struct EncoderOutput {
    /// Final-normed patch tokens `[B', P, C]` (these feed the decoder).
    pub patch_tokens: Tensor<3>,
}

impl VitEncoder {
    pub fn new(b: &mut ParamBuilder, name: &str, cfg: &EncoderConfig, patch: usize) -> Self {
        let c = cfg.blocks.embed_dim;
        let g = cfg.pos_embed_grid;
        let r = cfg.num_register_tokens;
        Self {
            cls_token: b.param(&format!("{name}.cls_token"), [1, 1, c], Init::Normal(1e-6)),
            pos_embed: b.param(
                &format!("{name}.pos_embed"),
                [1, 1 + g[0] * g[1], c],
                Init::Normal(0.02),
            ),
            register_tokens: (r > 0).then(|| {
                b.param(
                    &format!("{name}.register_tokens"),
                    [1, r, c],
                    Init::Normal(1e-6),
                )
            }),
            patch_embed: PatchEmbed::new(b, &format!("{name}.patch_embed"), 3, c, patch),
            blocks: (0..cfg.blocks.depth)
                .map(|i| Block::new(b, &format!("{name}.blocks.{i}"), &cfg.blocks))
                .collect(),
            norm: layer_norm(b, &format!("{name}.norm"), c, cfg.blocks.norm_eps),
            pos_grid: g,
            num_register_tokens: r,
        }
    }

    /// Position embedding for an h×w patch grid: `[1, 1 + h·w, C]`.
    ///
    /// The stored grid is resized unless it already is h×w with a square image (the reference
    /// skips exactly when the token count equals M² and H == W, which for a square stored grid
    /// means h = w = M).
    pub fn interpolated_pos_embed(&self, h: usize, w: usize) -> Tensor<3> {
        let pe = self.pos_embed.val();
        let [_, n, c] = pe.dims();
        let [m0, m1] = self.pos_grid;
        if h == m0 && w == m1 && h == w {
            return pe;
        }
        let cls = pe.clone().narrow(1, 0, 1);
        let grid = pe.narrow(1, 1, n - 1).reshape([m0, m1, c]);
        let (device, dtype) = (grid.device(), grid.dtype());
        let grid = resize_grid(grid, h, w, &device, dtype).reshape([1, h * w, c]);
        Tensor::cat(vec![cls, grid], 1)
    }

    /// `x [B', 3, H, W]` (normalised) → patch tokens; records `debug.encoder_*`.
    pub fn forward(&self, x: Tensor<4>, probe: &mut Probe) -> EncoderOutput {
        let [bn, _, hh, ww] = x.dims();
        let p = self.patch_embed.patch;
        let (h, w) = (hh / p, ww / p);
        let patches = self.patch_embed.forward(x);
        probe.put("debug.encoder_patch_embed", &patches);
        let [_, np, c] = patches.dims();
        let pos = self.interpolated_pos_embed(h, w);
        probe.put("debug.encoder_pos_embed", &pos);
        let cls = self.cls_token.val().expand([bn, 1, c]);
        let with_pos = Tensor::cat(vec![cls, patches], 1) + pos;
        let mut parts = vec![with_pos.clone().narrow(1, 0, 1)];
        if let Some(reg) = &self.register_tokens {
            parts.push(reg.val().expand([bn, self.num_register_tokens, c]));
        }
        parts.push(with_pos.narrow(1, 1, np));
        let mut t = Tensor::cat(parts, 1);
        probe.put("debug.encoder_tokens_in", &t);
        for (i, blk) in self.blocks.iter().enumerate() {
            t = blk.forward(t, None, AttnScope::Frame);
            probe.put(&format!("debug.encoder_block{i}"), &t);
        }
        let t = self.norm.forward(t);
        let r = self.num_register_tokens;
        if probe.enabled() {
            probe.put(
                "debug.encoder_cls_token",
                &t.clone().narrow(1, 0, 1).reshape([bn, c]),
            );
            if r > 0 {
                probe.put("debug.encoder_reg_tokens", &t.clone().narrow(1, 1, r));
            }
        }
        let patch_tokens = t.narrow(1, 1 + r, np);
        probe.put("debug.encoder_tokens", &patch_tokens);
        EncoderOutput { patch_tokens }
    }
}
