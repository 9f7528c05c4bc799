//! Golden parity of the OTT3R losses (`tests/golden/losses/`, see its README) in float32, values
//! and autodiff gradients, plus a few known-answer checks.
//!
//! Tolerances: the README quotes, per tensor, the reference's own float32-vs-float64 difference.
//! Our float32 result and the reference's float32 result each carry rounding of that order
//! (different summation orders, fused operations), so their difference is bounded by about twice
//! it; each tolerance below is a small multiple of the quoted figure (or the README's suggested
//! float32 check, whichever is looser) and is written next to the difference observed here.
//! Integer and boolean outputs must match exactly.
#![cfg(feature = "autodiff")]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::tensor::{Bool, Device, Tensor, TensorData};
use ott3r_nn::golden_root;
use ott3r_nn::loss::*;

// ---------------------------------------------------------------------------------------------
// Golden files. The crate's safetensors reader has no BOOL dtype (masks are bool), so this test
// decodes the few dtypes it needs itself.

/// `root/losses`; panics (never skips) when it or a file of it is missing.
fn losses_dir_in(root: &Path) -> PathBuf {
    let dir = root.join("losses");
    assert!(
        dir.join("manifest.json").is_file(),
        "golden directory {} is missing (set OTT3R_GOLDEN to the directory holding losses/)",
        dir.display()
    );
    dir
}

enum Values {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
}

struct Golden {
    path: PathBuf,
    tensors: BTreeMap<String, (Vec<usize>, Values)>,
}

impl Golden {
    fn open(stage: &str) -> Self {
        let path = losses_dir_in(&golden_root()).join(format!("{stage}.safetensors"));
        let bytes = std::fs::read(&path)
            .unwrap_or_else(|e| panic!("cannot read golden file {}: {e}", path.display()));
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header: serde_json::Value =
            serde_json::from_slice(&bytes[8..8 + n]).expect("golden header JSON");
        let body = &bytes[8 + n..];
        let mut tensors = BTreeMap::new();
        for (name, info) in header.as_object().expect("header object") {
            if name == "__metadata__" {
                continue;
            }
            let shape: Vec<usize> = info["shape"]
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_u64().unwrap() as usize)
                .collect();
            let off = info["data_offsets"].as_array().unwrap();
            let raw = &body[off[0].as_u64().unwrap() as usize..off[1].as_u64().unwrap() as usize];
            let values = match info["dtype"].as_str().unwrap() {
                "F32" => Values::F32(
                    raw.chunks_exact(4)
                        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                        .collect(),
                ),
                "F64" => Values::F64(
                    raw.chunks_exact(8)
                        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                        .collect(),
                ),
                "I64" => Values::I64(
                    raw.chunks_exact(8)
                        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                        .collect(),
                ),
                "BOOL" => Values::Bool(raw.iter().map(|&b| b != 0).collect()),
                other => panic!(
                    "{}: tensor {name} has unexpected dtype {other}",
                    path.display()
                ),
            };
            tensors.insert(name.clone(), (shape, values));
        }
        Self { path, tensors }
    }

    fn entry(&self, name: &str) -> &(Vec<usize>, Values) {
        self.tensors
            .get(name)
            .unwrap_or_else(|| panic!("{}: no tensor `{name}`", self.path.display()))
    }

    fn shape(&self, name: &str) -> Vec<usize> {
        self.entry(name).0.clone()
    }

    fn f32(&self, name: &str) -> Vec<f32> {
        match &self.entry(name).1 {
            Values::F32(v) => v.clone(),
            _ => panic!("{}: `{name}` is not float32", self.path.display()),
        }
    }

    fn f64(&self, name: &str) -> Vec<f64> {
        match &self.entry(name).1 {
            Values::F64(v) => v.clone(),
            Values::F32(v) => v.iter().map(|&x| x as f64).collect(),
            _ => panic!("{}: `{name}` is not float", self.path.display()),
        }
    }

    fn scalar(&self, name: &str) -> f64 {
        let v = self.f64(name);
        assert_eq!(v.len(), 1, "`{name}` is not a scalar");
        v[0]
    }

    fn i64(&self, name: &str) -> Vec<i64> {
        match &self.entry(name).1 {
            Values::I64(v) => v.clone(),
            _ => panic!("{}: `{name}` is not int64", self.path.display()),
        }
    }

    fn bools(&self, name: &str) -> Vec<bool> {
        match &self.entry(name).1 {
            Values::Bool(v) => v.clone(),
            Values::F32(v) => v.iter().map(|&x| x != 0.0).collect(),
            _ => panic!("{}: `{name}` is not bool", self.path.display()),
        }
    }

    fn tensor<const D: usize>(&self, name: &str, device: &Device) -> Tensor<D> {
        let shape: [usize; D] = self
            .shape(name)
            .try_into()
            .unwrap_or_else(|s| panic!("`{name}` has shape {s:?}, expected rank {D}"));
        Tensor::from_data(TensorData::new(self.f32(name), shape), device)
    }

    fn mask<const D: usize>(&self, name: &str, device: &Device) -> Tensor<D, Bool> {
        let shape: [usize; D] = self
            .shape(name)
            .try_into()
            .unwrap_or_else(|s| panic!("`{name}` has shape {s:?}, expected rank {D}"));
        Tensor::from_data(TensorData::new(self.bools(name), shape), device)
    }

    /// Names of the tensors starting with `prefix`.
    fn names(&self, prefix: &str) -> Vec<String> {
        self.tensors
            .keys()
            .filter(|k| k.starts_with(prefix))
            .cloned()
            .collect()
    }
}

// ---------------------------------------------------------------------------------------------
// Comparisons.

fn host<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.to_data().try_to_vec_as::<f32>().expect("float tensor")
}

fn host_bool<const D: usize>(t: &Tensor<D, Bool>) -> Vec<bool> {
    host(&t.clone().float())
        .into_iter()
        .map(|v| v != 0.0)
        .collect()
}

fn scalar(t: &Tensor<1>) -> f64 {
    t.clone().into_scalar::<f64>()
}

