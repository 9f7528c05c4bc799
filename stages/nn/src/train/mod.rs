//! Training loop for the OTT3R students: forward, [`ott3r_loss`], backward per micro-batch,
//! gradient averaging, global-norm clipping, AdamW, a warmup + cosine schedule, and
//! checkpoints that resume bit-exactly.
//!
//! The model lives on the autodiff CPU device (`Device::flex().autodiff()`); the optimizer
//! works on host `f32` copies of the parameters (see [`optimizer`]), which are written back
//! into the model after each update. Parameters are addressed in burn's module-visit order and
//! named with the reference's state-dict keys (see [`params`]), so weights and optimizer state
//! are saved as safetensors under those names and `load_pi3` reads the weights back.
//!
//! One optimizer step over micro-batches `x_1 … x_K` (each a mean loss over its own batch):
//!
//! ```text
//! g      = (1/K) Σ_k ∇ L(x_k)                      (gradient accumulation, averaged)
//! ‖g‖    = √(Σ g²)  over all parameters            (reported as StepStats::grad_norm)
//! g      ← g · min(1, clip / (‖g‖ + 1e-6))
//! θ      ← AdamW(θ, g, lr_at(step))
//! ```
//!
//! A batch with a non-finite value, a non-finite loss or a non-finite gradient is an error
//! naming the step; the trainer is then unchanged (the update is the last thing a step does).

mod batch;
pub mod checkpoint;
mod encoder_init;
pub mod optimizer;
pub mod params;
mod schedule;

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use burn::module::Module;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use batch::Batch;
/// burn's dtype, for [`Placement::dtype`] (callers need not depend on burn).
pub use burn::tensor::DType;
pub use encoder_init::EncoderInit;
pub use schedule::lr_at;

use crate::config::Pi3Config;
use crate::cpu::phase::{self, Phase};
use crate::host::{HostError, HostOutput};
use crate::loss::{ott3r_loss, LossWeights, StudentPrediction};
use crate::model::Pi3;
use crate::safetensors::SafetensorsError;
use crate::weights::{LoadError, ParamBuilder};
use optimizer::{AdamW, AdamWStep};
use params::{HostParams, ParamLayout};

/// Optimisation hyperparameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Peak learning rate (end of warmup), e.g. 1e-4.
    pub lr: f64,
    /// Floor of the cosine decay, e.g. 1e-5.
    pub min_lr: f64,
    /// Optimizer steps of linear warmup (see [`lr_at`]).
    pub warmup_steps: usize,
    /// Step at which the cosine reaches `min_lr`.
    pub total_steps: usize,
    /// AdamW decoupled weight decay, e.g. 0.01.
    pub weight_decay: f64,
    /// Adam (β1, β2), e.g. (0.9, 0.95).
    pub betas: (f64, f64),
    /// Adam ε, e.g. 1e-8.
    pub eps: f64,
    /// Maximum global L2 norm of the (accumulated) gradient, e.g. 1.0.
    pub grad_clip: f64,
    /// Micro-batches per optimizer step (documentation for callers: [`Trainer::step`] averages
    /// over however many micro-batches it is given).
    pub accumulation: usize,
    /// Loss term weights.
    pub loss: LossWeights,
}

impl Default for TrainConfig {
    /// lr 1e-4 → 1e-5, 1000 warmup of 100 000 steps, AdamW (0.9, 0.95), wd 0.01, ε 1e-8,
    /// clip 1.0, no accumulation, OTT3R base loss weights.
    fn default() -> Self {
        Self {
            lr: 1e-4,
            min_lr: 1e-5,
            warmup_steps: 1000,
            total_steps: 100_000,
            weight_decay: 0.01,
            betas: (0.9, 0.95),
            eps: 1e-8,
            grad_clip: 1.0,
            accumulation: 1,
            loss: LossWeights::ott3r_base(),
        }
    }
}

