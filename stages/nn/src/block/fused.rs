//! [`super::Block`] on burn flex in f32 as one operation ([`crate::cpu::fused_block`]),
//! with and without autodiff: for training, a custom burn autodiff op whose backward is the
//! fused kernel's, so the step's graph holds one node per block instead of ~60.
//!
//! The op's parents are the block's input and its 18 parameter slots in a fixed order
//! ([`Slot`]); a parameter the config does not have takes a constant that needs no gradient,
//! so it gets none. `OTT3R_FUSED_BLOCK=0` turns the fused path off (burn's composed ops), for
//! baselines and for the tests that compare the two.

use std::sync::{Arc, Mutex};

use burn::tensor::{DType, Device, Tensor, TensorData};
use burn_flex::{Flex, FlexTensor};

use super::{AttnScope, Block};
use crate::cpu::fused_block::{self, Dims, Norm, Saved, Weights};
use crate::rope::RopeTables;

/// The parameter slots after the input, in the op's parent order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(usize)]
enum Slot {
    Norm1Gain = 1,
    Norm1Bias,
    QkvW,
    QkvB,
    QNormGain,
    QNormBias,
    KNormGain,
    KNormBias,
    ProjW,
    ProjB,
    Ls1,
    Norm2Gain,
    Norm2Bias,
    Fc1W,
    Fc1B,
    Fc2W,
    Fc2B,
    Ls2,
}

/// Input plus parameter slots.
const PARENTS: usize = 19;

/// Whether the fused block serves this input: burn flex, f32, not turned off.
pub(crate) fn applies(x: &Tensor<3>) -> bool {
    let dev = x.device();
    let on_flex = dev == Device::flex()
        || (cfg!(feature = "autodiff") && dev.is_autodiff() && is_flex_autodiff(&dev));
    on_flex && x.dtype() == DType::F32 && enabled()
}

#[cfg(feature = "autodiff")]
fn is_flex_autodiff(dev: &Device) -> bool {
    *dev == Device::flex().autodiff()
}

#[cfg(not(feature = "autodiff"))]
fn is_flex_autodiff(_: &Device) -> bool {
    false
}

fn enabled() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("OTT3R_FUSED_BLOCK").map_or(true, |v| v != "0"))
}

/// The block's tensors in slot order (index 0 is the input), `None` for absent parameters.
fn slot_tensors(
    b: &Block,
    x: Tensor<3>,
) -> (Vec<Option<Tensor<1>>>, Tensor<3>, [Vec<usize>; PARENTS]) {
    let v1 = |p: &burn::module::Param<Tensor<1>>| Some(p.val());
    let v2 = |p: &burn::module::Param<Tensor<2>>| {
        let t = p.val();
        let [a, c] = t.dims();
        Some(t.reshape([a * c]))
    };
    let opt1 = |p: &Option<burn::module::Param<Tensor<1>>>| p.as_ref().and_then(v1);
    let a = &b.attn;
    let norm = |n: &Option<burn::nn::LayerNorm>| match n {
        Some(n) => (v1(&n.gamma), n.beta.as_ref().and_then(v1)),
        None => (None, None),
    };
    let (qg, qb) = norm(&a.q_norm);
    let (kg, kb) = norm(&a.k_norm);
    let list = vec![
        None,
        v1(&b.norm1.gamma),
        b.norm1.beta.as_ref().and_then(v1),
        v2(&a.qkv.weight),
        opt1(&a.qkv.bias),
        qg,
        qb,
        kg,
        kb,
        v2(&a.proj.weight),
        opt1(&a.proj.bias),
        b.ls1.as_ref().and_then(|l| v1(&l.gamma)),
        v1(&b.norm2.gamma),
        b.norm2.beta.as_ref().and_then(v1),
        v2(&b.mlp.fc1.weight),
        opt1(&b.mlp.fc1.bias),
        v2(&b.mlp.fc2.weight),
        opt1(&b.mlp.fc2.bias),
        b.ls2.as_ref().and_then(|l| v1(&l.gamma)),
    ];
    // Weights go in flattened (a reshape node, whose backward takes the flat gradient).
    let mut shapes: [Vec<usize>; PARENTS] = Default::default();
    shapes[0] = x.dims().to_vec();
    for (s, t) in shapes.iter_mut().zip(&list).skip(1) {
        if let Some(t) = t {
            *s = t.dims().to_vec();
        }
    }
    (list, x, shapes)
}