/// Max |got − want| over the elements where `keep` (all if `None`).
fn max_diff(got: &[f32], want: &[f32], keep: Option<&[bool]>) -> f64 {
    assert_eq!(got.len(), want.len(), "length mismatch");
    got.iter()
        .zip(want)
        .enumerate()
        .filter(|(i, _)| keep.is_none_or(|k| k[*i]))
        .map(|(_, (&g, &w))| (g as f64 - w as f64).abs())
        .fold(0.0, f64::max)
}

fn max_abs(v: &[f32], keep: Option<&[bool]>) -> f64 {
    v.iter()
        .enumerate()
        .filter(|(i, _)| keep.is_none_or(|k| k[*i]))
        .map(|(_, &x)| (x as f64).abs())
        .fold(0.0, f64::max)
}

/// Absolute check: max |got − want| <= atol. Returns the observed difference.
fn check_abs(what: &str, got: &[f32], want: &[f32], atol: f64, keep: Option<&[bool]>) -> f64 {
    let d = max_diff(got, want, keep);
    println!("{what:<48} max|diff| {d:.3e}  (atol {atol:.1e})");
    if d > atol {
        let i = (0..got.len())
            .filter(|&i| keep.is_none_or(|k| k[i]))
            .max_by(|&a, &b| {
                (got[a] - want[a])
                    .abs()
                    .total_cmp(&(got[b] - want[b]).abs())
            })
            .unwrap_or(0);
        println!("  worst at {i}: ours {} ref {}", got[i], want[i]);
    }
    assert!(d <= atol, "{what}: max|diff| {d:.3e} > atol {atol:.1e}");
    d
}

/// Check relative to the golden's max |value|: max |got − want| <= rel · max|want|.
fn check_rel_max(what: &str, got: &[f32], want: &[f32], rel: f64, keep: Option<&[bool]>) -> f64 {
    let d = max_diff(got, want, keep);
    let m = max_abs(want, keep);
    println!(
        "{what:<48} max|diff| {d:.3e}  = {:.3e} of max|ref| {m:.3e}  (tol {rel:.1e})",
        d / m
    );
    assert!(
        d <= rel * m,
        "{what}: max|diff| {d:.3e} > {rel:.1e} × {m:.3e}"
    );
    d / m
}

/// Scalar check |got − want| <= rtol · |want|. Returns the relative difference.
fn check_scalar(what: &str, got: f64, want: f64, rtol: f64) -> f64 {
    let r = (got - want).abs() / want.abs();
    println!("{what:<48} ours {got:.9e} ref {want:.9e} rel {r:.3e}  (rtol {rtol:.1e})");
    assert!(
        r <= rtol,
        "{what}: {got} vs {want}: rel {r:.3e} > {rtol:.1e}"
    );
    r
}

fn check_exact<T: PartialEq + std::fmt::Debug>(what: &str, got: &[T], want: &[T]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let bad = got.iter().zip(want).filter(|(a, b)| a != b).count();
    println!("{what:<48} exact ({} values, {bad} differ)", got.len());
    assert_eq!(bad, 0, "{what}: {bad} of {} values differ", got.len());
}

/// Expand a per-pixel mask `[.., 1]` to the three coordinates.
fn per_coord(mask: &[bool]) -> Vec<bool> {
    mask.iter().flat_map(|&m| [m; 3]).collect()
}

fn dims<const D: usize>(g: &Golden, name: &str) -> [usize; D] {
    g.shape(name).try_into().expect("rank")
}

// ---------------------------------------------------------------------------------------------
// The golden directory must exist.

#[test]
fn missing_losses_dir_panics_naming_the_path() {
    let err = std::panic::catch_unwind(|| losses_dir_in(Path::new("/nonexistent-golden-root")))
        .expect_err("must panic");
    let msg = err
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| err.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_default();
    assert!(msg.contains("/nonexistent-golden-root/losses"), "{msg}");
    // And the real one is there.
    losses_dir_in(&golden_root());
}

// ---------------------------------------------------------------------------------------------
// Stage by stage.

#[test]
fn golden_normalize() {
    let g = Golden::open("normalize");
    let dev = Device::flex();
    let mask = g.mask::<4>("input.mask", &dev);
    let pred = normalize_prediction(
        g.tensor("input.pred_local_points", &dev),
        g.tensor("input.pred_camera_poses", &dev),
        &mask,
    );
    let tgt = normalize_target(
        g.tensor("input.target_local_points", &dev),
        g.tensor("input.target_camera_poses", &dev),
        &mask,
    );
    // Quoted f32-vs-f64: points 1.5e-7 abs, poses 4.2e-8, factors rel 8e-8 (abs 4.3e-7).
    // Tolerances: atol 1e-6 (README intermediates), factors 1e-6 of max.
    // Observed: points 1.2e-7 (pred, 1 ulp) / 0 (target), poses 3.0e-8 / 0, factors 8.8e-8 of
    // max (pred, 1 ulp) / 0 (target).
    check_abs(
        "normalize pred_local_points",
        &host(&pred.points),
        &g.f32("output.pred_local_points"),
        1e-6,
        None,
    );
    check_abs(
        "normalize target_local_points",
        &host(&tgt.points),
        &g.f32("output.target_local_points"),
        1e-6,
        None,
    );
    check_abs(
        "normalize pred_camera_poses",
        &host(&pred.poses),
        &g.f32("output.pred_camera_poses"),
        1e-6,
        None,
    );
    check_abs(
        "normalize target_camera_poses",
        &host(&tgt.poses),
        &g.f32("output.target_camera_poses"),
        1e-6,
        None,
    );
    check_rel_max(
        "normalize pred_norm_factor",
        &host(&pred.norm_factor),
        &g.f32("output.pred_norm_factor"),
        1e-6,
        None,
    );
    check_rel_max(
        "normalize target_norm_factor",
        &host(&tgt.norm_factor),
        &g.f32("output.target_norm_factor"),
        1e-6,
        None,
    );
}

