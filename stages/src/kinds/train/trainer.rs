//! The trainer a run starts from when it has no checkpoint to resume: the optimizer and loss
//! configuration the params give, fresh or encoder-initialised weights, and the devices it
//! runs on.

use ott3r_nn::loss::{CameraLossOptions, ConfidenceMode, LossWeights, TranslationNorm};
use ott3r_nn::train::{Placement, TrainConfig, Trainer};
use ott3r_nn::Pi3Config;
use pipeline::stage::{Context as _, StageContext, StageError, StageResult};

use super::params::{is_cpu_only, ConfMode, TrainParams, TransNorm};
use crate::rng::derive_seed;

/// The optimizer, schedule and loss the params describe.
pub(super) fn config(p: &TrainParams) -> TrainConfig {
    TrainConfig {
        lr: p.lr,
        min_lr: p.min_lr,
        warmup_steps: p.warmup_steps,
        total_steps: p.steps,
        weight_decay: p.weight_decay,
        betas: (0.9, 0.95),
        eps: 1e-8,
        grad_clip: p.grad_clip,
        accumulation: p.accumulation,
        loss: LossWeights {
            normal: p.normal_weight,
            camera: p.camera_weight,
            confidence: p.conf_weight,
            confidence_mode: match p.conf_mode {
                ConfMode::Hybrid => ConfidenceMode::Hybrid,
                ConfMode::L1 => ConfidenceMode::L1,
                ConfMode::Bce => ConfidenceMode::Bce,
            },
            camera_terms: CameraLossOptions {
                translation_weight: p.translation_weight,
                translation_norm: match p.translation_norm {
                    TransNorm::Points => TranslationNorm::Points,
                    TransNorm::Baseline => TranslationNorm::Baseline,
                },
            },
        },
    }
}

/// A trainer at step 0: fresh weights, or the encoder's from `encoder_init`.
pub(super) fn fresh(
    p: &TrainParams,
    model: &Pi3Config,
    ctx: &StageContext,
    cfg: &TrainConfig,
    seed: u64,
) -> StageResult<Trainer> {
    let init_seed = derive_seed(seed, "train-init", 0);
    let Some(f) = &p.encoder_init else {
        return Ok(Trainer::new(model, cfg.clone(), init_seed));
    };
    let path = ctx.resolve(f);
    let (t, init) =
        Trainer::with_encoder_init(model, cfg.clone(), init_seed, &path, &p.encoder_prefix)
            .map_err(|e| StageError::new(format!("encoder_init `{}`: {e}", path.display())))?;
    tracing::info!(
        "train `{}`: encoder initialised from `{}` ({} tensors; unused: {:?})",
        ctx.stage,
        path.display(),
        init.loaded,
        init.ignored
    );
    Ok(t)
}

/// Placement: not part of a checkpoint, so a run may resume on other devices.
pub(super) fn place(p: &TrainParams, ctx: &StageContext, trainer: Trainer) -> StageResult<Trainer> {
    if is_cpu_only(&p.devices) && p.precision.is_f32() {
        return Ok(trainer);
    }
    let devices = p
        .devices
        .iter()
        .map(|d| crate::placement::open(d, p.precision).context("devices"))
        .collect::<Result<Vec<_>, _>>()?;
    let trainer = trainer
        .place(&Placement {
            devices,
            dtype: p.precision.dtype(),
        })
        .map_err(|e| StageError::new(e.to_string()))?;
    tracing::info!(
        "train `{}`: {} replica(s) on {:?}, {:?}",
        ctx.stage,
        p.devices.len(),
        p.devices,
        p.precision
    );
    Ok(trainer)
}
