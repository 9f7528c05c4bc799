//! Number-by-number parity with the PyTorch reference on the tiny random-weight model.

use crate::common;

use burn::tensor::{DType, Device, TensorData};
use common::*;
use ott3r_nn::load_pi3;

/// Compare every tensor of `outputs.safetensors` with the port; tolerance `rel · max|golden|`.
fn check_all(
    ours: &std::collections::BTreeMap<String, TensorData>,
    golden: &ott3r_nn::safetensors::SafeTensors,
    rel: f64,
) {
    let mut failures = Vec::new();
    println!(
        "{:<32} {:>12} {:>12} {:>12}",
        "tensor", "max|diff|", "max|ref|", "ratio"
    );
    for (name, g) in &golden.tensors {
        let Some(o) = ours.get(name) else {
            failures.push(format!("{name}: not produced by the port"));
            continue;
        };
        if o.shape().to_vec() != g.shape {
            failures.push(format!(
                "{name}: shape {:?} vs golden {:?}",
                o.shape(),
                g.shape
            ));
            continue;
        }
        let (d, m) = diff(&data_f64(o), &g.to_f64());
        let ratio = d / m.max(f64::MIN_POSITIVE);
        println!("{name:<32} {d:>12.3e} {m:>12.3e} {ratio:>12.3e}");
        if d > rel * m {
            failures.push(format!("{name}: max|diff| {d:.3e} > {rel:e} × {m:.3e}"));
        }
    }
    assert!(
        failures.is_empty(),
        "parity failures:\n{}",
        failures.join("\n")
    );
}

fn outputs_map(
    out: &ott3r_nn::Pi3Output,
    debug: std::collections::BTreeMap<String, TensorData>,
) -> std::collections::BTreeMap<String, TensorData> {
    let mut all = debug;
    all.insert("points".into(), out.points.to_data());
    all.insert("local_points".into(), out.local_points.to_data());
    all.insert("conf".into(), out.conf.to_data());
    all.insert("camera_poses".into(), out.camera_poses.to_data());
    all
}

#[test]
fn f32_parity_with_reference() {
    let device = Device::flex();
    let cfg = tiny_config();
    let model = load_pi3(&cfg, tiny_dir().join("weights.safetensors"), &device).expect("load");
    let (out, debug) = model.forward_debug(golden_imgs(&device));
    let golden = read("outputs.safetensors");
    check_all(&outputs_map(&out, debug), &golden, 1e-5);
}

#[test]
fn f64_parity_with_reference() {
    let device = Device::flex();
    let cfg = tiny_config();
    let model = ott3r_nn::load_pi3_with_dtype(
        &cfg,
        tiny_dir().join("weights.safetensors"),
        &device,
        DType::F64,
    )
    .expect("load");
    let imgs = golden_imgs(&device).cast(DType::F64);
    let (out, debug) = model.forward_debug(imgs);
    let golden = read("outputs_fp64.safetensors");
    check_all(&outputs_map(&out, debug), &golden, 1e-10);
}