/// What one optimizer step did.
#[derive(Debug, Clone, PartialEq)]
pub struct StepStats {
    /// Index of this step (0-based: the number of steps done before it).
    pub step: usize,
    /// Learning rate used, [`lr_at`]`(cfg, step)`.
    pub lr: f64,
    /// Global L2 norm of the averaged gradient, before clipping.
    pub grad_norm: f64,
    /// [`crate::loss::LossTerms::scalars`], averaged over the micro-batches.
    pub terms: Vec<(&'static str, f64)>,
    /// L2 norm of the averaged gradient (before clipping) per parameter group
    /// ([`PARAM_GROUPS`]), in that order.
    pub group_norms: Vec<(&'static str, f64)>,
}

/// Parameter groups for gradient diagnostics: the encoder (with its projection), the shared
/// frame/global decoder, and each head's decoder and output layer.
pub const PARAM_GROUPS: [&str; 5] = ["encoder", "decoder", "point", "conf", "camera"];

/// The [`PARAM_GROUPS`] entry of a state-dict name.
pub fn param_group(name: &str) -> &'static str {
    if name.starts_with("encoder") {
        "encoder"
    } else if name.starts_with("point_") {
        "point"
    } else if name.starts_with("conf_") {
        "conf"
    } else if name.starts_with("camera_") {
        "camera"
    } else {
        "decoder"
    }
}

/// The loss terms whose separate gradients [`Trainer::term_gradient_norms`] measures, each
/// with its weight in the total.
pub const PROBED_TERMS: [&str; 4] = ["point", "normal", "camera", "conf"];

impl StepStats {
    /// The averaged total loss.
    pub fn total(&self) -> f64 {
        self.terms
            .iter()
            .find(|(n, _)| *n == "total")
            .map_or(f64::NAN, |t| t.1)
    }
}

/// Why training could not proceed.
#[derive(Debug, Error)]
pub enum TrainError {
    #[error("step {step}: no micro-batches given")]
    NoMicroBatches { step: usize },
    #[error("step {step}, micro-batch {micro}: invalid batch: {reason}")]
    Batch {
        step: usize,
        micro: usize,
        reason: String,
    },
    #[error("step {step}, micro-batch {micro}: loss term `{term}` is {value}; no update was made")]
    NonFiniteLoss {
        step: usize,
        micro: usize,
        term: &'static str,
        value: f64,
    },
    #[error("step {step}: the gradient of `{param}` is not finite (global norm {norm}); no update was made")]
    NonFiniteGradient {
        step: usize,
        param: String,
        norm: f64,
    },
    #[error("invalid Pi3 configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Load(#[from] LoadError),
    #[error(transparent)]
    Safetensors(#[from] SafetensorsError),
    #[error("{}: {source}", .path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("checkpoint {}: {reason}", .path.display())]
    Checkpoint { path: PathBuf, reason: String },
}

impl From<HostError> for TrainError {
    fn from(e: HostError) -> Self {
        TrainError::Batch {
            step: 0,
            micro: 0,
            reason: e.to_string(),
        }
    }
}

/// Serialises seeding the CPU backend's (process-global) RNG with drawing the initial weights,
/// so that two trainers created concurrently in this process still get seed-determined weights.
static INIT_LOCK: Mutex<()> = Mutex::new(());

/// Holds the lock [`Trainer::new`] takes around its seeded initialisation. burn's CPU RNG is
/// process-global, so code that draws random tensors (`Tensor::random`, `Pi3::new`'s
/// initialisers) while a trainer initialises changes that trainer's weights; hold this guard
/// around such draws when seeded weights must be reproducible in the same process (tests).
pub fn cpu_rng_lock() -> std::sync::MutexGuard<'static, ()> {
    INIT_LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// A student model under training with its optimizer state.
pub struct Trainer {
    model_config: Pi3Config,
    cfg: TrainConfig,
    /// One model per device (data parallel); replica 0 serves evaluation and the buffers.
    /// Every replica holds the host parameters, rounded to `dtype`.
    replicas: Vec<Replica>,
    /// Float dtype of the replicas' parameters and activations (the loss is computed in f32).
    dtype: DType,
    layout: ParamLayout,
    /// Host copy of the parameters (visit order, model layout), always equal to the model's.
    params: Vec<Vec<f32>>,
    opt: AdamW,
}

impl Trainer {
    /// Fresh weights (the modules' initialisers), determined by `seed`.
    ///
    /// The CPU backend's RNG is process-global: the weights depend only on `seed` as long as no
    /// other code in the process draws random tensors on it concurrently (trainers themselves are
    /// serialised).
    ///
    /// # Panics
    /// If `model` is inconsistent (the module constructors panic naming the mismatch).
    /// [`Pi3Config::validate`] is not called: it currently rejects the students' `encoder_proj`
    /// (encoder width ≠ decoder width), which the model supports.
    pub fn new(model: &Pi3Config, cfg: TrainConfig, seed: u64) -> Self {
        let device = Device::flex().autodiff();
        let (net, params) = {
            let _guard = INIT_LOCK.lock().unwrap_or_else(|e| e.into_inner());
            device.seed(seed);
            let net = Pi3::new(model, &device);
            // Initialise every lazy parameter now, in visit order, while the seed holds.
            let params = HostParams::read(&net).values;
            (net, params)
        };
        Self::assemble(model, cfg, device, net, params, None)
    }

