//! The checks `train`'s params pass before anything runs, so a bad recipe fails at planning
//! with the param's name, not at the first step. They run in a fixed order: with several
//! bad params, the first one below is the one reported.

use ott3r_nn::Pi3Config;
use pipeline::stage::ParamError;

use super::params::TrainParams;

/// The student's config when every param is acceptable, else the first bad param.
pub(super) fn check(p: &TrainParams) -> Result<Pi3Config, ParamError> {
    let model = model(p)?;
    counts(p)?;
    sampling(p)?;
    optimizer(p)?;
    loss_weights(p)?;
    if p.warmup_steps > p.steps {
        return Err(ParamError::at(
            "warmup_steps",
            format!("{} is more than `steps` ({})", p.warmup_steps, p.steps),
        ));
    }
    devices(p)?;
    Ok(model)
}

fn model(p: &TrainParams) -> Result<Pi3Config, ParamError> {
    Pi3Config::preset(&p.model)
        .filter(|_| p.model != "pi3")
        .ok_or_else(|| {
            ParamError::at(
                "model",
                format!(
                    "`{}`: expected `tiny`, `ott3r_small` or `ott3r_base`",
                    p.model
                ),
            )
        })
}

fn counts(p: &TrainParams) -> Result<(), ParamError> {
    for (k, v) in [
        ("steps", p.steps),
        ("batch_size", p.batch_size),
        ("accumulation", p.accumulation),
        ("views", p.views),
        ("checkpoint_every", p.checkpoint_every),
        ("val_every", p.val_every),
    ] {
        if v == 0 {
            return Err(ParamError::at(k, "must be at least 1"));
        }
    }
    Ok(())
}

/// What the steps and validations draw: the selection, the augmentation, the view counts.
fn sampling(p: &TrainParams) -> Result<(), ParamError> {
    if let Some(m) = p
        .select_by
        .iter()
        .find(|m| super::select::HIGHER_IS_BETTER.contains(&m.as_str()))
    {
        return Err(ParamError::at(
            "select_by",
            format!("`{m}` is higher-is-better; the selection minimises (use `abs_rel`, `rot_err_median`, `trans_err_median` or a loss term)"),
        ));
    }
    if p.select_split.as_deref() == Some(p.split.as_str()) {
        return Err(ParamError::at(
            "select_split",
            "must not be the training split (the selection would reward memorising)",
        ));
    }
    if !(0.0..=1.0).contains(&p.flip_augment) {
        return Err(ParamError::at(
            "flip_augment",
            "must be a probability in [0, 1]",
        ));
    }
    if p.select_samples == Some(0) {
        return Err(ParamError::at("select_samples", "must be at least 1"));
    }
    let pairs = "must be at least 2 (the camera loss compares view pairs)";
    if p.val_views.is_some_and(|v| v < 2) {
        return Err(ParamError::at("val_views", pairs));
    }
    if p.views < 2 {
        return Err(ParamError::at("views", pairs));
    }
    Ok(())
}

fn optimizer(p: &TrainParams) -> Result<(), ParamError> {
    if !(p.lr > 0.0 && p.lr.is_finite()) {
        return Err(ParamError::at("lr", "must be a positive number"));
    }
    if !(p.min_lr >= 0.0 && p.min_lr <= p.lr) {
        return Err(ParamError::at("min_lr", "must be in [0, lr]"));
    }
    if !(p.grad_clip > 0.0) {
        return Err(ParamError::at("grad_clip", "must be positive"));
    }
    Ok(())
}

fn loss_weights(p: &TrainParams) -> Result<(), ParamError> {
    for (k, w) in [
        ("normal_weight", p.normal_weight),
        ("camera_weight", p.camera_weight),
        ("conf_weight", p.conf_weight),
        ("translation_weight", p.translation_weight),
    ] {
        if !(w >= 0.0 && w.is_finite()) {
            return Err(ParamError::at(
                k,
                format!("must be a finite number >= 0, got {w}"),
            ));
        }
    }
    Ok(())
}

fn devices(p: &TrainParams) -> Result<(), ParamError> {
    if p.devices.is_empty() {
        return Err(ParamError::at(
            "devices",
            "needs at least one device (e.g. `[cpu]`)",
        ));
    }
    for (i, d) in p.devices.iter().enumerate() {
        crate::placement::check_device_name(d)
            .map_err(|m| ParamError::at_path(&["devices", &i.to_string()], m.to_string()))?;
    }
    Ok(())
}
