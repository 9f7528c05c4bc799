//! Parameter creation: either fresh (lazily initialised, for training or counting) or taken
//! from a safetensors state dict with the reference's key names.
//!
//! Every module constructor asks a [`ParamBuilder`] for its tensors by full name and PyTorch
//! shape, so names and shapes are declared exactly once. When loading, each problem (missing
//! key, wrong shape, unsupported dtype) is recorded and a zero placeholder is returned, so the
//! whole model is visited and [`ParamBuilder::finish`] reports every problem, plus every key of
//! the file nobody asked for, in one [`LoadError`].

use std::collections::BTreeSet;
use std::fmt;
use std::path::PathBuf;

use burn::module::{Param, ParamId};
use burn::tensor::{DType, Device, Distribution, Shape, Tensor, TensorData};
use thiserror::Error;

use crate::safetensors::{Dtype, SafeTensors, SafetensorsError};

/// How a fresh (not loaded) parameter is initialised.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// N(0, std²).
    Normal(f64),
    /// Every entry equal to the value (0 for biases, 1 for norm weights, LayerScale init).
    Const(f64),
}

/// One state-dict entry that does not fit the model.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WeightProblem {
    /// The model needs `name` with `expected` shape; the file lacks it.
    Missing { name: String, expected: Vec<usize> },
    /// The file has `name`, the model does not use it.
    Unexpected { name: String, actual: Vec<usize> },
    /// Both have `name`, with different shapes.
    WrongShape {
        name: String,
        expected: Vec<usize>,
        actual: Vec<usize>,
    },
    /// `name` is stored with a dtype that cannot become a float parameter.
    WrongDtype { name: String, dtype: String },
}

impl fmt::Display for WeightProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Missing { name, expected } => {
                write!(f, "missing: `{name}` (expected shape {expected:?})")
            }
            Self::Unexpected { name, actual } => {
                write!(
                    f,
                    "unexpected: `{name}` (shape {actual:?}) is not used by the model"
                )
            }
            Self::WrongShape {
                name,
                expected,
                actual,
            } => write!(
                f,
                "wrong shape: `{name}` expected {expected:?}, file has {actual:?}"
            ),
            Self::WrongDtype { name, dtype } => {
                write!(
                    f,
                    "wrong dtype: `{name}` is {dtype}, expected F32, F16 or BF16"
                )
            }
        }
    }
}

/// Why weights could not be loaded.
#[derive(Debug, Error)]
pub enum LoadError {
    /// The file could not be read or parsed (truncated, corrupt, unreadable).
    #[error(transparent)]
    File(#[from] SafetensorsError),
    /// The file parsed but its tensors do not match the model.
    #[error("{}", mismatch_message(.path, .problems))]
    Mismatch {
        path: PathBuf,
        problems: Vec<WeightProblem>,
    },
    /// The configuration is inconsistent.
    #[error("invalid Pi3 configuration: {0}")]
    Config(#[source] crate::config::Pi3ConfigError),
}

fn mismatch_message(path: &std::path::Path, problems: &[WeightProblem]) -> String {
    let count = |f: fn(&WeightProblem) -> bool| problems.iter().filter(|p| f(p)).count();
    let mut s = format!(
        "weights file {} does not match the model: {} missing, {} unexpected, {} wrong shape, {} wrong dtype",
        path.display(),
        count(|p| matches!(p, WeightProblem::Missing { .. })),
        count(|p| matches!(p, WeightProblem::Unexpected { .. })),
        count(|p| matches!(p, WeightProblem::WrongShape { .. })),
        count(|p| matches!(p, WeightProblem::WrongDtype { .. })),
    );
    for p in problems {
        s.push_str("\n  ");
        s.push_str(&p.to_string());
    }
    s
}

/// Hands out parameters by name; see the module docs.
pub struct ParamBuilder<'a> {
    device: Device,
    dtype: DType,
    source: Option<&'a SafeTensors>,
    used: BTreeSet<String>,
    problems: Vec<WeightProblem>,
    requested: Vec<(String, Vec<usize>)>,
}

impl<'a> ParamBuilder<'a> {
    /// Fresh parameters (lazily initialised on first use, so counting them allocates nothing).
    pub fn fresh(device: &Device) -> Self {
        Self {
            device: device.clone(),
            dtype: DType::F32,
            source: None,
            used: BTreeSet::new(),
            problems: Vec::new(),
            requested: Vec::new(),
        }
    }

    /// Parameters read from `source` (converted to f32).
    pub fn from_safetensors(source: &'a SafeTensors, device: &Device) -> Self {
        Self {
            source: Some(source),
            ..Self::fresh(device)
        }
    }

    /// Float dtype of created parameters (default F32; F64 for high-precision checks).
    pub fn with_dtype(mut self, dtype: DType) -> Self {
        self.dtype = dtype;
        self
    }

