//! The training loop: schedule, loss decrease, clipping, accumulation, exact resume, weight
//! round trip, and refusal of non-finite batches. A very small student (2 views at 28 x 42
//! pixels) and a fabricated teacher: a tilted plane seen by two cameras with known poses.
#![cfg(feature = "autodiff")]

use std::path::PathBuf;

use burn::tensor::DType;
use burn::tensor::Device;
use ott3r_nn::loss::LossWeights;
use ott3r_nn::train::{lr_at, Batch, Placement, TrainConfig, TrainError, Trainer};
use ott3r_nn::{load_pi3, Pi3Config};

const H: usize = 28;
const W: usize = 42;
const N: usize = 2;

/// `student_tiny` with shallower stacks and the decoder at the encoder's width (96, so no
/// `encoder_proj`: `Pi3Config::validate`, which `load_pi3` calls, rejects differing widths),
/// so a step takes milliseconds.
fn model() -> Pi3Config {
    let mut c = Pi3Config::student_tiny();
    c.encoder.blocks.depth = 2;
    c.decoder.blocks.depth = 2;
    c.decoder.blocks.embed_dim = 96;
    c.head_decoders.in_dim = 192;
    c.head_decoders.blocks.depth = 1;
    c
}

/// `student_tiny` itself (with `encoder_proj`), shallower.
fn model_with_proj() -> Pi3Config {
    let mut c = Pi3Config::student_tiny();
    c.encoder.blocks.depth = 2;
    c.decoder.blocks.depth = 2;
    c.head_decoders.blocks.depth = 1;
    c
}

fn cfg() -> TrainConfig {
    TrainConfig {
        lr: 1e-3,
        min_lr: 1e-4,
        warmup_steps: 2,
        total_steps: 30,
        weight_decay: 0.01,
        betas: (0.9, 0.95),
        eps: 1e-8,
        grad_clip: 1.0,
        accumulation: 1,
        loss: LossWeights::ott3r_base(),
    }
}

/// One sample: two views of the plane `z = d + tilt · x` (camera 0 frame), camera 1 shifted by
/// `baseline` along x and yawed slightly; images are a smooth function of depth and pixel.
/// A few pixels are invalid (NaN points there, as the teacher cache stores them).
fn sample(d: f32, tilt: f32, baseline: f32) -> Batch {
    let f = 30.0f32;
    let (cx, cy) = (W as f32 / 2.0, H as f32 / 2.0);
    let mut imgs = vec![0.0; N * 3 * H * W];
    let mut pts = vec![0.0; N * H * W * 3];
    let mut conf = vec![0.0; N * H * W];
    let mut mask = vec![true; N * H * W];
    let mut poses = vec![0.0; N * 16];
    for v in 0..N {
        let yaw = 0.05 * v as f32;
        let (s, c) = yaw.sin_cos();
        let t = [baseline * v as f32, 0.0, 0.0];
        let r = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]];
        for i in 0..3 {
            for j in 0..3 {
                poses[v * 16 + i * 4 + j] = r[i][j];
            }
            poses[v * 16 + i * 4 + 3] = t[i];
        }
        poses[v * 16 + 15] = 1.0;
        for y in 0..H {
            for x in 0..W {
                let p = (v * H + y) * W + x;
                let (rx, ry) = ((x as f32 - cx) / f, (y as f32 - cy) / f);
                // Depth along the ray where it meets the plane (approximately, per view).
                let z = d / (1.0 - tilt * rx) + 0.1 * v as f32;
                pts[3 * p..3 * p + 3].copy_from_slice(&[rx * z, ry * z, z]);
                conf[p] = 0.5 + 0.4 * ((x + y) % 5) as f32 / 5.0;
                for ch in 0..3 {
                    let val =
                        0.5 + 0.4 * ((z * (ch + 1) as f32).sin() * (rx * 3.0 + ch as f32).cos());
                    imgs[((v * 3 + ch) * H + y) * W + x] = val;
                }
                if (x * 7 + y * 3 + v) % 37 == 0 {
                    mask[p] = false;
                    pts[3 * p..3 * p + 3].copy_from_slice(&[f32::NAN; 3]);
                }
            }
        }
    }
    Batch {
        b: 1,
        n: N,
        h: H,
        w: W,
        imgs,
        local_points: pts,
        conf,
        mask,
        poses,
    }
}

