//! Small layers built from a [`ParamBuilder`] with PyTorch key names.

use burn::module::{Module, Param};
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::tensor::activation::gelu;
use burn::tensor::Tensor;

use crate::weights::{Init, ParamBuilder};

/// `Linear(d_in → d_out)` under `{name}.weight` ([out, in] in the file) and `{name}.bias`.
///
/// Fresh weights are N(0, 1/d_in), biases 0.
pub fn linear(b: &mut ParamBuilder, name: &str, d_in: usize, d_out: usize, bias: bool) -> Linear {
    let std = (1.0 / d_in as f64).sqrt();
    Linear {
        weight: b.linear_weight(&format!("{name}.weight"), d_in, d_out, Init::Normal(std)),
        bias: bias.then(|| b.param(&format!("{name}.bias"), [d_out], Init::Const(0.0))),
    }
}

/// Affine `LayerNorm(d)` with the given epsilon under `{name}.weight` / `{name}.bias`.
pub fn layer_norm(b: &mut ParamBuilder, name: &str, d: usize, eps: f64) -> LayerNorm {
    // burn's LayerNorm keeps epsilon private: build it from its config, then set the params.
    let mut ln = LayerNormConfig::new(d).with_epsilon(eps).init(b.device());
    ln.gamma = b.param(&format!("{name}.weight"), [d], Init::Const(1.0));
    ln.beta = Some(b.param(&format!("{name}.bias"), [d], Init::Const(0.0)));
    ln
}

/// Per-channel LayerScale `x ↦ γ ⊙ x` under `{name}.gamma`.
#[derive(Module, Debug)]
pub struct LayerScale {
    pub gamma: Param<Tensor<1>>,
}

impl LayerScale {
    pub fn new(b: &mut ParamBuilder, name: &str, d: usize, init: f64) -> Self {
        Self {
            gamma: b.param(&format!("{name}.gamma"), [d], Init::Const(init)),
        }
    }

    /// `x [.., d] ⊙ γ [d]`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        x * self.gamma.val().unsqueeze()
    }
}

/// Transformer MLP: `fc2(GELU_erf(fc1(x)))`, C → hidden → C.
#[derive(Module, Debug)]
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl Mlp {
    pub fn new(b: &mut ParamBuilder, name: &str, d: usize, hidden: usize, bias: bool) -> Self {
        Self {
            fc1: linear(b, &format!("{name}.fc1"), d, hidden, bias),
            fc2: linear(b, &format!("{name}.fc2"), hidden, d, bias),
        }
    }

    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let h = self.fc1.forward(x);
        // burn flex's GELU is scalar and single-threaded (crate::cpu::gelu).
        let h = if crate::cpu::applies(&h) {
            crate::cpu::gelu::gelu(h)
        } else {
            gelu(h)
        };
        self.fc2.forward(h)
    }
}