/// Host data of one call: the input, the parameters, the RoPE tables, the sizes.
#[derive(Debug)]
struct Host {
    x: FlexTensor,
    params: Vec<Option<FlexTensor>>,
    shapes: [Vec<usize>; PARENTS],
    rope: Option<(Vec<f32>, Vec<f32>)>,
    dims: Dims,
    norm_eps: f32,
    qk_eps: f32,
}

fn contiguous(t: FlexTensor) -> FlexTensor {
    if t.as_slice::<f32>().is_some() {
        t
    } else {
        t.to_contiguous()
    }
}

fn slice(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>()
        .expect("fused block tensors are contiguous f32")
}

impl Host {
    fn weights(&self) -> Weights<'_> {
        let p = |s: Slot| self.params[s as usize].as_ref().map(slice);
        let need = |s: Slot| p(s).unwrap_or_else(|| panic!("fused block: parameter {s:?} missing"));
        let norm = |g: Slot, b: Slot| {
            p(g).map(|gain| Norm {
                gain,
                bias: p(b).expect("LayerNorm without bias"),
            })
        };
        Weights {
            norm1: norm(Slot::Norm1Gain, Slot::Norm1Bias).expect("norm1"),
            norm_eps: self.norm_eps,
            qkv_w: need(Slot::QkvW),
            qkv_b: p(Slot::QkvB),
            q_norm: norm(Slot::QNormGain, Slot::QNormBias),
            k_norm: norm(Slot::KNormGain, Slot::KNormBias),
            qk_eps: self.qk_eps,
            rope: self
                .rope
                .as_ref()
                .map(|(c, s)| (c.as_slice(), s.as_slice())),
            proj_w: need(Slot::ProjW),
            proj_b: p(Slot::ProjB),
            ls1: p(Slot::Ls1),
            norm2: norm(Slot::Norm2Gain, Slot::Norm2Bias).expect("norm2"),
            fc1_w: need(Slot::Fc1W),
            fc1_b: p(Slot::Fc1B),
            fc2_w: need(Slot::Fc2W),
            fc2_b: p(Slot::Fc2B),
            ls2: p(Slot::Ls2),
        }
    }
}

fn rope_host(rope: Option<&RopeTables>) -> Option<(Vec<f32>, Vec<f32>)> {
    rope.map(|r| {
        let v = |t: &Tensor<4>| {
            t.clone()
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .expect("RoPE table")
        };
        (v(&r.cos), v(&r.sin))
    })
}

fn dims(b: &Block, x_dims: [usize; 3], scope: AttnScope) -> Dims {
    let [bn, t, c] = x_dims;
    Dims {
        rows: bn * t,
        tokens: t,
        seq_len: match scope {
            AttnScope::Frame => t,
            AttnScope::Global { views } => views * t,
        },
        embed: c,
        heads: b.attn.num_heads,
        head_dim: b.attn.head_dim,
        hidden: b.mlp.fc1.weight.val().dims()[1],
    }
}

fn to_tensor_data(v: Vec<f32>, shape: &[usize]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(v, shape.to_vec()))
}

