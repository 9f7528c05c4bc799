//! Training-step time: `cargo bench -p ott3r-nn --bench train_step` (CPU by default).
//!
//! One optimizer step = forward + OTT3R loss + backward + host gradient read-back + clip +
//! AdamW + parameter write-back ([`Trainer::step`]), on one sample of 4 views at 518x224
//! (W x H, the OTT3R training resolution) with a fabricated teacher (a tilted plane seen by
//! four cameras). Presets: `tiny` and `ott3r_base` by default; `OTT3R_BENCH_PRESETS=tiny,
//! ott3r_small,ott3r_base` picks others, `OTT3R_BENCH_VIEWS` the views per sample (default 4),
//! `OTT3R_BENCH_RES=112x84` the resolution (default 518x224), `OTT3R_BENCH_STEPS` the timed steps (default 3, after
//! one untimed warm-up step), `OTT3R_BENCH_BF16=1` adds a bf16 row per preset, and
//! `OTT3R_BENCH_DEVICES=wgpu` (a `--features wgpu` build, or `cuda` in a `--features cuda`
//! build; a comma list such as `wgpu:0,wgpu:1` trains data parallel, one sample per device and
//! step) picks the devices (default `cpu`).
//! Each row also prints a `RESULT {json}` line for scripts. `OTT3R_ALLOC=system` runs on the
//! system allocator instead of `ott3r`'s ([`ott3r_nn::alloc::ReuseLarge`]).
//!
//! `OTT3R_PROFILE_BLOCKS=1` adds the seconds per step of each phase of the step and of the
//! fused blocks ([`ott3r_nn::cpu::phase`]).
//! Reports seconds per step (median), samples/s, the forward + loss share (timed separately
//! on the same batch) and the process's peak resident memory (VmHWM, reset per preset).

use std::time::Instant;

// The allocator `ott3r` trains with; `OTT3R_ALLOC=system` measures without it.
#[global_allocator]
static ALLOC: ott3r_nn::alloc::ReuseLarge = ott3r_nn::alloc::ReuseLarge;

use burn::tensor::{DType, Device};
use ott3r_nn::train::{Batch, Placement, TrainConfig, Trainer};
use ott3r_nn::Pi3Config;

/// Width x height unless `OTT3R_BENCH_RES` (e.g. `112x84`, the demo's) says otherwise.
const DEFAULT_RES: (usize, usize) = (518, 224);

fn resolution() -> (usize, usize) {
    std::env::var("OTT3R_BENCH_RES")
        .ok()
        .and_then(|s| {
            let (w, h) = s.split_once('x')?;
            Some((w.trim().parse().ok()?, h.trim().parse().ok()?))
        })
        .unwrap_or(DEFAULT_RES)
}
/// Views per sample unless `OTT3R_BENCH_VIEWS` says otherwise.
const DEFAULT_VIEWS: usize = 4;

use ott3r_nn::memory::{reset_peak, resident_gib, Resident::Peak};

/// `n` views of the plane z = 2 + 0.3 x (camera 0 frame), cameras shifted along x.
fn batch(n: usize) -> Batch {
    let (width, height) = resolution();
    let f = 400.0f32;
    let (cx, cy) = (width as f32 / 2.0, height as f32 / 2.0);
    let px = n * height * width;
    let (mut imgs, mut pts, mut poses) = (vec![0.0; 3 * px], vec![0.0; 3 * px], Vec::new());
    for v in 0..n {
        let tx = 0.1 * v as f32;
        for y in 0..height {
            for x in 0..width {
                let (rx, ry) = ((x as f32 - cx) / f, (y as f32 - cy) / f);
                // Ray through the pixel meets z = 2 + 0.3 (X + tx) with X = rx z.
                let z = (2.0 + 0.3 * tx) / (1.0 - 0.3 * rx);
                let i = (v * height + y) * width + x;
                pts[3 * i..3 * i + 3].copy_from_slice(&[rx * z, ry * z, z]);
                for c in 0..3 {
                    imgs[((v * 3 + c) * height + y) * width + x] = (0.5
                        + 0.4
                            * ((x as f32 + 40.0 * v as f32) * 0.05 + c as f32).sin()
                            * (z * 3.0).cos())
                    .clamp(0.0, 1.0);
                }
            }
        }
        poses.extend_from_slice(&[
            1.0, 0.0, 0.0, tx, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ]);
    }
    Batch {
        b: 1,
        n,
        h: height,
        w: width,
        imgs,
        local_points: pts,
        conf: vec![0.9; px],
        mask: vec![true; px],
        poses,
    }
}