#[test]
fn golden_align_scale() {
    let g = Golden::open("align_scale");
    for name in g.names("input.x_n") {
        let suffix = name.trim_start_matches("input.x_");
        let [rows, len]: [usize; 2] = dims(&g, &name);
        let (x, y, w) = (
            g.f32(&name),
            g.f32(&format!("input.y_{suffix}")),
            g.f32(&format!("input.w_{suffix}")),
        );
        let (a_ref, loss_ref, idx_ref) = (
            g.f32(&format!("output.a_{suffix}")),
            g.f32(&format!("output.loss_{suffix}")),
            g.i64(&format!("output.index_{suffix}")),
        );
        for r in 0..rows {
            let s = r * len..(r + 1) * len;
            let fit = align_scale(&x[s.clone()], &y[s.clone()], &w[s]);
            // a is one float32 division of the pivot's values: bit for bit.
            assert_eq!(
                fit.a.to_bits(),
                a_ref[r].to_bits(),
                "{suffix} row {r}: a {} vs {}",
                fit.a,
                a_ref[r]
            );
            assert_eq!(
                fit.pivot as i64, idx_ref[r],
                "{suffix} row {r}: pivot index"
            );
            // Objective: quoted f32-vs-f64 rel up to 1.7e-7 (n = 5); rtol 1e-6. Observed <= 9.5e-8.
            // (a and the pivot index: observed bit-exact / exact.)
            check_scalar(
                &format!("align {suffix} row {r} objective"),
                fit.objective as f64,
                loss_ref[r] as f64,
                1e-6,
            );
        }
    }
}

#[test]
fn golden_roe_subsample_index() {
    let g = Golden::open("roe_subsample_index");
    let sizes = g.i64("input.sizes");
    assert!(!sizes.is_empty());
    for m in sizes {
        let want: Vec<usize> = g
            .i64(&format!("output.index_M{m}"))
            .into_iter()
            .map(|v| v as usize)
            .collect();
        let got = roe_subsample_index(m as usize, want.len());
        check_exact(&format!("subsample index M={m}"), &got, &want);
    }
}

#[test]
fn golden_roe_scale() {
    let g = Golden::open("roe_scale");
    let dev = Device::flex();
    let roe = roe_scale(
        &g.tensor("input.points_src", &dev),
        &g.tensor("input.points_tgt", &dev),
        &g.tensor("input.weights", &dev),
        &g.mask("input.mask", &dev),
    );
    let [b, n_sub]: [usize; 2] = dims(&g, "output.subsample_src_index");
    assert_eq!(roe.samples.len(), b);
    let flat = n_sub * 3;
    let (src_ref, pix_ref) = (
        g.i64("output.subsample_src_index"),
        g.i64("output.subsample_pixel_index"),
    );
    let (xs_ref, ys_ref, ws_ref) = (
        g.f32("output.subsample_src"),
        g.f32("output.subsample_tgt"),
        g.f32("output.subsample_weights"),
    );
    let (ratio_ref, deriv_ref) = (g.f32("output.ratio_sorted"), g.f32("output.derivative"));
    let (pos_ref, flat_ref) = (
        g.i64("output.search_position"),
        g.i64("output.pivot_flat_index"),
    );
    let (ppix_ref, pcoord_ref) = (
        g.i64("output.pivot_pixel_index"),
        g.i64("output.pivot_coord"),
    );
    let (scale_ref, raw_ref) = (g.f32("output.scale"), g.f32("output.scale_raw"));
    let pts_src = g.f32("input.points_src");
    let pts_tgt = g.f32("input.points_tgt");
    let weights = g.f32("input.weights");
    let pixels = weights.len() / b;
    for (s, sample) in roe.samples.iter().enumerate() {
        let fit = sample
            .fit
            .as_ref()
            .expect("golden samples have valid pixels");
        let one = |v: &[i64]| {
            v[s * n_sub..(s + 1) * n_sub]
                .iter()
                .map(|&i| i as usize)
                .collect::<Vec<_>>()
        };
        check_exact(
            &format!("roe sample {s} subsample_src_index"),
            &sample.src_index,
            &one(&src_ref),
        );
        check_exact(
            &format!("roe sample {s} subsample_pixel_index"),
            &sample.pixel_index,
            &one(&pix_ref),
        );
        // The subsample is a gather: bit-exact.
        let xs: Vec<f32> = sample
            .pixel_index
            .iter()
            .flat_map(|&p| pts_src[(s * pixels + p) * 3..(s * pixels + p) * 3 + 3].to_vec())
            .collect();
        let ys: Vec<f32> = sample
            .pixel_index
            .iter()
            .flat_map(|&p| pts_tgt[(s * pixels + p) * 3..(s * pixels + p) * 3 + 3].to_vec())
            .collect();
        let ws: Vec<f32> = sample
            .pixel_index
            .iter()
            .map(|&p| weights[s * pixels + p])
            .collect();
        check_exact(
            &format!("roe sample {s} subsample_src"),
            &xs,
            &xs_ref[s * flat..(s + 1) * flat],
        );
        check_exact(
            &format!("roe sample {s} subsample_tgt"),
            &ys,
            &ys_ref[s * flat..(s + 1) * flat],
        );
        check_exact(
            &format!("roe sample {s} subsample_weights"),
            &ws,
            &ws_ref[s * n_sub..(s + 1) * n_sub],
        );
        // Sorted ratios: the same float32 divisions, sorted: exact.
        check_exact(
            &format!("roe sample {s} ratio_sorted"),
            &fit.ratio_sorted,
            &ratio_ref[s * flat..(s + 1) * flat],
        );
        // Tied ratios are equal values in an order the reference's sort leaves arbitrary, so
        // D (a running sum) is defined only at the end of each tie group, and the pivot only
        // as its tie group: the golden D, k and pivot element are one valid order's.
        let ratios = &ratio_ref[s * flat..(s + 1) * flat];
        let tie_group = |k: usize| {
            let same = |i: usize| ratios[i].to_bits() == ratios[k].to_bits();
            let start = (0..k).rev().take_while(|&i| same(i)).last().unwrap_or(k);
            let end = (k + 1..flat).take_while(|&i| same(i)).last().unwrap_or(k);
            start..=end
        };
        let group_ends: Vec<usize> = (0..flat)
            .filter(|&i| i + 1 == flat || ratios[i + 1].to_bits() != ratios[i].to_bits())
            .collect();
        // D: a float32 running sum; ours accumulates in f64 as torch's CPU cumsum does, the
        // reference in float32. The README's float32 tolerance for intermediate tensors, 1e-6,
        // taken of the tensor's magnitude (D ends at the total); its crossing margins are
        // far wider, so the pivot's group is the same in any summation order.
        let d_ref = &deriv_ref[s * flat..(s + 1) * flat];
        let total = d_ref[flat - 1] as f64;
        let at = |d: &[f32]| group_ends.iter().map(|&i| d[i]).collect::<Vec<f32>>();
        check_abs(
            &format!("roe sample {s} derivative at the ends of tie groups"),
            &at(&fit.derivative),
            &at(d_ref),
            1e-6 * total,
            None,
        );
        let group = tie_group(pos_ref[s] as usize);
        assert!(
            group.contains(&fit.search_position),
            "sample {s}: search position {} is outside the golden pivot's tie group {group:?}",
            fit.search_position
        );
        assert_eq!(
            fit.a.to_bits(),
            ratios[pos_ref[s] as usize].to_bits(),
            "sample {s}: pivot ratio"
        );
        // Our pivot element is the one we name, and has the pivot's ratio.
        let ratio_of = |i: usize| (ys[i] * xs[i].signum()) / xs[i].abs().max(1e-7);
        assert_eq!(
            ratio_of(fit.pivot).to_bits(),
            fit.a.to_bits(),
            "sample {s}: our pivot"
        );
        assert_eq!(sample.pivot_pixel, Some(sample.pixel_index[fit.pivot / 3]));
        assert_eq!(sample.pivot_coord, Some(fit.pivot % 3));
        // The golden pivot element (its flat index, pixel and coordinate agreeing) has the same
        // ratio: another member of the tie group at most.
        let fr = flat_ref[s] as usize;
        assert_eq!(fr % 3, pcoord_ref[s] as usize);
        assert_eq!(
            sample.pixel_index[fr / 3],
            ppix_ref[s] as usize,
            "sample {s}: golden pivot_flat_index and pivot_pixel_index disagree"
        );
        assert_eq!(
            ratio_of(fr).to_bits(),
            fit.a.to_bits(),
            "sample {s}: golden pivot has another ratio"
        );
        println!("roe sample {s}: pivot flat index ours {} golden {fr}, search position ours {} golden {} (tie group {group:?})", fit.pivot, fit.search_position, pos_ref[s]);
        // s*: one float32 division, bit for bit.
        assert_eq!(
            sample.scale_raw.to_bits(),
            raw_ref[s].to_bits(),
            "sample {s}: scale_raw"
        );
        assert_eq!(
            sample.scale.to_bits(),
            scale_ref[s].to_bits(),
            "sample {s}: scale"
        );
    }
    check_exact("roe scale tensor", &host(&roe.scale), &scale_ref);
}

