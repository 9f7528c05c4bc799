//! pi3 teacher throughput (CPU by default; `--device`): `cargo bench -p ott3r-nn --bench pi3`.
//!
//! The released configuration (or `--preset NAME`, a student) with random weights (lazily initialised; the weights' values
//! do not change the work), input 518x224 (W x H), N views per sample. Reports seconds per
//! pass and per image, images/s, the process's peak resident memory during the passes (VmHWM,
//! reset before each N), on a GPU the peak of the device's memory pool (burn's
//! `bytes_reserved`, comparable with PyTorch's `max_memory_reserved`; cached pages released
//! before each N), and achieved GFLOP/s from `Pi3Config::forward_flops`. Anchor on the 2-core
//! dev machine: the reference PyTorch model (torch 2.5, fp32, random weights) takes 20.0 s per
//! image at N = 2, 518x224. Each N also prints one `RESULT {json}` line for scripts
//! (`tools/device-check/`), with the same fields as `tools/torch_pi3/bench.py`.
//!
//! `OTT3R_BENCH_VIEWS=2,8` (or `--views 2,8`) picks the view counts (default 2,8).
//!
//! Flags (after `--`): `--device NAME` runs on another backend (`cpu` default; `wgpu` in builds
//! with `--features wgpu`, `cuda` with `--features cuda`, see `ott3r_nn::device`); `--precision f32|bf16|f16` (weights and
//! activations; refused where the device cannot compute in it); `--repeats K` timed passes per
//! N (median; default 1, 5 with `--tiny`); `--warmup K` untimed passes per N before them
//! (default 0 on `cpu`, where one 1-view pass at start warms the thread pool, and 1 elsewhere:
//! a GPU compiles and autotunes its kernels for each new shape). `--tiny` times the golden
//! pi3_tiny model on its golden input instead (`golden_root()/pi3_tiny`).
//! E.g. `cargo bench -p ott3r-nn --features wgpu --bench pi3 -- --device wgpu --precision bf16 --views 20,32,64,128 --repeats 3`
//! (`--features cuda ... --device cuda` on an NVIDIA GPU).

// The allocator `ott3r` runs with (large tensor buffers reused, not mapped afresh per op);
// `--alloc system` measures without it.
#[global_allocator]
static ALLOC: ott3r_nn::alloc::ReuseLarge = ott3r_nn::alloc::ReuseLarge;

use std::time::Instant;

use burn::tensor::{DType, Tensor, TensorData};
use ott3r_nn::{ParamBuilder, Pi3, Pi3Config};

const W: usize = 518;
const H: usize = 224;
const TORCH_S_PER_IMAGE_N2: f64 = 20.0;

use ott3r_nn::memory::{reset_peak, resident_gib, Resident::Peak};