    /// Start from the weights of a safetensors state dict (reference names; every tensor of the
    /// model must be present, see [`crate::load_pi3`]), with fresh optimizer state.
    pub fn from_weights(
        model: &Pi3Config,
        weights: &Path,
        cfg: TrainConfig,
    ) -> Result<Self, TrainError> {
        let file = crate::safetensors::SafeTensors::read(weights)?;
        Self::from_state_dict(model, &file, cfg)
    }

    /// [`Trainer::from_weights`] on tensors already read.
    pub fn from_state_dict(
        model: &Pi3Config,
        file: &crate::safetensors::SafeTensors,
        cfg: TrainConfig,
    ) -> Result<Self, TrainError> {
        let device = Device::flex().autodiff();
        let mut b = ParamBuilder::from_safetensors(file, &device);
        let net = Pi3::build(model, &mut b);
        b.finish()?;
        let params = HostParams::read(&net).values;
        Ok(Self::assemble(model, cfg, device, net, params, None))
    }

    fn assemble(
        model_config: &Pi3Config,
        cfg: TrainConfig,
        device: Device,
        model: Pi3,
        params: Vec<Vec<f32>>,
        opt: Option<AdamW>,
    ) -> Self {
        let layout = ParamLayout::discover(model_config);
        assert_eq!(
            layout.slots.len(),
            params.len(),
            "parameter layout and model disagree"
        );
        let opt = opt.unwrap_or_else(|| AdamW::new(params.iter().map(Vec::len)));
        let replicas = vec![Replica { device, model }];
        Self {
            model_config: model_config.clone(),
            cfg,
            replicas,
            dtype: DType::F32,
            layout,
            params,
            opt,
        }
    }

    /// Move training onto `placement`: one replica per device, parameters and activations in
    /// its dtype. The host keeps the f32 master weights and the optimizer state, so a
    /// placement changes where and in which precision gradients are computed, not what is
    /// optimised; checkpoints and weights files stay f32 and do not record the placement.
    ///
    /// Errors when the list is empty, the dtype is not a float type, or a device cannot
    /// compute in it (burn's `supports_dtype`: bf16 on many Vulkan drivers is storage only).
    pub fn place(mut self, placement: &Placement) -> Result<Self, TrainError> {
        let dtype = placement.dtype;
        if placement.devices.is_empty() {
            return Err(TrainError::Config("no training device given".into()));
        }
        if !matches!(dtype, DType::F32 | DType::BF16 | DType::F16 | DType::F64) {
            return Err(TrainError::Config(format!(
                "training precision {dtype:?} is not a float type"
            )));
        }
        for d in &placement.devices {
            if !d.supports_dtype(dtype) {
                return Err(TrainError::Config(format!(
                    "device {d:?} cannot compute in {dtype:?}; train in f32 there"
                )));
            }
        }
        let file = crate::safetensors::SafeTensors::parse(
            checkpoint::weights_bytes(&self)?,
            "<trainer weights>".into(),
        )?;
        let mut replicas = Vec::with_capacity(placement.devices.len());
        for d in &placement.devices {
            let device = d.clone().inner().autodiff();
            let mut b = ParamBuilder::from_safetensors(&file, &device).with_dtype(dtype);
            let model = Pi3::build(&self.model_config, &mut b);
            b.finish()?;
            replicas.push(Replica { device, model });
        }
        self.replicas = replicas;
        self.dtype = dtype;
        Ok(self)
    }

    /// The devices (autodiff) and dtype training runs on.
    pub fn placement(&self) -> Placement {
        Placement {
            devices: self.replicas.iter().map(|r| r.device.clone()).collect(),
            dtype: self.dtype,
        }
    }

    /// Optimizer steps done so far.
    pub fn steps_done(&self) -> usize {
        self.opt.steps
    }

