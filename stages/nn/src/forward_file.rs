//! File-to-file forward pass (backs the CLI's `ott3r model forward`).

use std::path::Path;

use burn::tensor::{DType, Device, Tensor, TensorData};

use crate::config::{ConfigError, Pi3Config};
use crate::safetensors::{write_safetensors, SafeTensors, SafetensorsError, WriteData};
use crate::weights::LoadError;

/// Why [`forward_file`] failed.
#[derive(Debug, thiserror::Error)]
pub enum ForwardFileError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Load(#[from] LoadError),
    #[error(transparent)]
    File(#[from] SafetensorsError),
    #[error("input {path}: tensor `imgs` must be [B, N, 3, H, W] with H and W multiples of the patch size, got shape {shape:?}")]
    BadInput { path: String, shape: Vec<usize> },
}

/// Convert host tensor data to a safetensors entry (f32 / f64 / i64 kept).
fn to_write(name: &str, data: &TensorData) -> (String, Vec<usize>, WriteData) {
    let shape = data.shape().to_vec();
    let w = match data.dtype() {
        DType::F64 => WriteData::F64(data.try_to_vec_as::<f64>().expect("f64")),
        DType::I64 | DType::I32 | DType::U32 | DType::U64 => {
            WriteData::I64(data.try_to_vec_as::<i64>().expect("i64"))
        }
        _ => WriteData::F32(data.try_to_vec_as::<f32>().expect("f32")),
    };
    (name.to_string(), shape, w)
}

/// Run one forward pass: config JSON (plain or golden `config.json`, see
/// [`Pi3Config::from_file`]), weights safetensors, input safetensors with tensor `imgs`
/// `[B, N, 3, H, W]`; writes `points`, `local_points`, `conf`, `camera_poses` and every
/// `debug.*` intermediate by name to `output`. Runs on the CPU backend (`flex`).
pub fn forward_file(
    config_json: impl AsRef<Path>,
    weights: impl AsRef<Path>,
    input: impl AsRef<Path>,
    output: impl AsRef<Path>,
) -> Result<(), ForwardFileError> {
    forward_file_on(config_json, weights, input, output, &Device::flex())
}

/// [`forward_file`] on `device` (e.g. from [`device_from_name`](crate::device::device_from_name)):
/// the model is loaded and run there, the outputs are written from host memory.
pub fn forward_file_on(
    config_json: impl AsRef<Path>,
    weights: impl AsRef<Path>,
    input: impl AsRef<Path>,
    output: impl AsRef<Path>,
    device: &Device,
) -> Result<(), ForwardFileError> {
    let config = Pi3Config::from_file(config_json)?;
    let model = crate::load_pi3(&config, weights, device)?;
    let inp = SafeTensors::read(input.as_ref())?;
    let imgs = inp.get("imgs")?;
    let shape: [usize; 5] = imgs
        .shape
        .clone()
        .try_into()
        .ok()
        .filter(|s: &[usize; 5]| {
            let p = config.patch_size;
            s[2] == 3
                && s.iter().all(|&d| d > 0)
                && s[3].is_multiple_of(p)
                && s[4].is_multiple_of(p)
        })
        .ok_or_else(|| ForwardFileError::BadInput {
            path: input.as_ref().display().to_string(),
            shape: imgs.shape.clone(),
        })?;
    let x = Tensor::<5>::from_data(TensorData::new(imgs.to_f32(), shape), device);
    let (out, debug) = model.forward_debug(x);
    let mut entries = vec![
        to_write("points", &out.points.to_data()),
        to_write("local_points", &out.local_points.to_data()),
        to_write("conf", &out.conf.to_data()),
        to_write("camera_poses", &out.camera_poses.to_data()),
    ];
    for (name, data) in &debug {
        entries.push(to_write(name, data));
    }
    write_safetensors(output, &entries)?;
    Ok(())
}
