//! Which state-dict name each trainable parameter of a [`Pi3`] has, and host copies of the
//! parameters and their gradients, all in burn's module-visit order.
//!
//! Names are declared once, in the module constructors, through [`ParamBuilder`]; burn's
//! [`ModuleVisitor`] sees the parameters without names, in field order, which need not be the
//! order the constructors ask for them. [`ParamLayout::discover`] therefore builds the model
//! once from an in-memory "tag" state dict in which tensor `i` holds `i + 1` at its first element
//! and `-1` at its second: reading the visited parameters back tells which file tensor each one
//! is and whether it is stored transposed (PyTorch `Linear` weights `[out, in]` are kept as
//! burn's `[in, out]`). Any parameter that does not map one-to-one onto a file tensor is a
//! programming error and panics with the names involved.

use std::path::Path;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor, TensorData};

use crate::config::Pi3Config;
use crate::model::Pi3;
use crate::safetensors::{SafeTensors, SafetensorsError, Values};
use crate::weights::ParamBuilder;

/// One trainable parameter, in visit order.
#[derive(Debug, Clone, PartialEq)]
pub struct Slot {
    /// State-dict name (the reference's).
    pub name: String,
    /// Shape in the state dict.
    pub file_shape: Vec<usize>,
    /// Shape of the burn parameter.
    pub model_shape: Vec<usize>,
    /// The burn parameter is the 2-D transpose of the file tensor.
    pub transposed: bool,
}

impl Slot {
    pub fn numel(&self) -> usize {
        self.model_shape.iter().product()
    }

    /// Model-layout values → file layout.
    pub fn to_file(&self, v: &[f32]) -> Vec<f32> {
        if !self.transposed {
            return v.to_vec();
        }
        let (i, o) = (self.model_shape[0], self.model_shape[1]);
        let mut out = vec![0.0; v.len()];
        for a in 0..i {
            for b in 0..o {
                out[b * i + a] = v[a * o + b];
            }
        }
        out
    }

    /// File-layout values → model layout.
    pub fn from_file(&self, v: &[f32]) -> Vec<f32> {
        if !self.transposed {
            return v.to_vec();
        }
        let (i, o) = (self.model_shape[0], self.model_shape[1]);
        let mut out = vec![0.0; v.len()];
        for a in 0..i {
            for b in 0..o {
                out[a * o + b] = v[b * i + a];
            }
        }
        out
    }
}

/// Every trainable parameter's name and layout, and the non-trainable buffers of the state dict.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamLayout {
    pub slots: Vec<Slot>,
    /// `(name, shape)` of state-dict entries that are not parameters (`image_mean`, `image_std`).
    pub buffers: Vec<(String, Vec<usize>)>,
}

impl ParamLayout {
    /// See the module docs.
    pub fn discover(config: &Pi3Config) -> Self {
        let device = Device::flex();
        // What the constructors ask for, with file shapes.
        let mut counter = ParamBuilder::fresh(&device);
        let _ = Pi3::build(config, &mut counter);
        let requested: Vec<(String, Vec<usize>)> = counter.requested().to_vec();

        let tensors: Vec<(String, Vec<usize>, Vec<f32>)> = requested
            .iter()
            .enumerate()
            .map(|(i, (name, shape))| {
                let n: usize = shape.iter().product();
                let mut v = vec![0.0f32; n];
                if n > 0 {
                    v[0] = (i + 1) as f32;
                }
                if n > 1 {
                    v[1] = -1.0;
                }
                (name.clone(), shape.clone(), v)
            })
            .collect();
        let tags = Path::new("<parameter tags>");
        let bytes = safetensors_bytes(&tensors, tags).expect("tag state dict serialises");
        let file = SafeTensors::parse(bytes, tags.into()).expect("tag state dict parses");
        let mut b = ParamBuilder::from_safetensors(&file, &device);
        let model = Pi3::build(config, &mut b);
        b.finish().expect("tag state dict matches the model");

        let values = HostParams::read(&model);
        let mut taken = vec![false; requested.len()];
        let mut slots = Vec::with_capacity(values.shapes.len());
        for (v, shape) in values.values.iter().zip(&values.shapes) {
            let tag = v.first().copied().unwrap_or(0.0);
            let idx = tag as usize;
            assert!(
                tag >= 1.0 && tag.fract() == 0.0 && idx <= requested.len() && !taken[idx - 1],
                "parameter of shape {shape:?} does not map onto one state-dict tensor (tag {tag})"
            );
            taken[idx - 1] = true;
            let (name, file_shape) = &requested[idx - 1];
            let n: usize = shape.iter().product();
            assert_eq!(
                n,
                file_shape.iter().product::<usize>(),
                "`{name}`: element count"
            );
            let transposed = if n < 2 || v[1] == -1.0 {
                false
            } else {
                let t = shape.len() == 2
                    && file_shape.len() == 2
                    && shape[0] == file_shape[1]
                    && shape[1] == file_shape[0]
                    && v[shape[1]] == -1.0;
                assert!(t, "`{name}`: parameter {shape:?} is neither file layout {file_shape:?} nor its transpose");
                true
            };
            slots.push(Slot {
                name: name.clone(),
                file_shape: file_shape.clone(),
                model_shape: shape.clone(),
                transposed,
            });
        }
        let buffers = requested
            .iter()
            .zip(&taken)
            .filter(|(_, t)| !**t)
            .map(|(r, _)| r.clone())
            .collect();
        Self { slots, buffers }
    }
}