/// The block's forward through the fused kernel (the caller checked [`applies`]).
pub(crate) fn forward(
    b: &Block,
    x: Tensor<3>,
    rope: Option<&RopeTables>,
    scope: AttnScope,
) -> Tensor<3> {
    let x_dims = x.dims();
    if let AttnScope::Global { views } = scope {
        assert!(
            x_dims[0].is_multiple_of(views),
            "global attention over {views} views of {} sequences",
            x_dims[0]
        );
    }
    let d = dims(b, x_dims, scope);
    let (norm_eps, qk_eps) = (b.norm_eps as f32, b.attn.qk_norm_eps as f32);
    let (list, x, shapes) = slot_tensors(b, x);
    #[cfg(feature = "autodiff")]
    if x.device().is_autodiff() {
        return autodiff::forward(list, x, shapes, rope_host(rope), d, norm_eps, qk_eps);
    }
    let prim = |t: Tensor<1>| contiguous(t.try_into_primitive::<Flex>().expect("flex tensor"));
    let host = Host {
        x: contiguous(x.try_into_primitive::<Flex>().expect("flex tensor")),
        params: list.into_iter().map(|t| t.map(prim)).collect(),
        shapes,
        rope: rope_host(rope),
        dims: d,
        norm_eps,
        qk_eps,
    };
    let (out, _) = fused_block::forward(slice(&host.x), &host.weights(), &host.dims, false);
    Tensor::from_primitive::<Flex>(to_tensor_data(out, &host.shapes[0]))
}

#[cfg(feature = "autodiff")]
mod autodiff {
    use super::*;
    use burn_autodiff::checkpoint::base::Checkpointer;
    use burn_autodiff::checkpoint::strategy::NoCheckpointing;
    use burn_autodiff::grads::Gradients;
    use burn_autodiff::ops::{Backward, Ops, OpsKind};
    use burn_autodiff::Autodiff;

    type Ad = Autodiff<Flex>;

    /// What the backward reads: the call's host data and the forward's saved activations
    /// (taken out once, so they are freed as soon as the block's backward has run).
    #[derive(Debug)]
    pub(super) struct State {
        host: Host,
        saved: Mutex<Option<Saved>>,
    }

    #[derive(Debug)]
    struct FusedBlockBackward;

    impl Backward<Flex, PARENTS> for FusedBlockBackward {
        type State = Arc<State>;

        fn backward(
            self,
            ops: Ops<Self::State, PARENTS>,
            grads: &mut Gradients,
            _: &mut Checkpointer,
        ) {
            let dout = contiguous(grads.consume::<Flex>(&ops.node));
            let st = &ops.state;
            let saved = st
                .saved
                .lock()
                .expect("fused block state")
                .take()
                .expect("fused block backward runs once");
            let h = &st.host;
            let g = fused_block::backward(slice(&h.x), &h.weights(), &h.dims, saved, slice(&dout));
            let pair = |p: Option<[Vec<f32>; 2]>| match p {
                Some([a, b]) => (Some(a), Some(b)),
                None => (None, None),
            };
            let (qg, qb) = pair(g.q_norm);
            let (kg, kb) = pair(g.k_norm);
            let [n1g, n1b] = g.norm1;
            let [n2g, n2b] = g.norm2;
            let by_slot: [Option<Vec<f32>>; PARENTS] = [
                Some(g.x),
                Some(n1g),
                Some(n1b),
                Some(g.qkv_w),
                g.qkv_b,
                qg,
                qb,
                kg,
                kb,
                Some(g.proj_w),
                g.proj_b,
                g.ls1,
                Some(n2g),
                Some(n2b),
                Some(g.fc1_w),
                g.fc1_b,
                Some(g.fc2_w),
                g.fc2_b,
                g.ls2,
            ];
            for ((parent, grad), shape) in ops.parents.iter().zip(by_slot).zip(&h.shapes) {
                if let (Some(node), Some(grad)) = (parent, grad) {
                    grads.register::<Flex>(node.id, to_tensor_data(grad, shape));
                }
            }
        }
    }