struct Args {
    device: String,
    precision: (&'static str, DType),
    tiny: bool,
    preset: String,
    repeats: Option<usize>,
    warmup: Option<usize>,
    views: Vec<usize>,
    alloc: &'static str,
}

fn views_list(s: &str) -> Option<Vec<usize>> {
    let v: Vec<usize> = s
        .split(',')
        .map(|x| x.trim().parse().ok().filter(|&n| n > 0))
        .collect::<Option<_>>()?;
    (!v.is_empty()).then_some(v)
}

fn args() -> Args {
    let usage = "usage: pi3 [--device NAME] [--precision f32|bf16|f16] [--views 2,8] [--repeats K] [--warmup K] [--preset pi3|ott3r_base|ott3r_small|tiny] [--alloc reuse|system] [--tiny]";
    let env_views = std::env::var("OTT3R_BENCH_VIEWS").ok().map(|s| {
        views_list(&s)
            .unwrap_or_else(|| fail(&format!("OTT3R_BENCH_VIEWS=`{s}`: expected e.g. 2,8")))
    });
    let mut a = Args {
        device: "cpu".into(),
        precision: ("f32", DType::F32),
        tiny: false,
        preset: "pi3".into(),
        repeats: None,
        warmup: None,
        views: env_views.unwrap_or_else(|| vec![2, 8]),
        alloc: "reuse",
    };
    let mut it = std::env::args().skip(1);
    let count = |v: Option<String>, min: usize| {
        v.and_then(|v| v.parse().ok())
            .filter(|&n| n >= min)
            .unwrap_or_else(|| fail(usage))
    };
    while let Some(arg) = it.next() {
        match arg.as_str() {
            // cargo bench passes `--bench` to harness-less benches.
            "--bench" => {}
            "--tiny" => a.tiny = true,
            "--device" => a.device = it.next().unwrap_or_else(|| fail(usage)),
            "--precision" => {
                a.precision = match it.next().as_deref() {
                    Some("f32") => ("f32", DType::F32),
                    Some("bf16") => ("bf16", DType::BF16),
                    Some("f16") => ("f16", DType::F16),
                    _ => fail(usage),
                }
            }
            "--preset" => a.preset = it.next().unwrap_or_else(|| fail(usage)),
            "--views" => {
                a.views = it
                    .next()
                    .as_deref()
                    .and_then(views_list)
                    .unwrap_or_else(|| fail(usage))
            }
            "--repeats" => a.repeats = Some(count(it.next(), 1)),
            "--warmup" => a.warmup = Some(count(it.next(), 0)),
            "--alloc" => {
                a.alloc = match it.next().as_deref() {
                    Some("reuse") => "reuse",
                    Some("system") => "system",
                    _ => fail(usage),
                }
            }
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
    let cfg = Pi3Config::from_golden_config(dir.join("config.json"))
        .unwrap_or_else(|e| fail(&format!("{}: {e}", dir.display())));
    let t = Instant::now();
    let model = ott3r_nn::load_pi3(&cfg, dir.join("weights.safetensors"), device)
        .unwrap_or_else(|e| fail(&e.to_string()));
    let load_s = t.elapsed().as_secs_f64();
    let inputs = ott3r_nn::safetensors::SafeTensors::read(dir.join("inputs.safetensors"))
        .unwrap_or_else(|e| fail(&e.to_string()));
    let imgs = inputs.get("imgs").unwrap_or_else(|e| fail(&e.to_string()));
    let shape: [usize; 5] = imgs
        .shape
        .clone()
        .try_into()
        .unwrap_or_else(|_| fail("imgs must be rank 5"));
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
    println!(
        "pi3_tiny (golden, {} parameters), imgs {shape:?}, f32, device `{name}` ({})",
        cfg.param_count(),
        ott3r_nn::device::describe(device)
    );
    println!("load {load_s:.3} s; warm-up pass {:.3} s", pass());
    let mut s: Vec<f64> = (0..repeats).map(|_| pass()).collect();
    s.sort_by(f64::total_cmp);
    println!(
        "median of {repeats} passes: {:.4} s (min {:.4}, max {:.4})",
        s[s.len() / 2],
        s[0],
        s[s.len() - 1]
    );
}

fn gib(bytes: u64) -> f64 {
    bytes as f64 / (1024.0 * 1024.0 * 1024.0)
}

/// Uniform noise in [0, 1) (a fixed LCG: the work does not depend on the pixels).
fn noise(len: usize) -> Vec<f32> {
    let mut s = 0x9E37_79B9_7F4A_7C15u64;
    (0..len)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32
        })
        .collect()
}

fn main() {
    let a = args();
    if a.alloc == "system" && !ott3r_nn::alloc::disable() {
        fail("--alloc system: a large block was already allocated");
    }
    let device =
        ott3r_nn::device::device_from_name(&a.device).unwrap_or_else(|e| fail(&e.to_string()));
    let (precision, dtype) = a.precision;
    if !device.supports_dtype(dtype) {
        fail(&format!(
            "device `{}` cannot compute in {precision}",
            a.device
        ));
    }
    if a.tiny {
        if dtype != DType::F32 {
            fail("--tiny times the golden f32 model; leave out --precision");
        }
        return tiny(&device, &a.device, a.repeats.unwrap_or(5));
    }
    let on_cpu = ott3r_nn::device::reserved_bytes(&device).is_none();
    let (repeats, warmup) = (
        a.repeats.unwrap_or(1),
        a.warmup.unwrap_or(if on_cpu { 0 } else { 1 }),
    );
    let cfg = Pi3Config::preset(&a.preset).unwrap_or_else(|| {
        fail(&format!(
            "unknown preset `{}`: pi3, ott3r_base, ott3r_small or tiny",
            a.preset
        ))
    });
    let model = Pi3::build(&cfg, &mut ParamBuilder::fresh(&device).with_dtype(dtype));
    let adapter = ott3r_nn::device::describe(&device);
    println!(
        "{} ({} parameters, random weights), {W}x{H}, {precision}, device `{}` ({adapter})",
        a.preset,
        cfg.param_count(),
        a.device
    );
    println!(
        "allocator: {}",
        if a.alloc == "system" {
            "system (glibc malloc)"
        } else {
            "ott3r_nn::alloc::ReuseLarge"
        }
    );
    println!(
        "per N: {warmup} untimed warm-up pass(es), then the median of {repeats} timed pass(es)"
    );
    let input = |n: usize| {
        Tensor::<5>::from_data(
            TensorData::new(noise(n * 3 * H * W), [1, n, 3, H, W]),
            (&device, dtype),
        )
    };
    // Materialises the parameters (and, on the CPU, the thread pool); not timed.
    let t = Instant::now();
    let _ = model.forward(input(1)).camera_poses.to_data();
    println!(
        "warm-up (parameter init + 1 view): {:.1} s, peak RSS {:.2} GiB",
        t.elapsed().as_secs_f64(),
        resident_gib(Peak)
    );
    println!(
        "{:>4} {:>10} {:>10} {:>9} {:>10} {:>12} {:>10} {:>14}",
        "N", "s/pass", "s/image", "images/s", "peak RSS", "device GiB", "GFLOP/s", "vs torch N=2"
    );
    for n in a.views.iter().copied() {
        let x = input(n);
        let pass = || {
            let t = Instant::now();
            let out = model.forward(x.clone());
            // Reading the outputs back waits for the device.
            let _ = out.camera_poses.to_data();
            let _ = out.local_points.to_data();
            let _ = out.conf.to_data();
            t.elapsed().as_secs_f64()
        };
        reset_peak();
        let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            ott3r_nn::device::time_passes(&device, warmup, repeats, || {
                Ok::<_, std::convert::Infallible>(pass())
            })
        }));
        let (s, device_peak) = match run {
            Ok(Ok(r)) => r,
            Ok(Err(never)) => match never {},
            Err(e) => {
                let msg = e
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                println!("{n:>4} failed: {msg}");
                println!(
                    "RESULT {}",
                    serde_json::json!({"impl": "ott3r-burn", "model": a.preset, "device": a.device, "adapter": adapter, "dtype": precision, "views": n, "height": H, "width": W, "error": msg})
                );
                break;
            }
        };
        let per = s / n as f64;
        let gflops = cfg.forward_flops(n, H, W) / s / 1e9;
        let rss = resident_gib(Peak);
        let dev = device_peak.map(gib);
        println!(
            "{n:>4} {s:>10.3} {per:>10.3} {:>9.2} {rss:>10.2} {:>12} {gflops:>10.1} {:>13.2}x",
            1.0 / per,
            dev.map_or("-".into(), |g| format!("{g:.2}")),
            per / TORCH_S_PER_IMAGE_N2
        );
        println!(
            "RESULT {}",
            serde_json::json!({"impl": "ott3r-burn", "model": a.preset, "device": a.device, "adapter": adapter, "dtype": precision, "views": n, "height": H, "width": W,
                "alloc": a.alloc, "s_per_pass": s, "images_per_s": 1.0 / per, "peak_rss_gib": rss, "peak_reserved_gib": dev, "tflops": gflops / 1e3, "repeats": repeats, "warmup": warmup})
        );
    }
    println!("'vs torch' = our s/image over torch's 20.0 s/image at N=2 on the 2-core CPU (lower is better; meaningful for pi3 on `cpu` only).");
}