/// Seconds per step of each profiled phase (`OTT3R_PROFILE_BLOCKS=1`), the fused blocks'
/// phases nested in the step's forward and backward.
fn print_phases(preset: &str, steps: usize, per_step: f64) {
    let rep = ott3r_nn::cpu::phase::report();
    let per = |s: f64| s / steps as f64;
    println!("profile of {preset}: seconds per step (median step {per_step:.3} s)");
    let mut blocks = [0.0f64; 2];
    for (name, s) in &rep {
        if name.starts_with("fwd") {
            blocks[0] += per(*s);
        } else if name.starts_with("bwd") {
            blocks[1] += per(*s);
        }
    }
    for (name, s) in &rep {
        let nested = !name.starts_with("step");
        println!(
            "  {}{name:<28} {:>8.3}",
            if nested { "  " } else { "" },
            per(*s)
        );
        if *name == "step: forward + loss" {
            println!("    (fused blocks' forward: {:.3} of it)", blocks[0]);
        } else if *name == "step: backward" {
            println!("    (fused blocks' backward: {:.3} of it)", blocks[1]);
        }
    }
    println!(
        "PROFILE {}",
        serde_json::json!({"preset": preset, "per_step_s": rep.iter().map(|(n, s)| (n.to_string(), per(*s))).collect::<std::collections::BTreeMap<_, _>>()})
    );
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let alloc = ott3r_nn::alloc::configure_from_env().unwrap_or_else(|e| panic!("{e}"));
    let presets: Vec<String> = std::env::var("OTT3R_BENCH_PRESETS")
        .map(|s| s.split(',').map(|x| x.trim().to_string()).collect())
        .unwrap_or_else(|_| vec!["tiny".into(), "ott3r_base".into()]);
    let steps: usize = std::env::var("OTT3R_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    let bf16 = std::env::var("OTT3R_BENCH_BF16").is_ok_and(|v| v == "1");
    let names: Vec<String> = std::env::var("OTT3R_BENCH_DEVICES")
        .map(|s| s.split(',').map(|x| x.trim().to_string()).collect())
        .unwrap_or_else(|_| vec!["cpu".into()]);
    let devices: Vec<Device> = names
        .iter()
        .map(|n| ott3r_nn::device::device_from_name(n).unwrap_or_else(|e| panic!("{e}")))
        .collect();
    // One sample per device and step (micro-batch i runs on replica i).
    let views: usize = std::env::var("OTT3R_BENCH_VIEWS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(DEFAULT_VIEWS);
    let micro: Vec<Batch> = vec![batch(views); devices.len()];
    let b = &micro[0];
    let (width, height) = resolution();
    println!(
        "training step, {} sample(s) x {views} views at {width}x{height} per step, devices {names:?} ({}), {} CPU threads, allocator {alloc}",
        micro.len(),
        devices.iter().map(ott3r_nn::device::describe).collect::<Vec<_>>().join("; "),
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    println!(
        "{:<12} {:>5} {:>12} {:>10} {:>9} {:>10} {:>10}",
        "preset", "dtype", "params", "s/step", "sample/s", "fwd+loss s", "peak GiB"
    );
    for name in &presets {
        let cfg = Pi3Config::preset(name).unwrap_or_else(|| panic!("unknown preset `{name}`"));
        let mut dtypes = vec![DType::F32];
        if bf16 {
            dtypes.push(DType::BF16);
        }
        for dtype in dtypes {
            reset_peak();
            let mut t = Trainer::new(
                &cfg,
                TrainConfig {
                    warmup_steps: 0,
                    total_steps: 1000,
                    ..TrainConfig::default()
                },
                1,
            );
            if dtype != DType::F32 || names != ["cpu"] {
                t = t
                    .place(&Placement {
                        devices: devices.clone(),
                        dtype,
                    })
                    .expect("placement");
            }
            t.step(&micro).expect("warm-up step");
            ott3r_nn::cpu::phase::reset();
            let times: Vec<f64> = (0..steps)
                .map(|_| {
                    let s = Instant::now();
                    t.step(&micro).expect("step");
                    s.elapsed().as_secs_f64()
                })
                .collect();
            if ott3r_nn::cpu::phase::enabled() {
                print_phases(name, steps, median(times.clone()));
            }
            let s = Instant::now();
            t.eval_loss(b).expect("forward");
            let fwd = s.elapsed().as_secs_f64();
            let per = median(times);
            let dt = format!("{dtype:?}").to_lowercase();
            let device_gib = ott3r_nn::device::reserved_bytes(&devices[0])
                .map(|b| b as f64 / (1u64 << 30) as f64);
            println!(
                "{name:<12} {dt:>5} {:>12} {per:>10.3} {:>9.2} {fwd:>10.3} {:>10.2}",
                cfg.param_count(),
                micro.len() as f64 / per,
                resident_gib(Peak)
            );
            println!(
                "RESULT {}",
                serde_json::json!({"bench": "train_step", "preset": name, "dtype": dt, "devices": names, "params": cfg.param_count(), "views": views, "height": height, "width": width,
                    "alloc": alloc, "s_per_step": per, "samples_per_s": micro.len() as f64 / per, "fwd_loss_s": fwd, "peak_rss_gib": resident_gib(Peak), "device0_reserved_gib": device_gib})
            );
        }
    }
    println!("s/step: median of {steps} steps after one warm-up; fwd+loss: one no-grad forward and loss on the same batch.");
}