#[test]
fn golden_point_loss() {
    let g = Golden::open("point_loss");
    for device in [Device::flex(), Device::flex().autodiff()] {
        let grad_run = device.is_autodiff();
        let mask = g.mask::<4>("input.mask", &device);
        let src = g.tensor::<5>("input.points_src", &device);
        let src = if grad_run { src.require_grad() } else { src };
        let tgt = g.tensor::<5>("input.points_tgt", &device);
        let dw = depth_weights(&tgt, &mask);
        let scale = g.tensor::<1>("input.scale", &device);
        let out = point_loss(src.clone(), &tgt, &dw.weights, &scale, &mask);
        let valid = g.bools("input.mask");
        if grad_run {
            let grads = out.loss.backward();
            let grad = host(&src.grad(&grads).expect("gradient"));
            let keep: Vec<bool> = g.bools("output.pivot_mask").iter().map(|&p| !p).collect();
            // Quoted f32-vs-f64 (outside pivot_mask) 2.4e-8 of max|grad|; README float32 check
            // 5e-4 of max|grad|. Observed: 1.9e-7 of max|grad|.
            check_rel_max(
                "point_loss grad.points_src (~pivot_mask)",
                &grad,
                &g.f32("grad.points_src"),
                5e-4,
                Some(&keep),
            );
            let invalid = per_coord(&valid.iter().map(|v| !v).collect::<Vec<_>>());
            assert_eq!(
                max_abs(&grad, Some(&invalid)),
                0.0,
                "gradient at invalid pixels"
            );
            continue;
        }
        // Quoted f32-vs-f64: weights 1.5e-6 abs (1.1e-7 of max), floors rel 1.3e-7; loss rel
        // 5e-8. Tolerances: 1e-6 of max, atol 1e-6, loss rtol 1e-5 (README).
        // Observed: floors 2.1e-7 of max, weights 2.1e-7 of max (2.9e-6 abs at 13.6, 2 ulp),
        // aligned 0, loss_map 1.1e-8, loss rel 6.9e-8.
        check_rel_max(
            "point_loss weight_floor",
            &host(&dw.floor),
            &g.f32("output.weight_floor"),
            1e-6,
            None,
        );
        check_rel_max(
            "point_loss weights",
            &host(&dw.weights),
            &g.f32("output.weights"),
            1e-6,
            None,
        );
        check_abs(
            "point_loss aligned_points",
            &host(&out.aligned),
            &g.f32("output.aligned_points"),
            1e-6,
            None,
        );
        check_abs(
            "point_loss loss_map",
            &host(&out.loss_map),
            &g.f32("output.loss_map"),
            1e-6,
            None,
        );
        check_scalar(
            "point_loss local_pts_loss",
            scalar(&out.loss),
            g.scalar("output.local_pts_loss"),
            1e-5,
        );
    }
}

