//! Floating-point operations of one pi3 forward pass, counted from the config: 2 FLOPs per
//! multiply-add of every matrix product (linear layers, QK^T and attention x V). Norms,
//! activations, softmax, RoPE and the host SVD are left out (a few percent at most), so
//! achieved GFLOP/s from this count is a slight underestimate.

use crate::config::{BlockStackConfig, Pi3Config};

/// FLOPs of `depth` blocks over `views` sequences of `t` tokens each, where attention spans
/// `span` sequences at a time (1 = per view; `views` = all views jointly).
fn blocks(c: &BlockStackConfig, views: f64, t: f64, span_views: f64) -> f64 {
    let (e, i, m) = (
        c.embed_dim as f64,
        c.inner_dim() as f64,
        c.mlp_hidden_dim() as f64,
    );
    let tokens = views * t;
    let linear = 2.0 * tokens * (e * 3.0 * i + i * e + 2.0 * e * m);
    // QK^T and AV over sequences of span_views * t tokens, views / span_views of them.
    let seq = span_views * t;
    let attn = (views / span_views) * 2.0 * 2.0 * seq * seq * i;
    linear + attn
}

impl Pi3Config {
    /// FLOPs of a forward pass on one sample of `n` views at `h x w` pixels.
    pub fn forward_flops(&self, n: usize, h: usize, w: usize) -> f64 {
        let p = self.patch_size;
        let patches = ((h / p) * (w / p)) as f64;
        let nv = n as f64;
        let enc = &self.encoder.blocks;
        let t_enc = 1.0 + self.encoder.num_register_tokens as f64 + patches;
        let embed = 2.0 * nv * patches * (3 * p * p) as f64 * enc.embed_dim as f64;
        let encoder = blocks(enc, nv, t_enc, 1.0) * enc.depth as f64;
        let dec = &self.decoder.blocks;
        let proj = if enc.embed_dim != dec.embed_dim {
            2.0 * nv * patches * (enc.embed_dim * dec.embed_dim) as f64
        } else {
            0.0
        };
        let t_dec = self.decoder.num_register_tokens as f64 + patches;
        // Even blocks attend within a view, odd blocks across all views.
        let frame = dec.depth.div_ceil(2) as f64;
        let global = (dec.depth / 2) as f64;
        let one = BlockStackConfig {
            depth: 1,
            ..dec.clone()
        };
        let decoder = frame * blocks(&one, nv, t_dec, 1.0) + global * blocks(&one, nv, t_dec, nv);
        let hd = &self.head_decoders;
        let he = hd.blocks.embed_dim as f64;
        let head_dec = |out: usize| {
            2.0 * nv * t_dec * (hd.in_dim as f64 * he + he * out as f64)
                + hd.blocks.depth as f64 * blocks(&hd.blocks, nv, t_dec, 1.0)
        };
        let heads_dec = 2.0 * head_dec(hd.point_conf_out_dim) + head_dec(hd.camera_out_dim);
        let pp = (p * p) as f64;
        let pixel_heads = 2.0 * nv * patches * hd.point_conf_out_dim as f64 * (3.0 * pp + pp);
        let d = self.camera_head.dim as f64;
        let camera = 2.0 * nv * patches * d * d * 3.0 * self.camera_head.res_blocks as f64
            + 2.0 * nv * (2.0 * d * d + 12.0 * d);
        embed + encoder + proj + decoder + heads_dec + pixel_heads + camera
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flops_scale_as_expected() {
        let c = Pi3Config::pi3();
        let f2 = c.forward_flops(2, 224, 518);
        let f8 = c.forward_flops(8, 224, 518);
        // Linear parts scale with N; global attention a bit faster: 4x views, > 4x work.
        assert!(f8 > 4.0 * f2 && f8 < 4.5 * f2, "{f2:e} {f8:e}");
        // Rough size: ~0.9 G params x 2 FLOPs x (tokens per view) dominates.
        let tokens = (224 / 14 * 518 / 14) as f64;
        let approx = 2.0 * 0.95e9 * tokens * 2.0;
        assert!((f2 / approx - 1.0).abs() < 0.35, "{f2:e} vs {approx:e}");
    }
}
