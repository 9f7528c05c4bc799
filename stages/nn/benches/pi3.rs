//! pi3 teacher throughput on the CPU: `cargo bench -p ott3r-nn --bench pi3`.
//!
//! The released configuration with random weights (lazily initialised; the weights' values
//! do not change the work), input 518x224 (W x H), N views per sample. Reports seconds per
//! image, the process's peak resident memory during the pass (VmHWM, reset before each run),
//! and achieved GFLOP/s from `Pi3Config::forward_flops`. Anchor on the 2-core dev machine:
//! the reference PyTorch model (torch 2.5, fp32, random weights) takes 20.0 s per image at
//! N = 2, 518x224.
//!
//! `OTT3R_BENCH_VIEWS=2,8` picks the view counts (default 2,8).

use std::time::Instant;

use burn::tensor::{Device, Distribution, Tensor};
use ott3r_nn::{Pi3, Pi3Config};

const W: usize = 518;
const H: usize = 224;
const TORCH_S_PER_IMAGE_N2: f64 = 20.0;

fn peak_rss_gib() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / (1024.0 * 1024.0))
}

fn reset_peak() {
    // Linux: writing 5 to clear_refs resets VmHWM to the current RSS.
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn main() {
    let views: Vec<usize> = std::env::var("OTT3R_BENCH_VIEWS")
        .ok()
        .map(|s| s.split(',').filter_map(|x| x.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![2, 8]);
    let cfg = Pi3Config::pi3();
    let device = Device::flex();
    let model = Pi3::new(&cfg, &device);
    println!("pi3 (released config, {} parameters, random weights), {W}x{H}, f32, CPU (burn flex)", cfg.param_count());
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