#[test]
fn golden_normal_loss() {
    let g = Golden::open("normal_loss");
    for device in [Device::flex(), Device::flex().autodiff()] {
        let grad_run = device.is_autodiff();
        let mask = g.mask::<4>("input.mask", &device);
        let pts = g.tensor::<5>("input.points", &device);
        let pts = if grad_run { pts.require_grad() } else { pts };
        let tgt = g.tensor::<5>("input.points_tgt", &device);
        let out = normal_loss(pts.clone(), &tgt, &mask);
        if grad_run {
            let grads = out.loss.backward();
            let grad = host(&pts.grad(&grads).expect("gradient"));
            // Quoted f32-vs-f64 1.5e-7 of max|grad|; README float32 check 5e-4. Observed: 1.6e-7.
            check_rel_max(
                "normal_loss grad.points",
                &grad,
                &g.f32("grad.points"),
                5e-4,
                None,
            );
            assert!(grad.iter().all(|v| v.is_finite()));
            continue;
        }
        check_exact(
            "normal_loss not_edge",
            &host_bool(&out.not_edge),
            &g.bools("output.not_edge"),
        );
        check_exact(
            "normal_loss normal_mask",
            &host_bool(&out.normal_mask),
            &g.bools("output.normal_mask"),
        );
        let cell_mask = g.bools("output.cell_mask");
        check_exact(
            "normal_loss cell_mask",
            &host_bool(&out.cell_mask),
            &cell_mask,
        );
        // Normals: products of point differences, a few ulp of their magnitude: 1e-6 of max.
        // Observed: 3.1e-7 of max (both). Masks: exact.
        check_rel_max(
            "normal_loss normals_pred",
            &host(&out.normals_pred),
            &g.f32("output.normals_pred"),
            1e-6,
            None,
        );
        check_rel_max(
            "normal_loss normals_tgt",
            &host(&out.normals_target),
            &g.f32("output.normals_tgt"),
            1e-6,
            None,
        );
        // Quoted f32-vs-f64 on valid cells 1.3e-7 rad; README check 1e-5 rad. Observed 1.2e-7.
        check_abs(
            "normal_loss angle[cell_mask]",
            &host(&out.angle),
            &g.f32("output.angle"),
            1e-5,
            Some(&cell_mask),
        );
        // Quoted 5e-7 abs for cell_loss; 4 terms with |f'| <= 1 and the angle tolerance: 4e-5.
        // Observed 4.8e-7.
        check_abs(
            "normal_loss cell_loss",
            &host(&out.cell_loss),
            &g.f32("output.cell_loss"),
            4e-5,
            None,
        );
        // Quoted rel 9.8e-8 (rel 1.8e-7 in the total); rtol 1e-5. Observed 0.
        check_scalar(
            "normal_loss normal_loss",
            scalar(&out.loss),
            g.scalar("output.normal_loss"),
            1e-5,
        );
    }
}

#[test]
fn golden_camera_loss() {
    let g = Golden::open("camera_loss");
    let [_, n, _, _]: [usize; 4] = dims(&g, "input.pred_camera_poses");
    let pairs = camera_pairs(n);
    let pi: Vec<usize> = pairs.iter().map(|p| p.0).collect();
    let pj: Vec<usize> = pairs.iter().map(|p| p.1).collect();
    let as_usize = |v: Vec<i64>| v.into_iter().map(|x| x as usize).collect::<Vec<_>>();
    check_exact("camera pair_i", &pi, &as_usize(g.i64("output.pair_i")));
    check_exact("camera pair_j", &pj, &as_usize(g.i64("output.pair_j")));
    for device in [Device::flex(), Device::flex().autodiff()] {
        let grad_run = device.is_autodiff();
        let pred = g.tensor::<4>("input.pred_camera_poses", &device);
        let pred = if grad_run { pred.require_grad() } else { pred };
        let out = camera_loss(
            pred.clone(),
            g.tensor("input.target_camera_poses", &device),
            &g.tensor("input.scale", &device),
        );
        if grad_run {
            let grads = out.loss.backward();
            let grad = host(&pred.grad(&grads).expect("gradient"));
            // Quoted f32-vs-f64 5.2e-5 of max|grad| (acos near 1 amplifies rounding); README
            // check 5e-4. All 4x4 entries (the bottom row has a gradient too).
            // Observed: 3.6e-5 of max|grad|.
            check_rel_max(
                "camera_loss grad.pred_camera_poses",
                &grad,
                &g.f32("grad.pred_camera_poses"),
                5e-4,
                None,
            );
            continue;
        }
        check_abs(
            "camera pred_pose_scaled",
            &host(&out.pred_scaled),
            &g.f32("output.pred_pose_scaled"),
            1e-6,
            None,
        );
        // Quoted f32-vs-f64 rel_pred 1e-7; atol 1e-6. Observed: scaled poses 0, rel 1.2e-7,
        // t 1.2e-7 / 1.5e-8, rot_cos 1.2e-7 (1 ulp). Pairs: exact.
        check_abs(
            "camera rel_pred",
            &host(&out.rel_pred),
            &g.f32("output.rel_pred"),
            1e-6,
            None,
        );
        check_abs(
            "camera rel_target",
            &host(&out.rel_target),
            &g.f32("output.rel_target"),
            1e-6,
            None,
        );
        check_abs(
            "camera t_pred",
            &host(&out.t_pred),
            &g.f32("output.t_pred"),
            1e-6,
            None,
        );
        check_abs(
            "camera t_target",
            &host(&out.t_target),
            &g.f32("output.t_target"),
            1e-6,
            None,
        );
        check_abs(
            "camera rot_cos",
            &host(&out.rot_cos),
            &g.f32("output.rot_cos"),
            1e-6,
            None,
        );
        // Quoted 2.1e-6 rad (acos at cos ~ 0.9998 turns 1 ulp of cos into ~3e-6 rad): 1e-5 rad.
        // Observed 3.8e-6 rad (1 ulp of cos).
        check_abs(
            "camera rot_err",
            &host(&out.rot_err),
            &g.f32("output.rot_err"),
            1e-5,
            None,
        );
        // Quoted rel: trans 5.9e-8, rot 4.3e-6 (abs 3.1e-7), camera 9.6e-7. rot_loss is a mean of
        // the rot_err above, so it gets 3e-5 relative (1e-5 rad / its mean 0.07 / 5); the others 1e-5.
        // Observed rel: trans 0, rot 9.3e-6, camera 2.0e-6. Against the float64 reference our
        // rot_loss is off by 5.1e-6 rel, the reference's float32 by 4.3e-6 (opposite sides).
        check_scalar(
            "camera trans_loss",
            scalar(&out.trans_loss),
            g.scalar("output.trans_loss"),
            1e-5,
        );
        check_scalar(
            "camera rot_loss",
            scalar(&out.rot_loss),
            g.scalar("output.rot_loss"),
            3e-5,
        );
        check_scalar(
            "camera camera_loss",
            scalar(&out.loss),
            g.scalar("output.camera_loss"),
            1e-5,
        );
        // As accurate as the reference's float32: within 1e-5 of the float64 values too.
        check_scalar(
            "camera rot_loss vs fp64",
            scalar(&out.rot_loss),
            g.scalar("output_fp64.rot_loss"),
            1e-5,
        );
        check_scalar(
            "camera camera_loss vs fp64",
            scalar(&out.loss),
            g.scalar("output_fp64.camera_loss"),
            1e-5,
        );
    }
}

