//! Checkpoints: a directory holding
//! - `weights.safetensors`: the student's weights, F32, reference names (as
//!   [`Trainer::save_weights`]; `load_pi3` reads it);
//! - `optimizer.safetensors`: AdamW's moments, F32, `exp_avg.<name>` and `exp_avg_sq.<name>` in
//!   the same layout as the weight `<name>`;
//! - `state.json`: `{"format", "step", "train_config", "model_config"}`.
//!
//! Crash safety: a checkpoint is written completely into `<dir>.tmp`, then the old `<dir>` is
//! renamed to `<dir>.old`, `<dir>.tmp` to `<dir>`, and `<dir>.old` is deleted. A crash at any
//! point leaves a complete checkpoint at `<dir>` or, between the two renames only, at
//! `<dir>.old`, which [`load`] falls back to when `<dir>` has no `state.json`.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::optimizer::AdamW;
use super::params::{safetensors_bytes, HostParams};
use super::{TrainConfig, TrainError, Trainer};
use crate::config::Pi3Config;
use crate::model::Pi3;
use crate::safetensors::{Dtype, SafeTensors};
use crate::weights::ParamBuilder;

const FORMAT: &str = "ott3r-train-checkpoint/1";
const WEIGHTS: &str = "weights.safetensors";
const OPTIMIZER: &str = "optimizer.safetensors";
const STATE: &str = "state.json";

#[derive(Serialize, Deserialize)]
struct State {
    format: String,
    step: usize,
    train_config: TrainConfig,
    /// Kept as JSON and compared as JSON: deserializing a `Pi3Config` runs
    /// `Pi3Config::validate`, which currently rejects the students' `encoder_proj`.
    model_config: serde_json::Value,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Write `bytes` to `path` and flush them to disk.
fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    let mut f = fs::File::create(path).map_err(io(path))?;
    f.write_all(bytes).map_err(io(path))?;
    f.sync_all().map_err(io(path))
}

/// `path` is replaced as a whole: written as `<path>.tmp`, then renamed.
pub(super) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    let tmp = sibling(path, "tmp");
    write_synced(&tmp, bytes)?;
    fs::rename(&tmp, path).map_err(io(path))
}

/// `<path>.<suffix>` next to `path`.
fn sibling(path: &Path, suffix: &str) -> PathBuf {
    let mut name = path
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(".");
    name.push(suffix);
    path.with_file_name(name)
}

/// The weights file: parameters in the reference layout and the buffers.
pub(super) fn weights_bytes(t: &Trainer) -> Result<Vec<u8>, TrainError> {
    let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = t
        .layout
        .slots
        .iter()
        .zip(&t.params)
        .map(|(s, v)| (s.name.clone(), s.file_shape.clone(), s.to_file(v)))
        .collect();
    for (name, shape) in &t.layout.buffers {
        let v = match name.as_str() {
            "image_mean" => t.model().image_mean,
            "image_std" => t.model().image_std,
            other => {
                return Err(TrainError::Config(format!(
                "the model has a state-dict buffer `{other}` the trainer does not know how to save"
            )))
            }
        };
        tensors.push((
            name.clone(),
            shape.clone(),
            v.iter().map(|&x| x as f32).collect(),
        ));
    }
    Ok(safetensors_bytes(&tensors, Path::new(WEIGHTS))?)
}

fn optimizer_bytes(t: &Trainer) -> Result<Vec<u8>, TrainError> {
    let mut tensors = Vec::with_capacity(2 * t.layout.slots.len());
    for (i, s) in t.layout.slots.iter().enumerate() {
        tensors.push((
            format!("exp_avg.{}", s.name),
            s.file_shape.clone(),
            s.to_file(&t.opt.m[i]),
        ));
        tensors.push((
            format!("exp_avg_sq.{}", s.name),
            s.file_shape.clone(),
            s.to_file(&t.opt.v[i]),
        ));
    }
    Ok(safetensors_bytes(&tensors, Path::new(OPTIMIZER))?)
}

