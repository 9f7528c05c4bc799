//! The camera loss's translation unit (`TranslationNorm`): in point units (the reference) a
//! short baseline's direction costs almost nothing; per mean baseline it costs what a wide
//! baseline's does. These fail if `Baseline` falls back to the reference's unit.

use burn::tensor::{Device, Tensor, TensorData};
use ott3r_nn::loss::*;

/// `[1, N, 4, 4]` camera-to-world poses, identity rotations, camera k at `k * step` along x.
fn line_of_cameras(n: usize, step: f32, device: &Device) -> Tensor<4> {
    let mut v = Vec::with_capacity(n * 16);
    for k in 0..n {
        let mut m = [0.0f32; 16];
        m[0] = 1.0;
        m[5] = 1.0;
        m[10] = 1.0;
        m[15] = 1.0;
        m[3] = k as f32 * step;
        v.extend_from_slice(&m);
    }
    Tensor::from_data(TensorData::new(v, [1, n, 4, 4]), device)
}

fn trans_loss(step_target: f32, step_pred: f32, norm: TranslationNorm) -> f64 {
    let device = Device::flex();
    let opts = CameraLossOptions {
        translation_norm: norm,
        ..CameraLossOptions::default()
    };
    let one = Tensor::<1>::from_data(TensorData::new(vec![1.0f32], [1]), &device);
    let out = camera_loss_with(
        line_of_cameras(4, step_pred, &device),
        line_of_cameras(4, step_target, &device),
        &one,
        &opts,
    );
    out.trans_loss.into_scalar::<f64>()
}

#[test]
fn a_reversed_short_baseline_costs_what_a_reversed_wide_one_does_per_baseline() {
    // 30 Hz video: 1 cm steps at 2 m depth are 0.005 normalised point units.
    let short = 0.005f32;
    let wide = 0.5f32;
    let points_short = trans_loss(short, -short, TranslationNorm::Points);
    let points_wide = trans_loss(wide, -wide, TranslationNorm::Points);
    let base_short = trans_loss(short, -short, TranslationNorm::Baseline);
    let base_wide = trans_loss(wide, -wide, TranslationNorm::Baseline);
    // The reference's unit: the reversed short baseline is ~1e4 times cheaper than the wide.
    assert!(
        points_short < 1e-4 && points_wide > 100.0 * points_short,
        "points: short {points_short}, wide {points_wide}"
    );
    // Per baseline, the two cost the same (to f32 rounding) and the cost is not negligible.
    assert!(
        (base_short - base_wide).abs() <= 1e-4 * base_wide && base_short > 0.02,
        "baseline: short {base_short}, wide {base_wide}"
    );
}

#[test]
fn per_baseline_a_right_direction_with_the_wrong_length_still_costs() {
    // The length stays supervised: half the teacher's baseline is not free.
    let half = trans_loss(0.01, 0.005, TranslationNorm::Baseline);
    let exact = trans_loss(0.01, 0.01, TranslationNorm::Baseline);
    assert!(exact < 1e-10, "exact prediction costs {exact}");
    assert!(half > 1e-3, "half the baseline costs only {half}");
}

#[test]
fn the_default_options_are_the_reference_loss() {
    let device = Device::flex();
    let one = Tensor::<1>::from_data(TensorData::new(vec![0.7f32], [1]), &device);
    let (p, t) = (
        line_of_cameras(3, 0.2, &device),
        line_of_cameras(3, 0.3, &device),
    );
    let a = camera_loss(p.clone(), t.clone(), &one);
    let b = camera_loss_with(p, t, &one, &CameraLossOptions::default());
    assert_eq!(
        a.loss.into_scalar::<f64>().to_bits(),
        b.loss.into_scalar::<f64>().to_bits()
    );
}