#[test]
fn golden_conf_loss() {
    let g = Golden::open("conf_loss");
    let dev = Device::flex();
    let run = |device: &Device| {
        let logits = g.tensor::<5>("input.pred_conf", device);
        let logits = if device.is_autodiff() {
            logits.require_grad()
        } else {
            logits
        };
        let out = confidence_loss(
            logits.clone(),
            &g.tensor("input.target_conf", device),
            &g.tensor("input.aligned_points", device),
            &g.tensor("input.points_tgt", device),
            &g.mask("input.mask", device),
        );
        (logits, out)
    };
    let (_, out) = run(&dev);
    check_exact(
        "conf labels",
        &host(&out.labels.labels),
        &g.f32("output.labels"),
    );
    // Per-pixel maps at every pixel (invalid ones included); a few ulp: 1e-6 of max.
    // Observed: point error 6.5e-8, bce 3.4e-8, l1 1.2e-7, combined 4.3e-8 of max. Labels exact.
    check_rel_max(
        "conf point_error_mean",
        &host(&out.labels.point_error),
        &g.f32("output.point_error_mean"),
        1e-6,
        None,
    );
    check_rel_max(
        "conf bce",
        &host(&out.bce_map),
        &g.f32("output.bce"),
        1e-6,
        None,
    );
    check_rel_max(
        "conf l1",
        &host(&out.l1_map),
        &g.f32("output.l1"),
        1e-6,
        None,
    );
    check_rel_max(
        "conf combined",
        &host(&out.hybrid_map),
        &g.f32("output.combined"),
        1e-6,
        None,
    );
    // Quoted rel: hybrid 1.4e-8, bce 1.2e-7, l1 7.7e-8; rtol 1e-5 (statistics 1e-6 / 1e-5).
    // Observed rel: hybrid 1.1e-7, bce 0, l1 1.1e-7, pos_ratio 0, pred_mean 9.2e-8, bce_weight 0.
    check_scalar(
        "conf conf_loss_hybrid",
        scalar(&out.hybrid),
        g.scalar("output.conf_loss_hybrid"),
        1e-5,
    );
    check_scalar(
        "conf conf_loss_bce",
        scalar(&out.bce),
        g.scalar("output.conf_loss_bce"),
        1e-5,
    );
    check_scalar(
        "conf conf_loss_l1",
        scalar(&out.l1),
        g.scalar("output.conf_loss_l1"),
        1e-5,
    );
    check_scalar(
        "conf conf_pos_ratio",
        scalar(&out.pos_ratio),
        g.scalar("output.conf_pos_ratio"),
        1e-6,
    );
    check_scalar(
        "conf conf_pred_mean",
        scalar(&out.pred_mean),
        g.scalar("output.conf_pred_mean"),
        1e-5,
    );
    check_scalar(
        "conf conf_bce_weight",
        scalar(&out.bce_weight),
        g.scalar("output.conf_bce_weight"),
        1e-5,
    );

    for (mode, key) in [
        (ConfidenceMode::Hybrid, "grad.pred_conf_hybrid"),
        (ConfidenceMode::Bce, "grad.pred_conf_bce"),
        (ConfidenceMode::L1, "grad.pred_conf_l1"),
    ] {
        let (logits, out) = run(&dev.clone().autodiff());
        let grads = out.get(mode).backward();
        let grad = host(&logits.grad(&grads).expect("gradient"));
        // Quoted f32-vs-f64 1.7e-7 to 3.2e-7 of max|grad|; tolerance 1e-5 of max|grad| (tighter
        // than the README's 5e-4: no long sums here).
        check_rel_max(&format!("conf {key}"), &grad, &g.f32(key), 1e-5, None);
    }
}

// ---------------------------------------------------------------------------------------------
// The whole chain.

fn total_inputs(g: &Golden, device: &Device, grad: bool) -> (StudentPrediction, TeacherTarget) {
    let track = |t: Tensor<5>| if grad { t.require_grad() } else { t };
    let poses: Tensor<4> = g.tensor("input.pred_camera_poses", device);
    (
        StudentPrediction {
            local_points: track(g.tensor("input.pred_local_points", device)),
            conf: track(g.tensor("input.pred_conf", device)),
            camera_poses: if grad { poses.require_grad() } else { poses },
        },
        TeacherTarget {
            local_points: g.tensor("input.target_local_points", device),
            conf: g.tensor("input.target_conf", device),
            camera_poses: g.tensor("input.target_camera_poses", device),
            mask: g.mask("input.mask", device),
        },
    )
}