    /// The training configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// The model (replica 0, on its autodiff device).
    pub fn model(&self) -> &Pi3 {
        &self.replicas[0].model
    }

    /// `(state-dict name, values in the state-dict layout)` of every trainable parameter.
    pub fn named_params(&self) -> Vec<(String, Vec<f32>)> {
        self.layout
            .slots
            .iter()
            .zip(&self.params)
            .map(|(s, v)| (s.name.clone(), s.to_file(v)))
            .collect()
    }

    fn check(&self, micro: &[Batch]) -> Result<(), TrainError> {
        let step = self.steps_done();
        for (k, b) in micro.iter().enumerate() {
            if let Some(reason) = b.problem(self.model_config.patch_size) {
                return Err(TrainError::Batch {
                    step,
                    micro: k,
                    reason,
                });
            }
        }
        Ok(())
    }

    /// One optimizer step over `micro` (see the module docs); `step` counts up by one.
    pub fn step(&mut self, micro: &[Batch]) -> Result<StepStats, TrainError> {
        let step = self.steps_done();
        if micro.is_empty() {
            return Err(TrainError::NoMicroBatches { step });
        }
        self.check(micro)?;
        let k = micro.len();
        // Micro-batch i runs on replica i mod R; each replica sums its own gradients in order,
        // then the host adds the replicas' sums in replica order. With one replica this is the
        // plain in-order accumulation.
        let r = self.replicas.len();
        let (cfg, dtype) = (&self.cfg, self.dtype);
        let run =
            |j: usize,
             rep: &Replica|
             -> Result<Option<(Vec<Vec<f32>>, Vec<(&'static str, f64)>)>, TrainError> {
                let mut acc: Option<(Vec<Vec<f32>>, Vec<(&'static str, f64)>)> = None;
                for (i, b) in micro.iter().enumerate().skip(j).step_by(r) {
                    let (g, scalars) = rep.grads(b, cfg, dtype, step, i)?;
                    add_into(&mut acc, g, scalars);
                }
                Ok(acc)
            };
        let per_replica: Vec<_> = if r == 1 {
            vec![run(0, &self.replicas[0])]
        } else {
            std::thread::scope(|s| {
                let handles: Vec<_> = self
                    .replicas
                    .iter()
                    .enumerate()
                    .map(|(j, rep)| s.spawn(move || run(j, rep)))
                    .collect();
                handles
                    .into_iter()
                    .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
                    .collect()
            })
        };
        let mut total = None;
        for res in per_replica {
            if let Some((g, sc)) = res? {
                add_into(&mut total, g, sc);
            }
        }
        let (mut grads, mut sums) = total.expect("at least one micro-batch");
        if k > 1 {
            let kf = k as f64;
            grads
                .iter_mut()
                .flat_map(|g| g.iter_mut())
                .for_each(|g| *g = (f64::from(*g) / kf) as f32);
            sums.iter_mut().for_each(|s| s.1 /= kf);
        }
        let t = phase::start();
        let grad_norm = optimizer::global_norm(&grads);
        if !grad_norm.is_finite() {
            let bad = grads.iter().position(|g| g.iter().any(|x| !x.is_finite()));
            let param = bad.map_or_else(
                || "<sum of squares overflowed>".to_string(),
                |i| self.layout.slots[i].name.clone(),
            );
            return Err(TrainError::NonFiniteGradient {
                step,
                param,
                norm: grad_norm,
            });
        }
        let group_norms = self.group_norms(&grads);
        optimizer::clip(&mut grads, grad_norm, self.cfg.grad_clip);
        let lr = lr_at(&self.cfg, step);
        let hyper = AdamWStep {
            lr,
            beta1: self.cfg.betas.0,
            beta2: self.cfg.betas.1,
            eps: self.cfg.eps,
            weight_decay: self.cfg.weight_decay,
        };
        self.opt.update(&mut self.params, &grads, hyper);
        let t = phase::lap(Phase::StepOptimizer, t);
        for rep in &mut self.replicas {
            rep.model = params::write_params(rep.model.clone(), &self.params);
        }
        phase::lap(Phase::StepWriteBack, t);
        Ok(StepStats {
            step,
            lr,
            grad_norm,
            terms: sums,
            group_norms,
        })
    }

    /// L2 norm of `grads` (visit order) per [`PARAM_GROUPS`] entry.
    pub fn group_norms(&self, grads: &[Vec<f32>]) -> Vec<(&'static str, f64)> {
        let mut sq = [0.0f64; PARAM_GROUPS.len()];
        for (slot, g) in self.layout.slots.iter().zip(grads) {
            let k = PARAM_GROUPS
                .iter()
                .position(|&x| x == param_group(&slot.name))
                .expect("a group");
            sq[k] += g.iter().map(|&x| f64::from(x) * f64::from(x)).sum::<f64>();
        }
        PARAM_GROUPS
            .iter()
            .zip(sq)
            .map(|(&n, s)| (n, s.sqrt()))
            .collect()
    }

    /// The gradient of each weighted loss term on its own ([`PROBED_TERMS`]: the point loss,
    /// `w.normal · normal`, `w.camera · camera`, `w.confidence · conf`), as its L2 norm per
    /// parameter group: `(term, group, norm)`. Answers "which term drives the shared trunk":
    /// e.g. the camera term's norm on `decoder` against the point term's. One forward and
    /// backward pass per term on replica 0; no update, nothing changes.
    pub fn term_gradient_norms(
        &self,
        batch: &Batch,
    ) -> Result<Vec<(&'static str, &'static str, f64)>, TrainError> {
        self.check(std::slice::from_ref(batch))?;
        let rep = &self.replicas[0];
        let w = &self.cfg.loss;
        let mut out = Vec::new();
        for term in PROBED_TERMS {
            let o = rep
                .model
                .forward(to_dtype(batch.imgs_tensor(&rep.device), self.dtype));
            let t = ott3r_loss(&prediction_f32(o), &batch.target(&rep.device), w);
            let loss = match term {
                "point" => t.local_pts_loss,
                "normal" => t.normal_loss.mul_scalar(w.normal),
                "camera" => t.camera_loss.mul_scalar(w.camera),
                _ => t.conf_loss.mul_scalar(w.confidence),
            };
            let g = HostParams::grads(&rep.model, &loss.backward());
            out.extend(
                self.group_norms(&g)
                    .into_iter()
                    .map(|(grp, n)| (term, grp, n)),
            );
        }
        Ok(out)
    }

    /// The loss terms of the current model on `batch`, without gradients or an update.
    pub fn eval_loss(&self, batch: &Batch) -> Result<Vec<(&'static str, f64)>, TrainError> {
        self.evaluate(batch).map(|(scalars, _)| scalars)
    }

    /// [`Trainer::eval_loss`] and the outputs it scored (f32, host memory), from one forward
    /// pass: what validation needs for both the loss and the held-out metrics.
    pub fn evaluate(&self, batch: &Batch) -> Result<(LossScalars, HostOutput), TrainError> {
        self.check(std::slice::from_ref(batch))?;
        let rep = &self.replicas[0];
        let device = rep.device.clone().inner();
        let out = rep
            .model
            .valid()
            .forward(to_dtype(batch.imgs_tensor(&device), self.dtype));
        let pred = prediction_f32(out);
        let scalars = ott3r_loss(&pred, &batch.target(&device), &self.cfg.loss).scalars();
        if let Some(&(term, value)) = scalars.iter().find(|(_, v)| !v.is_finite()) {
            return Err(TrainError::NonFiniteLoss {
                step: self.steps_done(),
                micro: 0,
                term,
                value,
            });
        }
        let v = |t: burn::tensor::Tensor<5>| {
            t.into_data().try_to_vec_as::<f32>().expect("float outputs")
        };
        let host = HostOutput {
            batch: batch.b,
            views: batch.n,
            height: batch.h,
            width: batch.w,
            local_points: v(pred.local_points),
            conf: v(pred.conf),
            camera_poses: pred
                .camera_poses
                .into_data()
                .try_to_vec_as::<f32>()
                .expect("float outputs"),
        };
        Ok((scalars, host))
    }

    /// The current model's outputs on `batch.imgs` (teacher fields unused but checked).
    pub fn predict(&self, batch: &Batch) -> Result<HostOutput, TrainError> {
        self.check(std::slice::from_ref(batch))?;
        Ok(self.replicas[0].model.valid().forward_host(
            batch.imgs.clone(),
            batch.b,
            batch.n,
            batch.h,
            batch.w,
        )?)
    }

    /// Write the student's weights as F32 safetensors with the reference's names (parameters and
    /// the `image_mean` / `image_std` buffers), loadable by [`crate::load_pi3`]. Written to a
    /// temporary name and renamed, so `path` is either the old or the new file.
    pub fn save_weights(&self, path: &Path) -> Result<(), TrainError> {
        checkpoint::write_atomic(path, &checkpoint::weights_bytes(self)?)
    }

    /// Save weights, optimizer state and step into the directory `dir`; see [`checkpoint`] for
    /// the layout and the crash safety.
    pub fn save_checkpoint(&self, dir: &Path) -> Result<(), TrainError> {
        checkpoint::save(self, dir)
    }

    /// Resume from [`Trainer::save_checkpoint`]'s directory. `model` must be the configuration
    /// the checkpoint was written with; `cfg` is used as given (pass the saved one for an exact
    /// resume; it is recorded in the checkpoint's `state.json`).
    pub fn load_checkpoint(
        model: &Pi3Config,
        cfg: TrainConfig,
        dir: &Path,
    ) -> Result<Self, TrainError> {
        checkpoint::load(model, cfg, dir)
    }
}

/// `(name, value)` of every loss term ([`crate::loss::LossTerms::scalars`]).
pub type LossScalars = Vec<(&'static str, f64)>;

/// Devices and precision for [`Trainer::place`].
#[derive(Debug, Clone)]
pub struct Placement {
    /// One model replica per device; micro-batches are spread over them round-robin.
    pub devices: Vec<Device>,
    /// Float dtype of parameters and activations on the devices (F32, BF16, F16).
    pub dtype: DType,
}

impl Placement {
    /// One CPU device (`flex`), f32: what a new trainer uses.
    pub fn cpu() -> Self {
        Self {
            devices: vec![Device::flex()],
            dtype: DType::F32,
        }
    }
}

/// One model copy on one device.
struct Replica {
    /// The autodiff device.
    device: Device,
    model: Pi3,
}

impl Replica {
    /// Loss terms and host gradients of one micro-batch (`step`, `micro` name errors).
    fn grads(
        &self,
        b: &Batch,
        cfg: &TrainConfig,
        dtype: DType,
        step: usize,
        micro: usize,
    ) -> Result<(Vec<Vec<f32>>, Vec<(&'static str, f64)>), TrainError> {
        let t = phase::start();
        let out = self
            .model
            .forward(to_dtype(b.imgs_tensor(&self.device), dtype));
        let terms = ott3r_loss(&prediction_f32(out), &b.target(&self.device), &cfg.loss);
        let scalars = terms.scalars();
        let t = phase::lap(Phase::StepForward, t);
        if let Some(&(term, value)) = scalars.iter().find(|(_, v)| !v.is_finite()) {
            return Err(TrainError::NonFiniteLoss {
                step,
                micro,
                term,
                value,
            });
        }
        let grads = terms.total.backward();
        let t = phase::lap(Phase::StepBackward, t);
        let host = HostParams::grads(&self.model, &grads);
        phase::lap(Phase::StepReadBack, t);
        Ok((host, scalars))
    }
}

/// `acc += (g, scalars)`, or `acc = (g, scalars)` when empty.
fn add_into(
    acc: &mut Option<(Vec<Vec<f32>>, Vec<(&'static str, f64)>)>,
    g: Vec<Vec<f32>>,
    scalars: Vec<(&'static str, f64)>,
) {
    match acc {
        None => *acc = Some((g, scalars)),
        Some((a, s)) => {
            for (a, g) in a.iter_mut().zip(&g) {
                a.iter_mut().zip(g).for_each(|(a, g)| *a += *g);
            }
            s.iter_mut().zip(&scalars).for_each(|(a, s)| a.1 += s.1);
        }
    }
}

/// The batch's f32 images in the replicas' dtype.
fn to_dtype(x: burn::tensor::Tensor<5>, dtype: DType) -> burn::tensor::Tensor<5> {
    if dtype == DType::F32 {
        x
    } else {
        x.cast(dtype)
    }
}

/// The outputs the losses read, in f32 (reductions over a view in bf16 lose too much).
fn prediction_f32(out: crate::model::Pi3Output) -> StudentPrediction {
    let f = DType::F32;
    StudentPrediction {
        local_points: out.local_points.cast(f),
        conf: out.conf.cast(f),
        camera_poses: out.camera_poses.cast(f),
    }
}
