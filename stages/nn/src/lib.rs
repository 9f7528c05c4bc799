//! Pi3 (github.com/yyfz/Pi3) feed-forward multi-view 3D reconstruction, ported to burn 0.22.
//!
//! `imgs [B, N, 3, H, W]` in [0, 1] → per-view camera-frame point maps, confidence logits,
//! camera-to-world poses and world-frame point maps. See `tests/golden/pi3_tiny/README.md` for
//! the architecture; every module's docs state its formula and shapes.
//!
//! burn 0.22 tensors carry their backend in their [`Device`](burn::tensor::Device) (no backend
//! type parameter), so every module here works on any enabled backend, including autodiff
//! (`device.autodiff()`), without generics. The crate enables only the `flex` CPU backend.

pub mod alloc;
pub mod block;
pub mod config;
pub mod cpu;
pub mod decoder;
pub mod device;
pub mod encoder;
pub mod flops;
pub mod heads;
pub mod host;
pub mod layers;
pub mod loss;
pub mod memory;
pub mod model;
pub mod pos_embed;
pub mod probe;
pub mod rope;
pub mod rotation;
pub mod safetensors;
#[cfg(feature = "autodiff")]
pub mod train;
pub mod weights;

mod forward_file;

use std::path::{Path, PathBuf};

use burn::tensor::{DType, Device};

pub use config::{Pi3Config, Pi3ConfigError};
pub use forward_file::{forward_file, ForwardFileError};
pub use host::{HostError, HostOutput};
pub use model::{Pi3, Pi3Output};
pub use weights::{LoadError, ParamBuilder, WeightProblem};

/// Build Pi3 for `config` with the weights of a safetensors state dict (the reference's key
/// names; F32, F16 or BF16, converted to f32). Every missing, unexpected, mis-shaped or
/// wrongly typed tensor is reported in one [`LoadError::Mismatch`].
pub fn load_pi3(
    config: &Pi3Config,
    weights: impl AsRef<Path>,
    device: &Device,
) -> Result<Pi3, LoadError> {
    load_pi3_with_dtype(config, weights, device, DType::F32)
}

/// [`load_pi3`] on the CPU backend (`flex`), for callers that do not use burn themselves.
pub fn load_pi3_cpu(config: &Pi3Config, weights: impl AsRef<Path>) -> Result<Pi3, LoadError> {
    load_pi3(config, weights, &Device::flex())
}

/// [`load_pi3`] with an explicit float dtype for the parameters (e.g. F64 for accuracy checks;
/// feed inputs of the same dtype).
pub fn load_pi3_with_dtype(
    config: &Pi3Config,
    weights: impl AsRef<Path>,
    device: &Device,
    dtype: DType,
) -> Result<Pi3, LoadError> {
    config.validate().map_err(LoadError::Config)?;
    let file = safetensors::SafeTensors::read(weights)?;
    let mut b = ParamBuilder::from_safetensors(&file, device).with_dtype(dtype);
    let model = Pi3::build(config, &mut b);
    b.finish()?;
    Ok(model)
}

/// Root of the golden test vectors: `$OTT3R_GOLDEN` if set, else `tests/golden` of the
/// repository this crate sits in (`<crate>/../../tests/golden`).
pub fn golden_root() -> PathBuf {
    match std::env::var_os("OTT3R_GOLDEN") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden")),
    }
}