#[test]
fn golden_total_loss_values() {
    let g = Golden::open("total_loss");
    let dev = Device::flex();
    let (student, teacher) = total_inputs(&g, &dev, false);
    let base = LossWeights::ott3r_base();
    let t = ott3r_loss(&student, &teacher, &base);
    // s*: the chain recomputes it from our normalized points (1 ulp from the reference's at
    // most), so rtol 1e-6 (README). Observed 5.9e-8 (1 ulp in one sample).
    check_rel_max(
        "total scale",
        &host(&t.scale),
        &g.f32("output.scale"),
        1e-6,
        None,
    );
    // Quoted f32-vs-f64 rel: local 4e-8, normal 1.8e-7, camera 9.2e-7, trans 1.6e-8, rot
    // 4.3e-6, conf 1.4e-8..1.2e-7, total 4.4e-7. rtol 1e-5 (rot_loss 3e-5, see the camera test).
    // Observed rel: local 6.9e-8, normal 1.1e-7, camera 2.0e-6, trans 0, rot 9.3e-6, conf
    // 1.1e-7 / bce 0 / l1 1.1e-7, stats <= 9.2e-8, total 9.6e-7, paper weights 6.2e-7,
    // base+bce 9.4e-7, base+l1 1.2e-6.
    for (name, ours, key, rtol) in [
        (
            "local_pts_loss",
            &t.local_pts_loss,
            "output.local_pts_loss",
            1e-5,
        ),
        ("normal_loss", &t.normal_loss, "output.normal_loss", 1e-5),
        ("camera_loss", &t.camera_loss, "output.camera_loss", 1e-5),
        ("trans_loss", &t.trans_loss, "output.trans_loss", 1e-5),
        ("rot_loss", &t.rot_loss, "output.rot_loss", 3e-5),
        ("conf_loss", &t.conf_loss, "output.conf_loss", 1e-5),
        (
            "conf_loss_bce",
            &t.conf_loss_bce,
            "output.conf_loss_bce",
            1e-5,
        ),
        ("conf_loss_l1", &t.conf_loss_l1, "output.conf_loss_l1", 1e-5),
        (
            "conf_pos_ratio",
            &t.conf_pos_ratio,
            "output.conf_pos_ratio",
            1e-6,
        ),
        (
            "conf_pred_mean",
            &t.conf_pred_mean,
            "output.conf_pred_mean",
            1e-5,
        ),
        (
            "conf_bce_weight",
            &t.conf_bce_weight,
            "output.conf_bce_weight",
            1e-5,
        ),
        ("total_loss", &t.total, "output.total_loss", 1e-5),
    ] {
        check_scalar(&format!("total {name}"), scalar(ours), g.scalar(key), rtol);
    }
    assert_eq!(scalar(&t.conf_loss), scalar(&t.conf_loss_hybrid));
    for (name, weights, key) in [
        (
            "total_paper_weights",
            LossWeights::default(),
            "output.total_paper_weights",
        ),
        (
            "total_base_bce",
            LossWeights {
                confidence_mode: ConfidenceMode::Bce,
                ..base
            },
            "output.total_base_bce",
        ),
        (
            "total_base_l1",
            LossWeights {
                confidence_mode: ConfidenceMode::L1,
                ..base
            },
            "output.total_base_l1",
        ),
    ] {
        let other = ott3r_loss(&student, &teacher, &weights);
        check_scalar(
            &format!("total {name}"),
            scalar(&other.total),
            g.scalar(key),
            1e-5,
        );
    }
    let logged = t.scalars();
    assert_eq!(logged.len(), 13);
    assert!(logged.iter().all(|(_, v)| v.is_finite()));

    // The pivot element of each sample, recomputed through the chain, is the golden one.
    let mask = &teacher.mask;
    let pred = normalize_prediction(
        student.local_points.clone(),
        student.camera_poses.clone(),
        mask,
    );
    let tgt = normalize_target(
        teacher.local_points.clone(),
        teacher.camera_poses.clone(),
        mask,
    );
    let dw = depth_weights(&tgt.points, mask);
    let roe = roe_scale(&pred.points, &tgt.points, &dw.weights, mask);
    let pivot = golden_pivot_mask_like(&g, &roe);
    check_exact("total pivot_mask", &pivot, &g.bools("output.pivot_mask"));
}

/// Our pivot elements as a `[B, N, H, W, 3]` mask.
fn golden_pivot_mask_like(g: &Golden, roe: &RoeScale) -> Vec<bool> {
    let len = g.bools("output.pivot_mask").len();
    let per_sample = len / roe.samples.len();
    let mut m = vec![false; len];
    for (s, sample) in roe.samples.iter().enumerate() {
        let (p, c) = (
            sample.pivot_pixel.expect("pivot"),
            sample.pivot_coord.expect("pivot"),
        );
        m[s * per_sample + p * 3 + c] = true;
    }
    m
}

#[test]
fn golden_total_loss_gradients() {
    let g = Golden::open("total_loss");
    let dev = Device::flex().autodiff();
    let base = LossWeights::ott3r_base();
    let not_pivot: Vec<bool> = g.bools("output.pivot_mask").iter().map(|&p| !p).collect();
    let invalid: Vec<bool> = g.bools("input.mask").iter().map(|&v| !v).collect();
    type Pick = fn(&LossTerms) -> Tensor<1>;
    let terms: [(&str, Pick); 7] = [
        ("local_pts_loss", |t| t.local_pts_loss.clone()),
        ("normal_loss", |t| t.normal_loss.clone()),
        ("camera_loss", |t| t.camera_loss.clone()),
        ("conf_loss_hybrid", |t| t.conf_loss_hybrid.clone()),
        ("conf_loss_bce", |t| t.conf_loss_bce.clone()),
        ("conf_loss_l1", |t| t.conf_loss_l1.clone()),
        ("total", |t| t.total.clone()),
    ];
    let mut compared = 0;
    for (term, pick) in terms {
        // A fresh graph per term: backward consumes it.
        let (student, teacher) = total_inputs(&g, &dev, true);
        let out = ott3r_loss(&student, &teacher, &base);
        let grads = pick(&out).backward();
        let inputs: [(&str, Vec<f32>); 3] = [
            (
                "pred_local_points",
                student
                    .local_points
                    .grad(&grads)
                    .map(|t| host(&t))
                    .unwrap_or_default(),
            ),
            (
                "pred_conf",
                student
                    .conf
                    .grad(&grads)
                    .map(|t| host(&t))
                    .unwrap_or_default(),
            ),
            (
                "pred_camera_poses",
                student
                    .camera_poses
                    .grad(&grads)
                    .map(|t| host(&t))
                    .unwrap_or_default(),
            ),
        ];
        for (input, grad) in inputs {
            let key = format!("grad.{term}.{input}");
            if !g.tensors.contains_key(&key) {
                // The golden file omits pairs that are identically zero.
                assert!(
                    grad.iter().all(|&v| v == 0.0),
                    "{key}: golden says zero, ours is not"
                );
                continue;
            }
            let want = g.f32(&key);
            compared += 1;
            // Quoted f32-vs-f64 (relative to max|grad|): points 1.2e-4 outside pivot_mask,
            // poses 5.2e-5, logits 1.4e-7; README float32 check 5e-4 (logits: 1e-5).
            // Observed (of max|grad|): local_pts 4.1e-7, normal 8.2e-6, camera->points 1.2e-6,
            // camera->poses 3.6e-5, conf hybrid/bce/l1 1.7e-7 / 1.1e-7 / 3.7e-7, total->points
            // 7.4e-6, total->logits 1.4e-7, total->poses 3.6e-5.
            match input {
                "pred_local_points" => {
                    check_rel_max(&key, &grad, &want, 5e-4, Some(&not_pivot));
                    let inv = per_coord(&invalid);
                    assert_eq!(
                        max_abs(&grad, Some(&inv)),
                        0.0,
                        "{key}: gradient at invalid pixels"
                    );
                }
                "pred_conf" => {
                    check_rel_max(&key, &grad, &want, 1e-5, None);
                    assert_eq!(
                        max_abs(&grad, Some(&invalid)),
                        0.0,
                        "{key}: gradient at invalid pixels"
                    );
                }
                _ => {
                    check_rel_max(&key, &grad, &want, 5e-4, None);
                }
            }
        }
    }
    assert_eq!(
        compared,
        g.names("grad.").len(),
        "every golden gradient compared"
    );
}

