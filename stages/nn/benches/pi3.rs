//! pi3 teacher throughput (CPU by default; `--device`): `cargo bench -p ott3r-nn --bench pi3`.
//!
//! The released configuration with random weights (lazily initialised; the weights' values
//! do not change the work), input 518x224 (W x H), N views per sample. Reports seconds per
//! image, the process's peak resident memory during the pass (VmHWM, reset before each run),
//! and achieved GFLOP/s from `Pi3Config::forward_flops`. Anchor on the 2-core dev machine:
//! the reference PyTorch model (torch 2.5, fp32, random weights) takes 20.0 s per image at
//! N = 2, 518x224.
//!
//! `OTT3R_BENCH_VIEWS=2,8` picks the view counts (default 2,8).
//!
//! Flags (after `--`): `--device NAME` runs on another backend (`cpu` default; `wgpu` in builds
//! with `--features wgpu`, see `ott3r_nn::device`); `--tiny` times the golden pi3_tiny model
//! on its golden input instead (`golden_root()/pi3_tiny`: one untimed warm-up pass, which on
//! wgpu includes compiling the shaders, then the median of `--repeats N` passes, default 5).
//! E.g. `cargo bench -p ott3r-nn --features wgpu --bench pi3 -- --tiny --device wgpu`.

mod memory;

use std::time::Instant;

use burn::tensor::{Distribution, Tensor, TensorData};
use ott3r_nn::{Pi3, Pi3Config};

const W: usize = 518;
const H: usize = 224;
const TORCH_S_PER_IMAGE_N2: f64 = 20.0;

use memory::{peak_rss_gib, reset_peak};

struct Args {
    device: String,
    tiny: bool,
    repeats: usize,
}

fn args() -> Args {
    let mut a = Args { device: "cpu".into(), tiny: false, repeats: 5 };
    let mut it = std::env::args().skip(1);
    let usage = "usage: pi3 [--device NAME] [--tiny] [--repeats N]";
    while let Some(arg) = it.next() {
        match arg.as_str() {
            // cargo bench passes `--bench` to harness-less benches.
            "--bench" => {}
            "--tiny" => a.tiny = true,
            "--device" => a.device = it.next().unwrap_or_else(|| fail(usage)),
            "--repeats" => a.repeats = it.next().and_then(|v| v.parse().ok()).filter(|&n| n > 0).unwrap_or_else(|| fail(usage)),
            other => fail(&format!("unknown argument `{other}`; {usage}")),
        }
    }
    a
}

fn fail(msg: &str) -> ! {
    eprintln!("{msg}");
    std::process::exit(2)
}

/// The golden pi3_tiny forward on `device`: warm-up, then the median of `repeats` passes.
fn tiny(device: &burn::tensor::Device, name: &str, repeats: usize) {
    let dir = ott3r_nn::golden_root().join("pi3_tiny");
    let cfg = Pi3Config::from_golden_config(dir.join("config.json")).unwrap_or_else(|e| fail(&format!("{}: {e}", dir.display())));
    let t = Instant::now();
    let model = ott3r_nn::load_pi3(&cfg, dir.join("weights.safetensors"), device).unwrap_or_else(|e| fail(&e.to_string()));
    let load_s = t.elapsed().as_secs_f64();
    let inputs = ott3r_nn::safetensors::SafeTensors::read(dir.join("inputs.safetensors")).unwrap_or_else(|e| fail(&e.to_string()));
    let imgs = inputs.get("imgs").unwrap_or_else(|e| fail(&e.to_string()));
    let shape: [usize; 5] = imgs.shape.clone().try_into().unwrap_or_else(|_| fail("imgs must be rank 5"));
    let data = imgs.to_f32();
    let pass = || {
        let t = Instant::now();
        let x = Tensor::<5>::from_data(TensorData::new(data.clone(), shape), device);
        let out = model.forward(x);
        // Reading the outputs back waits for the device.
        let _ = out.local_points.to_data();
        let _ = out.conf.to_data();
        let _ = out.camera_poses.to_data();
        t.elapsed().as_secs_f64()
    };
    println!("pi3_tiny (golden, {} parameters), imgs {shape:?}, f32, device `{name}` ({})", cfg.param_count(), ott3r_nn::device::describe(device));
    println!("load {load_s:.3} s; warm-up pass {:.3} s", pass());
    let mut s: Vec<f64> = (0..repeats).map(|_| pass()).collect();
    s.sort_by(f64::total_cmp);
    println!("median of {repeats} passes: {:.4} s (min {:.4}, max {:.4})", s[s.len() / 2], s[0], s[s.len() - 1]);
}

fn main() {
    let a = args();
    let device = ott3r_nn::device::device_from_name(&a.device).unwrap_or_else(|e| fail(&e));
    if a.tiny {
        return tiny(&device, &a.device, a.repeats);
    }
    let views: Vec<usize> = std::env::var("OTT3R_BENCH_VIEWS")
        .ok()
        .map(|s| s.split(',').filter_map(|x| x.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![2, 8]);
    let cfg = Pi3Config::pi3();
    let model = Pi3::new(&cfg, &device);
    println!("pi3 (released config, {} parameters, random weights), {W}x{H}, f32, device `{}` ({})", cfg.param_count(), a.device, ott3r_nn::device::describe(&device));
    // Warm-up: materialises the parameters and the thread pool; not timed.
    let t = Instant::now();
    let _ = model.forward(Tensor::<5>::random([1, 1, 3, H, W], Distribution::Uniform(0.0, 1.0), &device)).camera_poses.to_data();
    println!("warm-up (parameter init + 1 view): {:.1} s, peak RSS {:.2} GiB", t.elapsed().as_secs_f64(), peak_rss_gib());
    println!("{:>3} {:>10} {:>10} {:>12} {:>10} {:>14}", "N", "s/pass", "s/image", "peak GiB", "GFLOP/s", "vs torch N=2");
    for n in views {
        let x = Tensor::<5>::random([1, n, 3, H, W], Distribution::Uniform(0.0, 1.0), &device);
        reset_peak();
        let t = Instant::now();
        let out = model.forward(x);
        let _ = out.camera_poses.to_data();
        let _ = out.local_points.to_data();
        let s = t.elapsed().as_secs_f64();
        let per = s / n as f64;
        let gflops = cfg.forward_flops(n, H, W) / s / 1e9;
        println!("{n:>3} {s:>10.1} {per:>10.2} {:>12.2} {gflops:>10.1} {:>13.2}x", peak_rss_gib(), per / TORCH_S_PER_IMAGE_N2);
    }
    println!("'vs torch' = our s/image over torch's 20.0 s/image at N=2 (lower is better).");
}