/// Host copies of values (parameters, gradients, moments) in visit order, model layout.
#[derive(Debug, Clone, PartialEq)]
pub struct HostParams {
    pub values: Vec<Vec<f32>>,
    pub shapes: Vec<Vec<usize>>,
}

impl HostParams {
    /// Every parameter's values (initialising lazy ones, in visit order).
    pub fn read(model: &Pi3) -> Self {
        struct Reader(HostParams);
        impl ModuleVisitor for Reader {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let t = param.val();
                self.0.shapes.push(t.dims().to_vec());
                self.0.values.push(to_host(t));
            }
        }
        let mut r = Reader(HostParams {
            values: Vec::new(),
            shapes: Vec::new(),
        });
        model.visit(&mut r);
        r.0
    }

    /// Every parameter's gradient in `grads` (zeros for a parameter the loss does not reach).
    pub fn grads(model: &Pi3, grads: &burn::tensor::Gradients) -> Vec<Vec<f32>> {
        struct Grads<'a>(&'a burn::tensor::Gradients, Vec<Vec<f32>>);
        impl ModuleVisitor for Grads<'_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let t = param.val();
                let n: usize = t.dims().iter().product();
                self.1.push(match t.grad(self.0) {
                    Some(g) => to_host(g),
                    None => vec![0.0; n],
                });
            }
        }
        let mut g = Grads(grads, Vec::new());
        model.visit(&mut g);
        g.1
    }
}

/// Replace every parameter's value by `values[i]` (visit order), keeping its id, as a fresh
/// gradient-retaining leaf on the parameter's device.
pub fn write_params(model: Pi3, values: &[Vec<f32>]) -> Pi3 {
    struct Writer<'a>(&'a [Vec<f32>], usize);
    impl ModuleMapper for Writer<'_> {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let v = self.0[self.1].clone();
            self.1 += 1;
            param.map(|t| {
                let (shape, device) = (t.dims(), t.device());
                // The parameter keeps its dtype (bf16 replicas round the f32 master values).
                let new = Tensor::<D>::from_data(TensorData::new(v, shape), (&device, t.dtype()));
                if device.is_autodiff() {
                    new.set_require_grad(true)
                } else {
                    new
                }
            })
        }
    }
    let mut w = Writer(values, 0);
    let model = model.map(&mut w);
    assert_eq!(w.1, values.len(), "parameter count changed");
    model
}

/// A tensor's values as host `f32`.
pub fn to_host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("float tensor")
}

/// An in-memory safetensors file of F32 tensors ([`crate::safetensors::to_bytes`]); `path` names
/// it in the error.
pub fn safetensors_bytes(
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    path: &Path,
) -> Result<Vec<u8>, SafetensorsError> {
    crate::safetensors::to_bytes(
        tensors
            .iter()
            .map(|(name, shape, v)| (name.as_str(), shape.as_slice(), Values::F32(v))),
        path,
    )
}