    /// The device parameters are created on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The float dtype of created parameters.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Look up `name` in the source, record problems, and return its values if usable.
    /// `None` when building fresh parameters.
    fn lookup(&mut self, name: &str, shape: &[usize]) -> Option<Option<Vec<f64>>> {
        self.requested.push((name.to_string(), shape.to_vec()));
        let src = self.source?;
        self.used.insert(name.to_string());
        let Some(t) = src.tensors.get(name) else {
            self.problems.push(WeightProblem::Missing {
                name: name.into(),
                expected: shape.to_vec(),
            });
            return Some(None);
        };
        if t.shape != shape {
            self.problems.push(WeightProblem::WrongShape {
                name: name.into(),
                expected: shape.to_vec(),
                actual: t.shape.clone(),
            });
            return Some(None);
        }
        if !matches!(t.dtype, Dtype::F32 | Dtype::F16 | Dtype::BF16 | Dtype::F64) {
            self.problems.push(WeightProblem::WrongDtype {
                name: name.into(),
                dtype: format!("{:?}", t.dtype),
            });
            return Some(None);
        }
        // f32 files are widened exactly; f16/bf16 go through f32 (exact as well).
        let values = match t.dtype {
            Dtype::F64 => t.to_f64(),
            _ => t.to_f32().into_iter().map(f64::from).collect(),
        };
        // Each entry is read once: a mapped file's pages go back to the OS as the model fills.
        t.release();
        Some(Some(values))
    }

    fn make<const D: usize>(&self, values: Vec<f64>, shape: [usize; D]) -> Param<Tensor<D>> {
        // `from_data` with a bare device would cast to the device default (f32); pass the dtype.
        let data = TensorData::new(values, shape);
        Param::from_tensor(Tensor::from_data(data, (&self.device, self.dtype)))
    }

    fn fresh_param<const D: usize>(&self, shape: [usize; D], init: Init) -> Param<Tensor<D>> {
        let dtype = self.dtype;
        Param::uninitialized(
            ParamId::new(),
            move |device: &Device, require_grad: bool| {
                let t: Tensor<D> = match init {
                    Init::Normal(std) => {
                        Tensor::random(shape, Distribution::Normal(0.0, std), device)
                    }
                    Init::Const(v) => Tensor::full(shape, v, device),
                };
                t.cast(dtype).set_require_grad(require_grad)
            },
            self.device.clone(),
            true,
            Shape::from(shape.to_vec()),
        )
    }

    /// A parameter stored under `name` with the same layout in the file and the model.
    pub fn param<const D: usize>(
        &mut self,
        name: &str,
        shape: [usize; D],
        init: Init,
    ) -> Param<Tensor<D>> {
        match self.lookup(name, &shape) {
            None => self.fresh_param(shape, init),
            Some(Some(v)) => self.make(v, shape),
            Some(None) => self.make(vec![0.0; shape.iter().product()], shape),
        }
    }

    /// A PyTorch `Linear` weight stored as `[out, in]`, returned transposed as burn's
    /// row-layout `[in, out]` (so `y = x · W`).
    pub fn linear_weight(
        &mut self,
        name: &str,
        d_in: usize,
        d_out: usize,
        init: Init,
    ) -> Param<Tensor<2>> {
        match self.lookup(name, &[d_out, d_in]) {
            None => self.fresh_param([d_in, d_out], init),
            Some(Some(v)) => {
                let mut t = vec![0.0; v.len()];
                for o in 0..d_out {
                    for i in 0..d_in {
                        t[i * d_out + o] = v[o * d_in + i];
                    }
                }
                self.make(t, [d_in, d_out])
            }
            Some(None) => self.make(vec![0.0; d_in * d_out], [d_in, d_out]),
        }
    }

    /// A non-trainable buffer (e.g. `image_mean`): its values from the file, or `default`.
    pub fn buffer(&mut self, name: &str, shape: &[usize], default: &[f64]) -> Vec<f64> {
        match self.lookup(name, shape) {
            Some(Some(v)) => v,
            _ => default.to_vec(),
        }
    }

    /// Every (name, shape) asked for so far, in request order, with file (PyTorch) shapes:
    /// the state-dict layout the model expects, parameters and buffers alike.
    pub fn requested(&self) -> &[(String, Vec<usize>)] {
        &self.requested
    }

    /// Report every problem, including unused keys of the file.
    pub fn finish(self) -> Result<(), LoadError> {
        let Some(src) = self.source else {
            return Ok(());
        };
        let mut problems = self.problems;
        for (name, t) in &src.tensors {
            if !self.used.contains(name) {
                problems.push(WeightProblem::Unexpected {
                    name: name.clone(),
                    actual: t.shape.clone(),
                });
            }
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(LoadError::Mismatch {
                path: src.path.clone(),
                problems,
            })
        }
    }
}
