//! Collection of named debug intermediates (`debug.*` in the golden outputs).

use std::collections::BTreeMap;

use burn::tensor::{Tensor, TensorData};

/// Records intermediates by name when enabled; a no-op otherwise (no device read-back).
#[derive(Debug, Default)]
pub struct Probe {
    enabled: bool,
    pub tensors: BTreeMap<String, TensorData>,
}

impl Probe {
    /// A probe that records.
    pub fn recording() -> Self {
        Self {
            enabled: true,
            tensors: BTreeMap::new(),
        }
    }

    /// A probe that records nothing.
    pub fn off() -> Self {
        Self::default()
    }

    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// Store `t` under `name`, copied to host memory now.
    ///
    /// The copy is forced here: on GPU backends burn 0.22 may hand back data whose bytes are
    /// read from the device buffer only when first touched, and by then a later in-place
    /// operation can have overwritten that buffer (seen on wgpu: wrong encoder and decoder
    /// intermediates, right final outputs).
    pub fn put<const D: usize>(&mut self, name: &str, t: &Tensor<D>) {
        if self.enabled {
            let d = t.to_data();
            let owned =
                TensorData::from_bytes_vec(d.as_bytes().to_vec(), d.shape().clone(), d.dtype());
            self.tensors.insert(name.to_string(), owned);
        }
    }

    /// Store host data under `name`.
    pub fn put_data(&mut self, name: &str, data: impl FnOnce() -> TensorData) {
        if self.enabled {
            self.tensors.insert(name.to_string(), data());
        }
    }
}
