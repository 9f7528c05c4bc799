//! Output heads: per-pixel linear heads with pixel shuffle, and the camera head.

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::activation::relu;
use burn::tensor::Tensor;

use crate::layers::linear;
use crate::weights::ParamBuilder;

/// `{name}.proj` Linear(in → c·p²) per patch token, then pixel shuffle by p:
/// output channel k at pixel (p·r + a, p·col + b) is feature k·p² + a·p + b of token (r, col).
#[derive(Module, Debug)]
pub struct PixelShuffleHead {
    pub proj: Linear,
    #[module(skip)]
    pub channels: usize,
    #[module(skip)]
    pub patch: usize,
}

impl PixelShuffleHead {
    pub fn new(
        b: &mut ParamBuilder,
        name: &str,
        in_dim: usize,
        channels: usize,
        patch: usize,
    ) -> Self {
        Self {
            proj: linear(
                b,
                &format!("{name}.proj"),
                in_dim,
                channels * patch * patch,
                true,
            ),
            channels,
            patch,
        }
    }

    /// Patch tokens `[B', h·w, in]` → `[B', h·p, w·p, c]` (channels last).
    pub fn forward(&self, tokens: Tensor<3>, h: usize, w: usize) -> Tensor<4> {
        let [bn, _, _] = tokens.dims();
        let (p, c) = (self.patch, self.channels);
        self.proj
            .forward(tokens)
            .reshape([bn, h, w, c, p, p]) // [B', r, col, k, a, b]
            .permute([0, 1, 4, 2, 5, 3]) // [B', r, a, col, b, k]
            .reshape([bn, h * p, w * p, c])
    }
}

/// Residual MLP block: `x + ReLU(L3(ReLU(L2(ReLU(L1(x))))))` (`res_conv{1,2,3}`).
#[derive(Module, Debug)]
pub struct ResMlp {
    pub res_conv1: Linear,
    pub res_conv2: Linear,
    pub res_conv3: Linear,
}

impl ResMlp {
    pub fn new(b: &mut ParamBuilder, name: &str, d: usize) -> Self {
        Self {
            res_conv1: linear(b, &format!("{name}.res_conv1"), d, d, true),
            res_conv2: linear(b, &format!("{name}.res_conv2"), d, d, true),
            res_conv3: linear(b, &format!("{name}.res_conv3"), d, d, true),
        }
    }

    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let y = relu(self.res_conv1.forward(x.clone()));
        let y = relu(self.res_conv2.forward(y));
        x + relu(self.res_conv3.forward(y))
    }
}

/// Camera head (`camera_head.*`): residual MLPs on the patch tokens, mean over tokens,
/// `ReLU(more_mlps.2(ReLU(more_mlps.0(x))))`, then `fc_t` (3) and `fc_rot` (9, row-major 3×3).
#[derive(Module, Debug)]
pub struct CameraHead {
    pub res_conv: Vec<ResMlp>,
    pub more_mlps_0: Linear,
    pub more_mlps_2: Linear,
    pub fc_t: Linear,
    pub fc_rot: Linear,
}

/// Raw camera-head outputs (before orthogonalisation) and their intermediates.
pub struct CameraRaw {
    /// `[B', P, d]` after the residual blocks.
    pub res_out: Tensor<3>,
    /// `[B', d]`
    pub pooled: Tensor<2>,
    /// `[B', d]`
    pub mlp_out: Tensor<2>,
    /// `[B', 3]`
    pub t: Tensor<2>,
    /// `[B', 9]`
    pub rot: Tensor<2>,
}

impl CameraHead {
    pub fn new(b: &mut ParamBuilder, name: &str, d: usize, res_blocks: usize) -> Self {
        Self {
            res_conv: (0..res_blocks)
                .map(|i| ResMlp::new(b, &format!("{name}.res_conv.{i}"), d))
                .collect(),
            more_mlps_0: linear(b, &format!("{name}.more_mlps.0"), d, d, true),
            more_mlps_2: linear(b, &format!("{name}.more_mlps.2"), d, d, true),
            fc_t: linear(b, &format!("{name}.fc_t"), d, 3, true),
            fc_rot: linear(b, &format!("{name}.fc_rot"), d, 9, true),
        }
    }

    /// Patch tokens `[B', P, d]` (registers already dropped).
    pub fn forward(&self, tokens: Tensor<3>) -> CameraRaw {
        let mut x = tokens;
        for blk in &self.res_conv {
            x = blk.forward(x);
        }
        let [bn, _, d] = x.dims();
        let pooled = x.clone().mean_dim(1).reshape([bn, d]);
        let m = relu(self.more_mlps_0.forward(pooled.clone()));
        let mlp_out = relu(self.more_mlps_2.forward(m));
        CameraRaw {
            res_out: x,
            t: self.fc_t.forward(mlp_out.clone()),
            rot: self.fc_rot.forward(mlp_out.clone()),
            pooled,
            mlp_out,
        }
    }
}