    pub(super) fn forward(
        list: Vec<Option<Tensor<1>>>,
        x: Tensor<3>,
        shapes: [Vec<usize>; PARENTS],
        rope: Option<(Vec<f32>, Vec<f32>)>,
        dims: Dims,
        norm_eps: f32,
        qk_eps: f32,
    ) -> Tensor<3> {
        let dev = x.device();
        let to_ad = |t: Tensor<1>| t.try_into_primitive::<Ad>().expect("autodiff flex tensor");
        let (x_prim, x_guard) = x
            .try_into_primitive::<Ad>()
            .expect("autodiff flex tensor")
            .into_parts();
        let mut guards = Vec::with_capacity(PARENTS);
        guards.push(x_guard);
        let mut params = vec![None];
        for t in list.into_iter().skip(1) {
            match t {
                Some(t) => {
                    let (p, g) = to_ad(t).into_parts();
                    guards.push(g);
                    params.push(Some(contiguous(p)));
                }
                None => {
                    // An absent parameter: a constant leaf, which needs no gradient.
                    let (_, g) = to_ad(Tensor::<1>::zeros([1], &dev)).into_parts();
                    guards.push(g);
                    params.push(None);
                }
            }
        }
        let guards: [_; PARENTS] = guards.try_into().expect("one guard per slot");
        let host = Host {
            x: contiguous(x_prim),
            params,
            shapes,
            rope,
            dims,
            norm_eps,
            qk_eps,
        };
        let shape = host.shapes[0].clone();
        let out = match FusedBlockBackward
            .prepare::<NoCheckpointing>(guards)
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let (out, saved) =
                    fused_block::forward(slice(&host.x), &host.weights(), &host.dims, true);
                let state = Arc::new(State {
                    host,
                    saved: Mutex::new(saved),
                });
                prep.finish(state, to_tensor_data(out, &shape))
            }
            OpsKind::UnTracked(prep) => {
                let (out, _) =
                    fused_block::forward(slice(&host.x), &host.weights(), &host.dims, false);
                prep.finish(to_tensor_data(out, &shape))
            }
        };
        Tensor::from_primitive::<Ad>(out)
    }
}

#[cfg(all(test, feature = "autodiff"))]
mod tests {
    use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
    use burn::tensor::{Tensor, TensorData};

