//! Where a network runs: a device name (`cpu`, or `wgpu`, `wgpu:N`, ... in `--features wgpu`
//! builds, `cuda`, `cuda:N` in `--features cuda` builds; see `ott3r_nn::device`) and the float precision of its weights and activations.
//! Shared by the stages that run a model (`teacher`, `bench`, `train`) and `ott3r infer`, so
//! the names, the checks and the error messages are the same everywhere.

use ott3r_nn::device::{Device, DeviceError};
use ott3r_nn::train::DType;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// The float dtype a network computes in on its device. Outputs handed to the rest of the
/// pipeline are always f32; training keeps f32 master weights whatever this is.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    F32,
    Bf16,
    F16,
}

impl Precision {
    pub fn is_f32(&self) -> bool {
        *self == Precision::F32
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::F16 => "f16",
        }
    }

    pub fn dtype(self) -> DType {
        match self {
            Precision::F32 => DType::F32,
            Precision::Bf16 => DType::BF16,
            Precision::F16 => DType::F16,
        }
    }
}

/// The default device name.
pub fn cpu() -> String {
    "cpu".into()
}

/// Whether `name` is the default device (for `skip_serializing_if`, so recipes written before a
/// stage had `device` keep their fingerprints).
pub fn is_cpu(name: &String) -> bool {
    name == "cpu"
}

/// Why a model cannot run where and how a stage asks.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PlacementError {
    /// The name is refused or the device does not open.
    #[error(transparent)]
    Device(#[from] DeviceError),
    /// The device opens but does not compute in the precision asked for.
    #[error("device `{name}` cannot compute in `{precision}`; use `precision: f32` there")]
    Precision {
        name: String,
        precision: &'static str,
    },
}

/// Checks a device name when the recipe is read, without opening any hardware (the adapter is
/// opened when the model loads): a typo or a `wgpu` / `cuda` name in a build without the
/// feature fails before any stage runs.
pub fn check_device_name(name: &str) -> Result<(), DeviceError> {
    ott3r_nn::device::parse_device_name(name).map(|_| ())
}

/// Opens `name` and checks that it computes in `precision` (Vulkan drivers often store bf16
/// without arithmetic in it; burn's `supports_dtype` says which).
pub fn open(name: &str, precision: Precision) -> Result<Device, PlacementError> {
    let device = ott3r_nn::device::device_from_name(name)?;
    if !device.supports_dtype(precision.dtype()) {
        return Err(PlacementError::Precision {
            name: name.to_string(),
            precision: precision.as_str(),
        });
    }
    Ok(device)
}

/// A stage's `?` on [`open`]: the message is unchanged and the error stays the source.
impl From<PlacementError> for pipeline::stage::StageError {
    fn from(e: PlacementError) -> Self {
        pipeline::stage::StageError::from_source(e)
    }
}

/// The default device list (`train`'s `devices`).
pub fn cpu_list() -> Vec<String> {
    vec![cpu()]
}