pub(super) fn save(t: &Trainer, dir: &Path) -> Result<(), TrainError> {
    let tmp = sibling(dir, "tmp");
    let old = sibling(dir, "old");
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    write_synced(&tmp.join(WEIGHTS), &weights_bytes(t)?)?;
    write_synced(&tmp.join(OPTIMIZER), &optimizer_bytes(t)?)?;
    let state = State {
        format: FORMAT.into(),
        step: t.steps_done(),
        train_config: t.cfg.clone(),
        model_config: serde_json::to_value(&t.model_config).expect("config serialises"),
    };
    let json = serde_json::to_vec_pretty(&state).expect("state serialises");
    write_synced(&tmp.join(STATE), &json)?;
    if dir.exists() {
        if old.exists() {
            fs::remove_dir_all(&old).map_err(io(&old))?;
        }
        fs::rename(dir, &old).map_err(io(dir))?;
    }
    fs::rename(&tmp, dir).map_err(io(dir))?;
    if old.exists() {
        fs::remove_dir_all(&old).map_err(io(&old))?;
    }
    Ok(())
}

pub(super) fn load(model: &Pi3Config, cfg: TrainConfig, dir: &Path) -> Result<Trainer, TrainError> {
    let old = sibling(dir, "old");
    let dir = if dir.join(STATE).is_file() {
        dir.to_path_buf()
    } else if old.join(STATE).is_file() {
        // A save was interrupted between its two renames: `old` is the last complete one.
        old
    } else {
        return Err(TrainError::Checkpoint {
            path: dir.to_path_buf(),
            reason: format!("no {STATE} (not a checkpoint directory)"),
        });
    };
    let bad = |reason: String| TrainError::Checkpoint {
        path: dir.clone(),
        reason,
    };
    let state_path = dir.join(STATE);
    let state: State = serde_json::from_slice(&fs::read(&state_path).map_err(io(&state_path))?)
        .map_err(|e| bad(format!("{STATE} is invalid: {e}")))?;
    if state.format != FORMAT {
        return Err(bad(format!(
            "format `{}`, expected `{FORMAT}`",
            state.format
        )));
    }
    if state.model_config != serde_json::to_value(model).expect("config serialises") {
        return Err(bad(
            "it was written for a different model configuration".into()
        ));
    }

    let device = burn::tensor::Device::flex().autodiff();
    let file = SafeTensors::read(dir.join(WEIGHTS))?;
    let mut b = ParamBuilder::from_safetensors(&file, &device);
    let net = Pi3::build(model, &mut b);
    b.finish()?;
    let params = HostParams::read(&net).values;
    let mut t = Trainer::assemble(model, cfg, device, net, params, None);

    let file = SafeTensors::read(dir.join(OPTIMIZER))?;
    let mut opt = AdamW {
        m: Vec::new(),
        v: Vec::new(),
        steps: state.step,
    };
    for s in &t.layout.slots {
        for (prefix, out) in [("exp_avg", &mut opt.m), ("exp_avg_sq", &mut opt.v)] {
            let key = format!("{prefix}.{}", s.name);
            let raw = file.get(&key)?;
            if raw.dtype != Dtype::F32 || raw.shape != s.file_shape {
                return Err(bad(format!(
                    "{OPTIMIZER}: `{key}` is {:?} {:?}, expected F32 {:?}",
                    raw.dtype, raw.shape, s.file_shape
                )));
            }
            out.push(s.from_file(&raw.to_f32()));
        }
    }
    if file.tensors.len() != 2 * t.layout.slots.len() {
        return Err(bad(format!(
            "{OPTIMIZER} holds {} tensors, the model needs {}",
            file.tensors.len(),
            2 * t.layout.slots.len()
        )));
    }
    t.opt = opt;
    Ok(t)
}
