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

    /// Store `t` under `name` (copied to the host).
    pub fn put<const D: usize>(&mut self, name: &str, t: &Tensor<D>) {
        if self.enabled {
            self.tensors.insert(name.to_string(), t.to_data());
        }
    }

    /// Store host data under `name`.
    pub fn put_data(&mut self, name: &str, data: impl FnOnce() -> TensorData) {
        if self.enabled {
            self.tensors.insert(name.to_string(), data());
        }
    }
}