/// Samples stacked along B.
fn stack(parts: &[Batch]) -> Batch {
    let mut out = parts[0].clone();
    out.b = parts.len();
    for p in &parts[1..] {
        out.imgs.extend_from_slice(&p.imgs);
        out.local_points.extend_from_slice(&p.local_points);
        out.conf.extend_from_slice(&p.conf);
        out.mask.extend_from_slice(&p.mask);
        out.poses.extend_from_slice(&p.poses);
    }
    out
}

fn total(terms: &[(&'static str, f64)]) -> f64 {
    terms.iter().find(|t| t.0 == "total").unwrap().1
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ott3r-train-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn flat(t: &Trainer) -> Vec<f32> {
    t.named_params().into_iter().flat_map(|(_, v)| v).collect()
}

#[test]
fn lr_schedule() {
    let c = TrainConfig {
        lr: 1e-3,
        min_lr: 1e-5,
        warmup_steps: 4,
        total_steps: 14,
        ..cfg()
    };
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-15 * b.abs().max(1e-300);
    // Warmup: lr · (s + 1) / W.
    assert!(close(lr_at(&c, 0), 0.25e-3));
    assert!(close(lr_at(&c, 1), 0.5e-3));
    assert!(close(lr_at(&c, 3), 1e-3));
    // Cosine: peak at W, half-way at (W + T) / 2, floor at T and after.
    assert!(close(lr_at(&c, 4), 1e-3));
    assert!(close(lr_at(&c, 9), 1e-5 + (1e-3 - 1e-5) * 0.5));
    assert!(close(lr_at(&c, 14), 1e-5));
    assert!(close(lr_at(&c, 100), 1e-5));
    // Monotone decay after warmup.
    for s in 4..14 {
        assert!(lr_at(&c, s + 1) < lr_at(&c, s));
    }
    // No warmup: the first step already uses the peak.
    let c0 = TrainConfig {
        warmup_steps: 0,
        ..c
    };
    assert!(close(lr_at(&c0, 0), 1e-3));
}

#[test]
fn fresh_weights_follow_the_seed() {
    let a = flat(&Trainer::new(&model(), cfg(), 7));
    let b = flat(&Trainer::new(&model(), cfg(), 7));
    let c = flat(&Trainer::new(&model(), cfg(), 8));
    assert_eq!(a, b);
    assert_ne!(a, c);
}

#[test]
fn loss_decreases_on_a_fixed_batch() {
    let batch = sample(2.0, 0.3, 0.2);
    let c = TrainConfig {
        warmup_steps: 3,
        total_steps: 30,
        min_lr: 1e-3,
        ..cfg()
    };
    let mut t = Trainer::new(&model(), c, 1);
    let first = t.step(std::slice::from_ref(&batch)).unwrap();
    for _ in 1..30 {
        let s = t.step(std::slice::from_ref(&batch)).unwrap();
        assert!(s.total().is_finite() && s.grad_norm.is_finite());
    }
    assert_eq!(t.steps_done(), 30);
    let last = total(&t.eval_loss(&batch).unwrap());
    println!(
        "total loss: step 0 {} -> after 30 steps {last}",
        first.total()
    );
    assert!(last < 0.7 * first.total(), "{} -> {last}", first.total());
}

/// With ε ≫ |g| the first AdamW update is `u = −lr · g / (|g| + ε)` (wd 0), so
/// `‖u‖ ≤ lr · ‖g_clipped‖ / ε ≤ lr · clip / ε`.
#[test]
fn gradient_clipping_bounds_the_update() {
    let batch = sample(2.0, 0.3, 0.2);
    let base = TrainConfig {
        warmup_steps: 0,
        weight_decay: 0.0,
        eps: 1.0,
        ..cfg()
    };
    let run = |clip: f64| {
        let mut t = Trainer::new(
            &model(),
            TrainConfig {
                grad_clip: clip,
                ..base.clone()
            },
            3,
        );
        let before = flat(&t);
        let s = t.step(std::slice::from_ref(&batch)).unwrap();
        let du = flat(&t)
            .iter()
            .zip(&before)
            .map(|(a, b)| f64::from(a - b).powi(2))
            .sum::<f64>()
            .sqrt();
        (s.grad_norm, du)
    };
    let clip = 1e-4;
    let (norm, du) = run(clip);
    let (norm_free, du_free) = run(1e9);
    println!("grad norm {norm}, clipped update {du}, unclipped update {du_free}");
    assert_eq!(norm, norm_free, "grad_norm is reported before clipping");
    assert!(norm > 100.0 * clip);
    let bound = base.lr * clip / base.eps;
    // f32 rounding of the parameters (|p| ≤ a few) adds at most ~1e-7 per changed entry.
    assert!(
        du <= bound * 1.05,
        "update {du} exceeds lr·clip/eps = {bound}"
    );
    assert!(
        du >= 0.5 * bound,
        "update {du} far below the bound {bound}: clipping too strong?"
    );
    assert!(du_free > 10.0 * du);
}

/// Two micro-batches of B = 1 against one batch of B = 2 of the same samples. Every loss term
/// is a per-sample quantity averaged over the batch *when the samples have the same number of
/// valid pixels* (as here), except the confidence loss's BCE weight, a batch statistic; so the
/// averaged gradients agree up to float rounding with confidence weight 0. The update is
/// compared in the near-linear AdamW regime (ε ≫ |g|, wd 0) so it is proportional to g.
#[test]
fn accumulation_matches_the_big_batch() {
    let a = sample(2.0, 0.3, 0.2);
    let b = sample(3.0, -0.2, 0.3);
    assert_eq!(
        a.mask.iter().filter(|m| **m).count(),
        b.mask.iter().filter(|m| **m).count()
    );
    let loss = LossWeights {
        confidence: 0.0,
        ..LossWeights::ott3r_base()
    };
    let c = TrainConfig {
        warmup_steps: 0,
        weight_decay: 0.0,
        eps: 1.0,
        grad_clip: 1e9,
        loss,
        ..cfg()
    };
    // The same start for both, from a file: not from the seed, which other tests in this
    // process could disturb (burn's CPU RNG is process-global).
    let mut t1 = Trainer::new(&model(), c.clone(), 5);
    let dir = tempfile::tempdir().unwrap();
    t1.save_weights(&dir.path().join("w.safetensors")).unwrap();
    let mut t2 = Trainer::from_weights(
        &model(),
        &dir.path().join("w.safetensors"),
        TrainConfig {
            accumulation: 2,
            ..c
        },
    )
    .unwrap();
    let p0 = flat(&t1);
    let s1 = t1.step(&[stack(&[a.clone(), b.clone()])]).unwrap();
    let s2 = t2.step(&[a, b]).unwrap();
    let (u1, u2): (Vec<f64>, Vec<f64>) = flat(&t1)
        .iter()
        .zip(flat(&t2))
        .zip(&p0)
        .map(|((x, y), p)| (f64::from(x - p), f64::from(y - p)))
        .unzip();
    let max_u = u1.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let max_d = u1
        .iter()
        .zip(&u2)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
    let rel_norm = (s1.grad_norm - s2.grad_norm).abs() / s1.grad_norm;
    println!(
        "total {} vs {}, grad norm {} vs {} (rel {rel_norm:e}), max |Δupdate| {max_d:e} of max |update| {max_u:e}",
        s1.total(), s2.total(), s1.grad_norm, s2.grad_norm
    );
    assert!((s1.total() - s2.total()).abs() <= 1e-5 * s1.total());
    assert!(rel_norm <= 1e-4);
    assert!(max_d <= 1e-3 * max_u);
}

#[test]
fn resume_is_exact() {
    let batches = [
        sample(2.0, 0.3, 0.2),
        sample(3.0, -0.2, 0.3),
        sample(2.5, 0.1, 0.25),
    ];
    let c = TrainConfig {
        warmup_steps: 2,
        total_steps: 6,
        ..cfg()
    };
    let mb = |i: usize| std::slice::from_ref(&batches[i % 3]).to_vec();

    let mut straight = Trainer::new(&model(), c.clone(), 11);
    let s_all: Vec<_> = (0..6).map(|i| straight.step(&mb(i)).unwrap()).collect();

    let dir = tmp("resume").join("ckpt");
    let mut first = Trainer::new(&model(), c.clone(), 11);
    for i in 0..3 {
        first.step(&mb(i)).unwrap();
    }
    first.save_checkpoint(&dir).unwrap();
    // Saving twice replaces the checkpoint in place.
    first.save_checkpoint(&dir).unwrap();
    drop(first);
    let mut resumed = Trainer::load_checkpoint(&model(), c, &dir).unwrap();
    assert_eq!(resumed.steps_done(), 3);
    let s_res: Vec<_> = (3..6).map(|i| resumed.step(&mb(i)).unwrap()).collect();

    for (a, b) in s_all[3..].iter().zip(&s_res) {
        println!("step {}: total {} vs {}", a.step, a.total(), b.total());
        assert_eq!(a, b, "step {} differs after resume", a.step);
    }
    let (pa, pb) = (flat(&straight), flat(&resumed));
    let max = pa
        .iter()
        .zip(&pb)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
    println!("max |Δweight| after 6 steps: {max:e}");
    assert!(
        pa.iter().zip(&pb).all(|(x, y)| x.to_bits() == y.to_bits()),
        "weights differ, max {max:e}"
    );
    let _ = std::fs::remove_dir_all(dir.parent().unwrap());
}

#[test]
fn interrupted_save_falls_back_to_the_previous_checkpoint() {
    let root = tmp("fallback");
    let dir = root.join("ckpt");
    let mut t = Trainer::new(&model(), cfg(), 2);
    t.step(&[sample(2.0, 0.3, 0.2)]).unwrap();
    t.save_checkpoint(&dir).unwrap();
    // A crash between the two renames of the next save: only `ckpt.old` is complete.
    std::fs::rename(&dir, root.join("ckpt.old")).unwrap();
    let r = Trainer::load_checkpoint(&model(), cfg(), &dir).unwrap();
    assert_eq!(r.steps_done(), 1);
    assert_eq!(flat(&r), flat(&t));
    let err = Trainer::load_checkpoint(&model(), cfg(), &root.join("nothing"))
        .err()
        .unwrap();
    assert!(err.to_string().contains("state.json"), "{err}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn saved_weights_load_with_load_pi3() {
    let batch = sample(2.0, 0.3, 0.2);
    let mut t = Trainer::new(&model(), cfg(), 4);
    t.step(std::slice::from_ref(&batch)).unwrap();
    let root = tmp("weights");
    let path = root.join("student.safetensors");
    t.save_weights(&path).unwrap();
    let loaded = load_pi3(&model(), &path, &Device::flex()).unwrap();
    let a = loaded.forward_host(batch.imgs.clone(), 1, N, H, W).unwrap();
    let b = t.predict(&batch).unwrap();
    assert_eq!(a, b);
    // The trainer resumes from the same file as well.
    let t2 = Trainer::from_weights(&model(), &path, cfg()).unwrap();
    assert_eq!(flat(&t2), flat(&t));
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn non_finite_input_is_a_named_error() {
    let mut t = Trainer::new(&model(), cfg(), 6);
    let good = sample(2.0, 0.3, 0.2);
    t.step(std::slice::from_ref(&good)).unwrap();
    let before = flat(&t);
    let mut bad = good.clone();
    bad.imgs[17] = f32::NAN;
    let err = t.step(&[good.clone(), bad]).unwrap_err();
    println!("{err}");
    assert!(
        matches!(
            err,
            TrainError::Batch {
                step: 1,
                micro: 1,
                ..
            }
        ),
        "{err:?}"
    );
    let msg = err.to_string();
    assert!(
        msg.contains("step 1") && msg.contains("imgs") && msg.contains("NaN"),
        "{msg}"
    );
    // A valid pixel with a non-finite teacher point is refused too.
    let mut bad = good.clone();
    let p = bad.mask.iter().position(|m| *m).unwrap();
    bad.local_points[3 * p + 2] = f32::INFINITY;
    let err = t.step(&[bad]).unwrap_err();
    assert!(err.to_string().contains("local_points"), "{err}");
    // Nothing was updated.
    assert_eq!(t.steps_done(), 1);
    assert_eq!(flat(&t), before);
}

#[test]
fn student_with_encoder_proj_trains_and_resumes() {
    let m = model_with_proj();
    let batch = sample(2.0, 0.3, 0.2);
    let mut t = Trainer::new(&m, cfg(), 9);
    assert!(t
        .named_params()
        .iter()
        .any(|(n, _)| n == "encoder_proj.weight"));
    t.step(std::slice::from_ref(&batch)).unwrap();
    let root = tmp("proj");
    t.save_checkpoint(&root.join("c")).unwrap();
    let mut r = Trainer::load_checkpoint(&m, cfg(), &root.join("c")).unwrap();
    assert_eq!(
        t.step(std::slice::from_ref(&batch)).unwrap(),
        r.step(std::slice::from_ref(&batch)).unwrap()
    );
    assert_eq!(flat(&t), flat(&r));
    let _ = std::fs::remove_dir_all(&root);
}

/// A DINOv2-layout file (keys without `encoder.`, plus DINOv2's unused `mask_token`) made from
/// another seed's encoder: the encoder comes from the file, the rest from the trainer's seed.
#[test]
fn encoder_init_takes_every_encoder_tensor_from_a_dinov2_layout_file() {
    use ott3r_nn::safetensors::{write_safetensors, WriteData};
    let dir = tempfile::tempdir().unwrap();
    let m = model_with_proj();
    let donor = Trainer::new(&m, cfg(), 11).named_params();
    let shapes: std::collections::HashMap<String, Vec<usize>> =
        ott3r_nn::train::params::ParamLayout::discover(&m)
            .slots
            .iter()
            .map(|s| (s.name.clone(), s.file_shape.clone()))
            .collect();
    let write = |path: &std::path::Path, prefix: &str, skip: Option<&str>, bad: Option<&str>| {
        let mut t: Vec<(String, Vec<usize>, WriteData)> = donor
            .iter()
            .filter_map(|(n, v)| {
                n.strip_prefix("encoder.")
                    .map(|rest| (rest.to_string(), n, v))
            })
            .filter(|(rest, _, _)| Some(rest.as_str()) != skip)
            .map(|(rest, n, v)| {
                if Some(rest.as_str()) == bad {
                    (
                        format!("{prefix}{rest}"),
                        vec![v.len() + 1],
                        WriteData::F32(vec![0.0; v.len() + 1]),
                    )
                } else {
                    (
                        format!("{prefix}{rest}"),
                        shapes[n].clone(),
                        WriteData::F32(v.clone()),
                    )
                }
            })
            .collect();
        t.push((
            format!("{prefix}mask_token"),
            vec![1, 96],
            WriteData::F32(vec![0.5; 96]),
        ));
        write_safetensors(path, &t).unwrap();
    };
    let file = dir.path().join("dinov2_vits14_reg.safetensors");
    write(&file, "", None, None);
    let (t, init) = Trainer::with_encoder_init(&m, cfg(), 22, &file, "").unwrap();
    assert_eq!(init.ignored, vec!["mask_token".to_string()]);
    let fresh = Trainer::new(&m, cfg(), 22).named_params();
    let got = t.named_params();
    let n_enc = donor
        .iter()
        .filter(|(n, _)| n.starts_with("encoder."))
        .count();
    assert_eq!(init.loaded, n_enc);
    for ((name, v), ((_, d), (_, f))) in got.iter().zip(donor.iter().zip(&fresh)) {
        if name.starts_with("encoder.") {
            assert_eq!(v, d, "{name} comes from the file");
        } else {
            assert_eq!(v, f, "{name} keeps the seed's initialisation");
        }
    }
    // A nested checkpoint: the same tensors under a prefix.
    let nested = dir.path().join("dune.safetensors");
    write(&nested, "module.backbone.", None, None);
    let (t2, _) = Trainer::with_encoder_init(&m, cfg(), 22, &nested, "module.backbone.").unwrap();
    assert_eq!(t2.named_params(), got);
    // Every problem at once, by name and shape.
    let broken = dir.path().join("broken.safetensors");
    write(
        &broken,
        "",
        Some("blocks.0.attn.qkv.weight"),
        Some("norm.weight"),
    );
    let e = Trainer::with_encoder_init(&m, cfg(), 22, &broken, "")
        .err()
        .expect("must fail")
        .to_string();
    assert!(
        e.contains("blocks.0.attn.qkv.weight") && e.contains("missing"),
        "{e}"
    );
    assert!(e.contains("norm.weight") && e.contains("[97]"), "{e}");
    // The wrong prefix finds nothing.
    let e = Trainer::with_encoder_init(&m, cfg(), 22, &nested, "")
        .err()
        .expect("must fail")
        .to_string();
    assert!(e.contains("cls_token"), "{e}");
}

/// Two trainers from the same weights file.
fn twins(c: TrainConfig, seed: u64) -> (Trainer, Trainer, tempfile::TempDir) {
    let t1 = Trainer::new(&model(), c.clone(), seed);
    let dir = tempfile::tempdir().unwrap();
    t1.save_weights(&dir.path().join("w.safetensors")).unwrap();
    let t2 = Trainer::from_weights(&model(), &dir.path().join("w.safetensors"), c).unwrap();
    (t1, t2, dir)
}

#[test]
fn data_parallel_replicas_match_one_device() {
    // Micro-batch i on replica i mod 2, each in its own thread: the same step, bit for bit,
    // as accumulating both micro-batches on one device (two replicas sum one micro-batch
    // each, then the host adds them in order, exactly as one device does).
    let (a, b) = (sample(2.0, 0.3, 0.2), sample(3.0, -0.2, 0.3));
    let c = TrainConfig {
        accumulation: 2,
        ..cfg()
    };
    let (mut one, two, _dir) = twins(c, 8);
    let cpu = Device::flex();
    let mut two = two
        .place(&Placement {
            devices: vec![cpu.clone(), cpu],
            dtype: DType::F32,
        })
        .unwrap();
    assert_eq!(two.placement().devices.len(), 2);
    for _ in 0..2 {
        let s1 = one.step(&[a.clone(), b.clone()]).unwrap();
        let s2 = two.step(&[a.clone(), b.clone()]).unwrap();
        assert_eq!(s1, s2, "step statistics");
        assert_eq!(flat(&one), flat(&two), "parameters after step {}", s1.step);
    }
    // Three micro-batches over two replicas: replica 0 takes two of them.
    let s1 = one.step(&[a.clone(), b.clone(), a.clone()]).unwrap();
    let s2 = two.step(&[a.clone(), b.clone(), a]).unwrap();
    assert!(
        (s1.total() - s2.total()).abs() <= 1e-6 * s1.total(),
        "{} vs {}",
        s1.total(),
        s2.total()
    );
    assert!((s1.grad_norm - s2.grad_norm).abs() <= 1e-5 * s1.grad_norm);
    // Every replica holds the updated parameters: evaluation (replica 0) agrees.
    let (e1, e2) = (one.eval_loss(&b).unwrap(), two.eval_loss(&b).unwrap());
    assert!(
        (total(&e1) - total(&e2)).abs() <= 1e-4 * total(&e1),
        "{e1:?} vs {e2:?}"
    );
}

#[test]
fn bf16_steps_follow_f32_and_keep_f32_master_weights() {
    let cpu = Device::flex();
    assert!(
        cpu.supports_dtype(DType::BF16),
        "burn flex computes in bf16"
    );
    let batch = sample(2.0, 0.3, 0.2);
    let (mut f32t, bf, _dir) = twins(cfg(), 9);
    let mut bf = bf
        .place(&Placement {
            devices: vec![cpu],
            dtype: DType::BF16,
        })
        .unwrap();
    let (mut l32, mut l16) = (Vec::new(), Vec::new());
    for _ in 0..8 {
        let (s1, s2) = (
            f32t.step(std::slice::from_ref(&batch)).unwrap(),
            bf.step(std::slice::from_ref(&batch)).unwrap(),
        );
        l32.push(s1.total());
        l16.push(s2.total());
    }
    println!("f32 losses {l32:?}\nbf16 losses {l16:?}");
    // bf16 has 8 mantissa bits (relative step 2^-8 = 0.4%). From the same weights the first
    // loss agrees to about 1%; afterwards the two trajectories drift apart (measured: 9% at
    // step 8), so only their means are compared, and the bf16 loss must fall.
    assert!(
        (l32[0] - l16[0]).abs() <= 0.02 * l32[0],
        "first step: bf16 {} vs f32 {}",
        l16[0],
        l32[0]
    );
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!(
        (mean(&l32) - mean(&l16)).abs() <= 0.05 * mean(&l32),
        "mean loss: bf16 {} vs f32 {}",
        mean(&l16),
        mean(&l32)
    );
    assert!(
        l16[7] < 0.9 * l16[0],
        "bf16 training lowers the loss: {l16:?}"
    );
    // The master weights stay f32: not all of them are representable in bf16.
    let p = flat(&bf);
    let off_grid = p
        .iter()
        .filter(|x| f32::from_bits(x.to_bits() & 0xffff_0000) != **x)
        .count();
    assert!(
        off_grid > p.len() / 2,
        "{off_grid} of {} parameters carry more than bf16 precision",
        p.len()
    );
    // Integer dtypes are refused by name.
    let t = Trainer::new(&model(), cfg(), 1);
    match t.place(&Placement {
        devices: vec![Device::flex()],
        dtype: DType::I32,
    }) {
        Err(e) => assert!(e.to_string().contains("not a float type"), "{e}"),
        Ok(_) => panic!("an integer precision was accepted"),
    }
    match Trainer::new(&model(), cfg(), 1).place(&Placement {
        devices: vec![],
        dtype: DType::F32,
    }) {
        Err(e) => assert!(e.to_string().contains("no training device"), "{e}"),
        Ok(_) => panic!("an empty device list was accepted"),
    }
}

/// The gradient probe behind the training log's `gterm_*` and `grad_norm_*` columns: each
/// weighted term's gradient per parameter group is linear in its weight (the camera term's at
/// lambda_cam = 1 is ten times that at 0.1, the point term's unchanged), the camera term
/// reaches no confidence-head parameter, and the step's group norms make up its
/// global norm.
#[test]
fn term_gradient_probe_measures_each_term_per_group() {
    use ott3r_nn::train::{PARAM_GROUPS, PROBED_TERMS};
    let batch = sample(2.0, 0.3, 0.2);
    let at = |camera: f64| {
        let c = TrainConfig {
            loss: LossWeights {
                camera,
                ..LossWeights::default()
            },
            ..cfg()
        };
        Trainer::new(&model(), c, 5)
            .term_gradient_norms(&batch)
            .unwrap()
    };
    let (low, high) = (at(0.1), at(1.0));
    assert_eq!(low.len(), PROBED_TERMS.len() * PARAM_GROUPS.len());
    let get = |v: &[(&str, &str, f64)], t: &str, g: &str| {
        v.iter().find(|x| x.0 == t && x.1 == g).unwrap().2
    };
    for g in PARAM_GROUPS {
        let (l, h) = (get(&low, "camera", g), get(&high, "camera", g));
        assert!(
            (h - 10.0 * l).abs() <= 1e-4 * h.max(1e-12),
            "camera on {g}: {l} -> {h}"
        );
        assert_eq!(
            get(&low, "point", g),
            get(&high, "point", g),
            "point on {g}"
        );
    }
    // The confidence head is not in the camera loss (the point head is: the predicted
    // translations are normalised by the predicted points' mean norm).
    assert_eq!(
        get(&high, "camera", "conf"),
        0.0,
        "the camera term reached the confidence head"
    );
    for g in ["encoder", "decoder", "camera"] {
        assert!(
            get(&high, "camera", g) > 0.0,
            "the camera term does not reach {g}"
        );
    }
    let mut t = Trainer::new(&model(), cfg(), 5);
    let s = t.step(std::slice::from_ref(&batch)).unwrap();
    let sq: f64 = s.group_norms.iter().map(|(_, n)| n * n).sum();
    assert!(
        (sq.sqrt() - s.grad_norm).abs() <= 1e-6 * s.grad_norm,
        "{:?} vs {}",
        s.group_norms,
        s.grad_norm
    );
}

/// The camera term's weight in `recipes/7scenes-gt.yaml` (its `camera_weight:` line).
fn recipe_camera_weight() -> f64 {
    let recipe = include_str!("../../../../recipes/7scenes-gt.yaml");
    recipe
        .lines()
        .find_map(|l| l.trim().strip_prefix("camera_weight:"))
        .and_then(|v| v.split('#').next()?.trim().parse().ok())
        .expect("recipes/7scenes-gt.yaml: a `camera_weight: X` line")
}

/// Issue 17's camera-loss fix on one sample: at the paper's lambda_cam = 0.1 the camera term
/// is drowned by the point term in the shared trunk; at the recipe's weight it is not. Two
/// views whose true relative yaw is 0.5 rad, 40 steps from the same start:
///
/// - a head cut off from the loss (weight 0) stays at the one-pose error (measured 0.53 rad);
/// - the paper's weight is at 0.124 rad;
/// - the recipe's (1.0) is at 0.055 rad.
///
/// So the test asks the recipe's weight to bring the rotation term below a fifth of the
/// one-pose error (0.1 rad). It fails when the recipe goes back to 0.1, or when the gradients
/// stop reaching the head (the SVD orthogonalisation, the relative-pose target).
#[test]
fn the_recipes_camera_weight_fits_the_rotation_of_one_sample() {
    // No term but the camera's reads the poses, so the images and points need not follow them.
    let mut batch = sample(2.0, 0.3, 0.2);
    let yaw = 0.5f32;
    let (s, c) = yaw.sin_cos();
    batch.poses[16..16 + 12]
        .copy_from_slice(&[c, 0.0, s, 0.2, 0.0, 1.0, 0.0, 0.0, -s, 0.0, c, 0.0]);
    let fit = |camera: f64| {
        let c = TrainConfig {
            warmup_steps: 3,
            total_steps: 40,
            min_lr: 1e-3,
            loss: LossWeights {
                camera,
                ..LossWeights::ott3r_base()
            },
            ..cfg()
        };
        let mut t = Trainer::new(&model(), c, 1);
        for _ in 0..40 {
            t.step(std::slice::from_ref(&batch)).unwrap();
        }
        let terms = t.eval_loss(&batch).unwrap();
        terms.iter().find(|(k, _)| *k == "rot_loss").unwrap().1
    };
    let one_pose = f64::from(yaw);
    let cut_off = fit(0.0);
    assert!(
        cut_off > 0.8 * one_pose,
        "without the camera term the rotation term fell to {cut_off}: the test cannot tell"
    );
    let w = recipe_camera_weight();
    let fitted = fit(w);
    println!("rot_loss after 40 steps: weight 0 {cut_off}, recipe's weight {w} {fitted}");
    assert!(
        fitted < 0.2 * one_pose,
        "camera_weight {w}: rot_loss {fitted} rad after 40 steps, not below {}",
        0.2 * one_pose
    );
}