    use super::*;
    use crate::config::BlockStackConfig;
    use crate::rope::grid_positions;
    use crate::weights::ParamBuilder;

    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f32 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        }
        fn vec(&mut self, n: usize, scale: f32, offset: f32) -> Vec<f32> {
            (0..n).map(|_| offset + scale * self.next()).collect()
        }
    }

    /// Every parameter random (gains around 1, the rest around 0), so no bias or gain is a
    /// zero or a one that would hide a missing term.
    struct Randomise(Lcg);
    impl ModuleMapper for Randomise {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            param.map(|t| {
                let (shape, dev) = (t.dims(), t.device());
                let n = shape.iter().product();
                let offset = if D == 1 { 0.8 } else { 0.0 };
                let v = self.0.vec(n, if D == 1 { 0.6 } else { 0.5 }, offset);
                let t = Tensor::<D>::from_data(TensorData::new(v, shape), &dev);
                if dev.is_autodiff() {
                    t.set_require_grad(true)
                } else {
                    t
                }
            })
        }
    }

    struct Collect<'a>(&'a burn::tensor::Gradients, Vec<(Vec<usize>, Vec<f32>)>);
    impl ModuleVisitor for Collect<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            let t = p.val();
            let g = t.grad(self.0).expect("every parameter gets a gradient");
            self.1.push((
                t.dims().to_vec(),
                g.into_data().try_into_vec::<f32>().unwrap(),
            ));
        }
    }

    fn cfg(rope_qk: bool, layer_scale: bool, bias: [bool; 3]) -> BlockStackConfig {
        BlockStackConfig {
            embed_dim: 16,
            depth: 1,
            num_heads: 2,
            head_dim: None,
            mlp_ratio: 1.5,
            mlp_hidden_dim: None,
            qkv_bias: bias[0],
            proj_bias: bias[1],
            ffn_bias: bias[2],
            qk_norm: rope_qk,
            qk_norm_eps: 1e-6,
            layer_scale,
            layer_scale_init: 0.5,
            norm_eps: 1e-5,
        }
    }

    fn max_rel(a: &[f32], b: &[f32]) -> f32 {
        let top = b.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-3);
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
            / top
    }

    /// Output and every gradient (input's first, then the parameters' in visit order) of
    /// `Σ w ⊙ block(x)`.
    fn run(
        block: &Block,
        x: &[f32],
        w: &[f32],
        dims: [usize; 3],
        rope: Option<&RopeTables>,
        scope: AttnScope,
        fused: bool,
    ) -> (Vec<f32>, Vec<(Vec<usize>, Vec<f32>)>) {
        let dev = Device::flex().autodiff();
        let xt =
            Tensor::<3>::from_data(TensorData::new(x.to_vec(), dims), &dev).set_require_grad(true);
        let wt = Tensor::<3>::from_data(TensorData::new(w.to_vec(), dims), &dev);
        let out = if fused {
            forward(block, xt.clone(), rope, scope)
        } else {
            block.forward_composed(xt.clone(), rope, scope)
        };
        let grads = (out.clone() * wt).sum().backward();
        let mut c = Collect(
            &grads,
            vec![(
                dims.to_vec(),
                xt.grad(&grads)
                    .unwrap()
                    .into_data()
                    .try_into_vec::<f32>()
                    .unwrap(),
            )],
        );
        block.visit(&mut c);
        (out.into_data().try_into_vec::<f32>().unwrap(), c.1)
    }

    /// The fused block's output and every gradient against burn's composed ops, for each
    /// variant the models use: the encoder's (no RoPE, no q/k norm), the decoder's frame and
    /// global blocks (RoPE, q/k norm), with and without LayerScale and biases.
    #[test]
    fn matches_the_composed_block() {
        let dev = Device::flex().autodiff();
        let (h, w) = (2, 3);
        let t = 1 + h * w;
        let positions = grid_positions(1, h, w);
        let variants = [
            (false, true, [true, true, true], AttnScope::Frame),
            (true, true, [false, true, false], AttnScope::Frame),
            (
                true,
                true,
                [true, false, true],
                AttnScope::Global { views: 2 },
            ),
            (
                true,
                false,
                [false, false, false],
                AttnScope::Global { views: 4 },
            ),
            (
                false,
                false,
                [true, true, true],
                AttnScope::Global { views: 2 },
            ),
        ];
        for (k, (rope_qk, ls, bias, scope)) in variants.into_iter().enumerate() {
            let c = cfg(rope_qk, ls, bias);
            let mut pb = ParamBuilder::fresh(&dev);
            let block = Block::new(&mut pb, "b", &c).map(&mut Randomise(Lcg(7 + k as u64)));
            let rope =
                rope_qk.then(|| RopeTables::new(&positions, c.head_dim(), 100.0, &dev, DType::F32));
            let dims = [4, t, c.embed_dim];
            let n = dims.iter().product();
            let mut r = Lcg(100 + k as u64);
            let (x, wv) = (r.vec(n, 4.0, 0.3), r.vec(n, 2.0, 0.0));
            let (out_f, g_f) = run(&block, &x, &wv, dims, rope.as_ref(), scope, true);
            let (out_c, g_c) = run(&block, &x, &wv, dims, rope.as_ref(), scope, false);
            let e = max_rel(&out_f, &out_c);
            assert!(e < 1e-5, "variant {k}: output differs by {e} (relative)");
            assert_eq!(g_f.len(), g_c.len());
            for (j, ((sf, gf), (sc, gc))) in g_f.iter().zip(&g_c).enumerate() {
                assert_eq!(sf, sc, "variant {k}: gradient {j} shape");
                let e = max_rel(gf, gc);
                assert!(
                    e < 1e-4,
                    "variant {k}: gradient {j} {sf:?} differs by {e} (relative)"
                );
            }
            // Without autodiff the same forward.
            let plain = Device::flex();
            let b2 = Block::new(&mut ParamBuilder::fresh(&plain), "b", &c)
                .map(&mut Randomise(Lcg(7 + k as u64)));
            let xt = Tensor::<3>::from_data(TensorData::new(x.clone(), dims), &plain);
            let rope2 = rope_qk
                .then(|| RopeTables::new(&positions, c.head_dim(), 100.0, &plain, DType::F32));
            let out = forward(&b2, xt, rope2.as_ref(), scope)
                .into_data()
                .try_into_vec::<f32>()
                .unwrap();
            let e = max_rel(&out, &out_c);
            assert!(e < 1e-5, "variant {k}: inference output differs by {e}");
        }
    }
}
