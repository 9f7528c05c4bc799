//! Peak resident memory of loading a 1 GiB f32 safetensors checkpoint into parameters, the
//! file read into memory (the loader before) against the file memory-mapped with each
//! tensor's pages released once copied out (the loader now). Each way runs in a child process
//! of its own, so each peak (`VmHWM`) is that way's alone.
//!
//!     cargo bench -p ott3r-nn --bench load_memory
//!
//! The child keeps every tensor as `Vec<f32>` (what the model's parameters hold), so the
//! floor is the parameters' 1 GiB.

use ott3r_nn::safetensors::{write_safetensors, SafeTensors, WriteData};

const TENSORS: usize = 64;
const PER_TENSOR: usize = 4 << 20; // f32 values: 16 MiB each, 1 GiB in all

fn peak_rss_mib() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn child(way: &str, path: &str) {
    let t = std::time::Instant::now();
    let file = match way {
        "owned" => SafeTensors::read_owned(path),
        _ => SafeTensors::read(path),
    }
    .expect("bench file reads");
    let mut params: Vec<Vec<f32>> = Vec::with_capacity(file.tensors.len());
    let mut sum = 0.0f64;
    for t in file.tensors.values() {
        let v = t.to_f32();
        sum += v[v.len() / 2] as f64;
        t.release();
        params.push(v);
    }
    let secs = t.elapsed().as_secs_f64();
    println!("{way} {:.0} {secs:.2} {sum}", peak_rss_mib());
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--child") {
        return child(&args[i + 1], &args[i + 2]);
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ckpt.safetensors");
    {
        let tensors: Vec<_> = (0..TENSORS)
            .map(|k| {
                let v: Vec<f32> = (0..PER_TENSOR).map(|i| (i + k) as f32 * 1e-6).collect();
                (
                    format!("blocks.{k}.weight"),
                    vec![PER_TENSOR],
                    WriteData::F32(v),
                )
            })
            .collect();
        write_safetensors(&path, &tensors).unwrap();
    }
    let mib = std::fs::metadata(&path).unwrap().len() as f64 / (1 << 20) as f64;
    println!("loading a {mib:.0} MiB f32 checkpoint ({TENSORS} tensors) into parameters; peak RSS per way, own process each:");
    let me = std::env::current_exe().unwrap();
    let mut peaks = Vec::new();
    for way in ["owned", "mapped"] {
        let out = std::process::Command::new(&me)
            .args(["--child", way, path.to_str().unwrap()])
            .output()
            .unwrap();
        let line = String::from_utf8_lossy(&out.stdout).to_string();
        let f: Vec<&str> = line.split_whitespace().collect();
        let (peak, secs): (f64, f64) = (f[1].parse().unwrap(), f[2].parse().unwrap());
        println!(
            "  {way:7} (file {}) peak RSS {peak:6.0} MiB, {secs:.2} s",
            if way == "owned" {
                "read into memory, the loader before"
            } else {
                "mapped, pages released per tensor"
            }
        );
        peaks.push(peak);
    }
    println!(
        "  mapped / owned peak: {:.2} (parameters alone: {mib:.0} MiB)",
        peaks[1] / peaks[0]
    );
}
