//! Shared helpers for the golden tests.
#![allow(dead_code)]

use std::path::PathBuf;

use burn::tensor::{Device, Tensor, TensorData};
use ott3r_nn::safetensors::SafeTensors;
use ott3r_nn::{golden_root, Pi3Config};

/// `golden_root()/pi3_tiny`; panics (never skips) when it is missing.
pub fn tiny_dir() -> PathBuf {
    let dir = golden_root().join("pi3_tiny");
    for f in [
        "config.json",
        "weights.safetensors",
        "inputs.safetensors",
        "outputs.safetensors",
    ] {
        assert!(
            dir.join(f).is_file(),
            "golden file {} is missing (set OTT3R_GOLDEN to the directory holding pi3_tiny/)",
            dir.join(f).display()
        );
    }
    dir
}

/// Whether [`golden_root`] is the repository's own copy (`tests/golden`), whose stated values a
/// test may also check against the numbers it was published with; any other set is checked
/// against what its own files say.
pub fn shipped_golden() -> bool {
    let shipped = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden"));
    match (golden_root().canonicalize(), shipped.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

pub fn tiny_config() -> Pi3Config {
    Pi3Config::from_golden_config(tiny_dir().join("config.json")).expect("golden tiny config")
}

pub fn read(name: &str) -> SafeTensors {
    SafeTensors::read(tiny_dir().join(name)).expect("golden safetensors")
}

/// The golden input `imgs` as a tensor, with its shape from the file.
pub fn golden_imgs(device: &Device) -> Tensor<5> {
    let inputs = read("inputs.safetensors");
    let imgs = inputs.get("imgs").unwrap();
    let shape: [usize; 5] = imgs.shape.clone().try_into().expect("imgs must be rank 5");
    Tensor::from_data(TensorData::new(imgs.to_f32(), shape), device)
}

/// (max |a − b|, max |b|).
pub fn diff(a: &[f64], b: &[f64]) -> (f64, f64) {
    assert_eq!(a.len(), b.len());
    let d = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    let m = b.iter().map(|y| y.abs()).fold(0.0, f64::max);
    (d, m)
}

pub fn data_f64(d: &TensorData) -> Vec<f64> {
    d.clone().try_to_vec_as::<f64>().unwrap()
}