// ---------------------------------------------------------------------------------------------
// Known answers.

/// Student = teacher: the point and translation terms vanish, s* = 1; the normal and rotation
/// terms do not vanish but take their floor values, because the reference clamps the normal
/// angle to >= 1 degree and the rotation cosine to <= 1 − 1e-6.
#[test]
fn identical_student_and_teacher() {
    let g = Golden::open("total_loss");
    let dev = Device::flex();
    let (_, teacher) = total_inputs(&g, &dev, false);
    let clean = sanitize_target(teacher.local_points.clone());
    let student = StudentPrediction {
        local_points: clean.clone(),
        conf: g.tensor("input.pred_conf", &dev),
        camera_poses: teacher.camera_poses.clone(),
    };
    let t = ott3r_loss(&student, &teacher, &LossWeights::ott3r_base());
    check_exact(
        "identical: scale",
        &host(&t.scale),
        &vec![1.0f32; t.scale.dims()[0]],
    );
    assert_eq!(scalar(&t.local_pts_loss), 0.0, "point loss");
    assert_eq!(scalar(&t.trans_loss), 0.0, "translation loss");

    // Normal: every valid term is f(1°) = 0.5 (1°)² / 3° = π / 1080.
    let normal = normal_loss(clean.clone(), &clean, &teacher.mask);
    let valid_terms = host_bool(&normal.cell_mask).iter().filter(|&&v| v).count() as f64;
    let [b, n, h, w, _] = clean.dims();
    let expected = valid_terms * std::f64::consts::PI
        / 1080.0
        / ((b * n * (h - 1) * (w - 1)) as f64 * (4 * h.max(w)) as f64);
    check_scalar(
        "identical: normal loss = floor",
        scalar(&t.normal_loss),
        expected,
        1e-5,
    );

    // Rotation: every pair has cos clamped to 1 − 1e-6.
    let floor = ((1.0 - 1e-6f64) as f32).acos() as f64;
    check_scalar(
        "identical: rot loss = acos(1 - 1e-6)",
        scalar(&t.rot_loss),
        floor,
        1e-4,
    );
    check_scalar(
        "identical: camera loss",
        scalar(&t.camera_loss),
        floor,
        1e-4,
    );
}

#[test]
fn scale_recovers_known_scale() {
    // Weighted median of the ratios: with equal weights and |x| = 1 it is the lower median.
    let fit = align_scale(&[1.0, 1.0, 1.0, 1.0], &[1.0, 2.0, 3.0, 10.0], &[1.0; 4]);
    assert_eq!((fit.a, fit.pivot, fit.search_position), (2.0, 1, 1));
    // A heavy weight wins.
    let fit = align_scale(&[1.0, 1.0, 1.0], &[1.0, 2.0, 3.0], &[1.0, 1.0, 5.0]);
    assert_eq!(fit.a, 3.0);

    // target = k · pred exactly (k a power of two, so every ratio is exactly k): s* = |k|.
    let g = Golden::open("total_loss");
    let dev = Device::flex();
    let mask = g.mask::<4>("input.mask", &dev);
    let pred: Tensor<5> = g.tensor("input.pred_local_points", &dev);
    let [b, ..] = pred.dims();
    let weights = depth_weights(
        &sanitize_target(g.tensor("input.target_local_points", &dev)),
        &mask,
    )
    .weights;
    for k in [0.5f32, 4.0, -0.25] {
        let roe = roe_scale(&pred, &pred.clone().mul_scalar(k), &weights, &mask);
        check_exact(
            &format!("s* for target = {k} pred"),
            &host(&roe.scale),
            &vec![k.abs(); b],
        );
        assert!(roe.samples.iter().all(|s| s.scale_raw == k));
    }
    // A non-power-of-two scale is recovered to float32 rounding of the ratios.
    let roe = roe_scale(&pred, &pred.clone().mul_scalar(1.37), &weights, &mask);
    check_rel_max(
        "s* for target = 1.37 pred",
        &host(&roe.scale),
        &vec![1.37f32; b],
        2e-7,
        None,
    );

    // No valid pixel: s* = 1.
    let none = mask.clone().bool_and(mask.clone().bool_not());
    let roe = roe_scale(&pred, &pred, &weights, &none);
    check_exact(
        "s* without valid pixels",
        &host(&roe.scale),
        &vec![1.0f32; b],
    );
}

#[test]
fn empty_batch_gives_zero_loss_with_gradients() {
    let g = Golden::open("total_loss");
    let dev = Device::flex().autodiff();
    let (student, mut teacher) = total_inputs(&g, &dev, true);
    teacher.mask = teacher
        .mask
        .clone()
        .bool_and(teacher.mask.clone().bool_not());
    let t = ott3r_loss(&student, &teacher, &LossWeights::default());
    assert_eq!(scalar(&t.total), 0.0);
    let grads = t.total.backward();
    let grad = host(
        &student
            .local_points
            .grad(&grads)
            .expect("graph stays connected"),
    );
    assert!(grad.iter().all(|&v| v == 0.0));
}

#[test]
fn loss_weights_defaults() {
    let paper = LossWeights::default();
    assert_eq!(
        (paper.normal, paper.camera, paper.confidence),
        (1.0, 0.1, 0.05)
    );
    assert_eq!(paper.confidence_mode, ConfidenceMode::Hybrid);
    let base = LossWeights::ott3r_base();
    assert_eq!(
        (base.normal, base.camera, base.confidence),
        (1.0, 0.2, 0.05)
    );
}
