//! The alternating frame/global decoder and the per-output head decoders.

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::Tensor;

use crate::block::{AttnScope, Block};
use crate::config::{BlockStackConfig, DecoderConfig};
use crate::layers::linear;
use crate::probe::Probe;
use crate::rope::RopeTables;
use crate::weights::{Init, ParamBuilder};

/// Decoder (`decoder.{i}` blocks and `register_token`).
///
/// Tokens `[B·N, R + P, C]` (registers prepended, the same for every view; no reference-view
/// token). Block i even: frame attention per view; i odd: global attention over all N views'
/// tokens jointly. Output: the last two block outputs concatenated on channels `[B·N, T, 2C]`.
/// Memory is linear in N except for the global attention core itself.
#[derive(Module, Debug)]
pub struct AlternatingDecoder {
    /// `[1, 1, R, C]`
    pub register_token: Param<Tensor<4>>,
    pub blocks: Vec<Block>,
}

impl AlternatingDecoder {
    pub fn new(b: &mut ParamBuilder, cfg: &DecoderConfig) -> Self {
        let (r, c) = (cfg.num_register_tokens, cfg.blocks.embed_dim);
        Self {
            register_token: b.param("register_token", [1, 1, r, c], Init::Normal(1e-6)),
            blocks: (0..cfg.blocks.depth)
                .map(|i| Block::new(b, &format!("decoder.{i}"), &cfg.blocks))
                .collect(),
        }
    }

    /// `patch_tokens [B·N, P, C]` for `views` views per scene → `[B·N, T, 2C]`.
    /// `rope` must be built for the R + P positions of one view.
    pub fn forward(
        &self,
        patch_tokens: Tensor<3>,
        views: usize,
        rope: &RopeTables,
        probe: &mut Probe,
    ) -> Tensor<3> {
        let [bn, _, c] = patch_tokens.dims();
        let [_, _, r, _] = self.register_token.dims();
        let regs = self
            .register_token
            .val()
            .reshape([1, r, c])
            .expand([bn, r, c]);
        let mut x = Tensor::cat(vec![regs, patch_tokens], 1);
        let depth = self.blocks.len();
        assert!(
            depth >= 2,
            "the decoder needs at least 2 blocks (got {depth})"
        );
        let mut outs = Vec::with_capacity(2);
        for (i, blk) in self.blocks.iter().enumerate() {
            let scope = if i % 2 == 0 {
                AttnScope::Frame
            } else {
                AttnScope::Global { views }
            };
            x = blk.forward(x, Some(rope), scope);
            probe.put(&format!("debug.decoder_block{i}"), &x);
            if i + 2 >= depth {
                outs.push(x.clone());
            }
        }
        let out = Tensor::cat(outs, 2);
        probe.put("debug.decoder_tokens", &out);
        out
    }
}

/// Head decoder (`{name}.projects`, `{name}.blocks.{i}`, `{name}.linear_out`): projection
/// in_dim → C', frame-attention blocks with RoPE, linear to `out_dim`; no final norm.
#[derive(Module, Debug)]
pub struct HeadDecoder {
    pub projects: Linear,
    pub blocks: Vec<Block>,
    pub linear_out: Linear,
}

impl HeadDecoder {
    pub fn new(
        b: &mut ParamBuilder,
        name: &str,
        cfg: &BlockStackConfig,
        in_dim: usize,
        out_dim: usize,
    ) -> Self {
        let c = cfg.embed_dim;
        Self {
            projects: linear(b, &format!("{name}.projects"), in_dim, c, true),
            blocks: (0..cfg.depth)
                .map(|i| Block::new(b, &format!("{name}.blocks.{i}"), cfg))
                .collect(),
            linear_out: linear(b, &format!("{name}.linear_out"), c, out_dim, true),
        }
    }

    /// `[B·N, T, in_dim]` → `[B·N, T, out_dim]` (registers still included).
    pub fn forward(&self, x: Tensor<3>, rope: &RopeTables) -> Tensor<3> {
        let mut x = self.projects.forward(x);
        for blk in &self.blocks {
            x = blk.forward(x, Some(rope), AttnScope::Frame);
        }
        self.linear_out.forward(x)
    }
}
