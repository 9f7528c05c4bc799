//! Number-by-number parity with the PyTorch reference on the tiny random-weight model.

use crate::common;

use burn::tensor::{DType, Device, TensorData};
use common::*;
use ott3r_nn::load_pi3;

/// Compare every tensor of `outputs.safetensors` with the port; tolerance `rel(name) · max|golden|`.
fn check_all(
    ours: &std::collections::BTreeMap<String, TensorData>,
    golden: &ott3r_nn::safetensors::SafeTensors,
    rel: f64,
) {
    let failures = compare(ours, golden, |_| rel);
    assert!(
        failures.is_empty(),
        "parity failures:\n{}",
        failures.join("\n")
    );
}

/// Print max|diff|, max|golden| and their ratio for every golden tensor; the failures, by name.
fn compare(
    ours: &std::collections::BTreeMap<String, TensorData>,
    golden: &ott3r_nn::safetensors::SafeTensors,
    rel: impl Fn(&str) -> f64,
) -> Vec<String> {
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
        let (ov, gv) = (data_f64(o), g.to_f64());
        // `diff` folds with f64::max, which skips NaN: count non-finite values on their own.
        let bad = ov
            .iter()
            .zip(&gv)
            .filter(|(o, g)| !o.is_finite() && g.is_finite())
            .count();
        if bad > 0 {
            failures.push(format!(
                "{name}: {bad} non-finite values where the golden is finite"
            ));
        }
        let (d, m) = diff(&ov, &gv);
        let ratio = d / m.max(f64::MIN_POSITIVE);
        println!("{name:<32} {d:>12.3e} {m:>12.3e} {ratio:>12.3e}");
        let rel = rel(name);
        if !(d <= rel * m) {
            failures.push(format!("{name}: max|diff| {d:.3e} > {rel:e} × {m:.3e}"));
        }
    }
    failures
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

/// f32 tolerance, relative to max|golden| of each tensor, the same on every backend. Measured
/// worst ratios on the 2-core dev machine: cpu 7.8e-7 (`debug.conf_decoder_out`); wgpu on
/// lavapipe 6.7e-7 (`debug.camera_decoder_out`) over all 29 tensors, so wgpu needs no looser
/// tolerance.
const F32_REL: f64 = 1e-5;

/// f32 parity on every backend this build carries (`cpu` always, `wgpu` with the `wgpu`
/// feature, `cuda` with the `cuda` feature). A built backend whose device cannot be opened
/// fails the test: building the feature is the request to test it.
#[test]
fn f32_parity_with_reference() {
    let cfg = tiny_config();
    let golden = read("outputs.safetensors");
    let mut failures = Vec::new();
    for backend in ott3r_nn::device::built_backends() {
        let device = match ott3r_nn::device::device_from_name(backend) {
            Ok(d) => d,
            Err(e) => {
                let e = e.to_string();
                let hint = match backend == "wgpu" && !e.contains("mesa-vulkan-drivers") {
                    true => "\n(for `wgpu` on a machine without a GPU: `apt-get install mesa-vulkan-drivers libvulkan1`)",
                    false => "",
                };
                panic!("backend `{backend}` is built but its device does not open: {e}{hint}")
            }
        };
        println!(
            "backend `{backend}` ({}):",
            ott3r_nn::device::describe(&device)
        );
        let model = load_pi3(&cfg, tiny_dir().join("weights.safetensors"), &device).expect("load");
        assert_eq!(
            model.device(),
            device,
            "{backend}: parameters not on the device"
        );
        let (out, debug) = model.forward_debug(golden_imgs(&device));
        failures.extend(
            compare(&outputs_map(&out, debug), &golden, |_| F32_REL)
                .into_iter()
                .map(|f| format!("[{backend}] {f}")),
        );
        // The teacher's path: host images in, host vectors out, on the model's device.
        let inputs = read("inputs.safetensors");
        let imgs = inputs.get("imgs").unwrap();
        let [b, n, _, h, w]: [usize; 5] = imgs.shape.clone().try_into().unwrap();
        let host = model
            .forward_host(imgs.to_f32(), b, n, h, w)
            .expect("forward_host");
        let shape = |k: &str| golden.get(k).unwrap().shape.clone();
        let as_data = |v: Vec<f32>, k: &str| TensorData::new(v, shape(k));
        let host_map: std::collections::BTreeMap<String, TensorData> = [
            ("local_points", as_data(host.local_points, "local_points")),
            ("conf", as_data(host.conf, "conf")),
            ("camera_poses", as_data(host.camera_poses, "camera_poses")),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        let mut host_golden = golden.clone();
        host_golden.tensors.retain(|k, _| host_map.contains_key(k));
        println!("backend `{backend}`, forward_host:");
        failures.extend(
            compare(&host_map, &host_golden, |_| F32_REL)
                .into_iter()
                .map(|f| format!("[{backend} forward_host] {f}")),
        );
    }
    assert!(
        failures.is_empty(),
        "parity failures:\n{}",
        failures.join("\n")
    );
}

/// The released model in bf16 (the teacher's `precision: bf16`) through the teacher's path,
/// host f32 images in and host f32 vectors out, on every built backend that computes in bf16.
/// bf16 keeps 8 mantissa bits, so the bound is loose: 3% of max|golden| per output (measured
/// on the CPU: 1.0-1.4%, see the printed table).
#[test]
fn bf16_forward_host_tracks_the_reference() {
    let cfg = tiny_config();
    let golden = read("outputs.safetensors");
    let inputs = read("inputs.safetensors");
    let imgs = inputs.get("imgs").unwrap();
    let [b, n, _, h, w]: [usize; 5] = imgs.shape.clone().try_into().unwrap();
    let mut failures = Vec::new();
    let mut ran = 0;
    for backend in ott3r_nn::device::built_backends() {
        let device = ott3r_nn::device::device_from_name(backend).expect("device");
        if !device.supports_dtype(DType::BF16) {
            println!("backend `{backend}`: no bf16 arithmetic, skipped");
            continue;
        }
        ran += 1;
        let model = ott3r_nn::load_pi3_with_dtype(
            &cfg,
            tiny_dir().join("weights.safetensors"),
            &device,
            DType::BF16,
        )
        .expect("load");
        assert_eq!(model.dtype(), DType::BF16);
        let host = model
            .forward_host(imgs.to_f32(), b, n, h, w)
            .expect("forward_host");
        let shape = |k: &str| golden.get(k).unwrap().shape.clone();
        let host_map: std::collections::BTreeMap<String, TensorData> = [
            ("local_points", host.local_points),
            ("conf", host.conf),
            ("camera_poses", host.camera_poses),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), TensorData::new(v, shape(k))))
        .collect();
        let mut host_golden = golden.clone();
        host_golden.tensors.retain(|k, _| host_map.contains_key(k));
        println!("backend `{backend}`, bf16 forward_host:");
        failures.extend(
            compare(&host_map, &host_golden, |_| 0.03)
                .into_iter()
                .map(|f| format!("[{backend} bf16] {f}")),
        );
    }
    assert!(ran >= 1, "the CPU backend computes in bf16");
    assert!(
        failures.is_empty(),
        "bf16 failures:\n{}",
        failures.join("\n")
    );
}

/// f64 on the CPU only: wgpu's shader languages have no portable f64.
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
