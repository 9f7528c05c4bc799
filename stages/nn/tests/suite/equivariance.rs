//! View-permutation equivariance.
//!
//! Nothing in Pi3 encodes which view a token belongs to (no reference-view token, the same
//! registers and positions for every view, global attention is permutation-equivariant), so
//! permuting the input views must permute every per-view output: local points, confidence,
//! and also the poses and world points (each view's pose is predicted from that view's tokens
//! after the joint decoder; the world frame is defined only implicitly by the network).

use crate::common;

use burn::tensor::{DType, Device, Int, Tensor, TensorData};
use common::*;
use ott3r_nn::{load_pi3_with_dtype, Pi3Output};

fn to_map(o: Pi3Output) -> Vec<(&'static str, Tensor<5>)> {
    vec![
        ("local_points", o.local_points),
        ("conf", o.conf),
        ("points", o.points),
        ("camera_poses", o.camera_poses.unsqueeze_dim(4)),
    ]
}

#[test]
fn permuting_views_permutes_outputs_f32() {
    permutation_check(DType::F32, 1e-5);
}

/// In f64 the only differences left are summation order in the global attention.
#[test]
fn permuting_views_permutes_outputs_f64() {
    permutation_check(DType::F64, 1e-12);
}

fn permutation_check(dtype: DType, rel: f64) {
    let device = Device::flex();
    let cfg = tiny_config();
    let model = load_pi3_with_dtype(&cfg, tiny_dir().join("weights.safetensors"), &device, dtype)
        .expect("load");
    let imgs = golden_imgs(&device).cast(dtype);
    let n = imgs.dims()[1];
    assert!(n >= 2, "need at least two views");
    // A permutation with no fixed point: view i of the permuted input is view perm[i].
    let perm: Vec<i64> = (0..n as i64).map(|i| (i + 1) % n as i64).collect();
    let idx = Tensor::<1, Int>::from_data(TensorData::new(perm.clone(), [n]), &device);
    let base = model.forward(imgs.clone());
    let permuted = model.forward(imgs.select(1, idx.clone()));
    for ((name, a), (_, b)) in to_map(base).into_iter().zip(to_map(permuted)) {
        let (d, m) = diff(
            &data_f64(&a.select(1, idx.clone()).to_data()),
            &data_f64(&b.to_data()),
        );
        println!("{dtype:?} {name}: max|diff| {d:.3e}, max|ref| {m:.3e}");
        assert!(
            d <= rel * m,
            "{name} is not permutation-equivariant: {d:e} vs {m:e}"
        );
    }
}

/// Scenes of a batch never attend to each other: a batch of (scene, permuted scene) gives
/// each scene's own result.
#[test]
fn batched_scenes_are_independent() {
    let device = Device::flex();
    let cfg = tiny_config();
    let model = load_pi3_with_dtype(
        &cfg,
        tiny_dir().join("weights.safetensors"),
        &device,
        DType::F64,
    )
    .expect("load");
    let imgs = golden_imgs(&device).cast(DType::F64);
    let n = imgs.dims()[1];
    let rev: Vec<i64> = (0..n as i64).rev().collect();
    let idx = Tensor::<1, Int>::from_data(TensorData::new(rev, [n]), &device);
    let other = imgs.clone().select(1, idx);
    let batch = Tensor::cat(vec![imgs.clone(), other.clone()], 0);
    let both = to_map(model.forward(batch));
    let first = to_map(model.forward(imgs));
    let second = to_map(model.forward(other));
    for (((name, ab), (_, a)), (_, b)) in both.into_iter().zip(first).zip(second) {
        let expected = Tensor::cat(vec![a, b], 0);
        let (d, m) = diff(&data_f64(&ab.to_data()), &data_f64(&expected.to_data()));
        println!("batch {name}: max|diff| {d:.3e}, max|ref| {m:.3e}");
        assert!(
            d <= 1e-12 * m,
            "{name}: batched result differs: {d:e} vs {m:e}"
        );
    }
}
