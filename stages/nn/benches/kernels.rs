//! Where pi3's CPU time went, each fix beside its baseline in one run:
//! `cargo bench -p ott3r-nn --bench kernels [-- --repeats K]`.
//!
//! 1. The allocator ([`ott3r_nn::alloc::ReuseLarge`] against the system allocator): one of pi3's
//!    decoder blocks (1024 wide, 16 heads, MLP 4096) at 518x224 (597 tokens a view), frame
//!    attention over N = 2 and 8 views and global attention over 8. The program runs itself
//!    twice, as `--alloc system` and `--alloc reuse`, since a process has one global allocator.
//! 2. GELU (erf) on an MLP's hidden activations: burn's op (scalar, one thread) against
//!    [`ott3r_nn::cpu::gelu`], in each allocator's process.
//! 3. Attention at pi3's shapes (16 heads of 64; frame attention over N = 2 / 8 views, global
//!    attention over 2 / 8): burn flex's flash kernel against [`ott3r_nn::cpu::attention`].
//!
//! The block rows run with 2 and 3 (on by default for CPU f32 inference) in both processes. Each figure is the median of `--repeats K` (default 5) calls after one warm-up call.

use std::process::Command;
use std::time::Instant;

use burn::tensor::activation::gelu;
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Device, Distribution, Tensor};
use ott3r_nn::block::{AttnScope, Block};
use ott3r_nn::{ParamBuilder, Pi3Config};

#[global_allocator]
static ALLOC: ott3r_nn::alloc::ReuseLarge = ott3r_nn::alloc::ReuseLarge;

const TOKENS: usize = 597;

fn median(mut s: Vec<f64>) -> f64 {
    s.sort_by(f64::total_cmp);
    s[s.len() / 2]
}

fn time<const D: usize>(repeats: usize, f: impl Fn() -> Tensor<D>) -> f64 {
    let _ = f().into_data();
    median(
        (0..repeats)
            .map(|_| {
                let t = Instant::now();
                let _ = f().into_data();
                t.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

/// The measurements in one process; prints `ROW name seconds` lines.
fn child(repeats: usize) {
    let dev = Device::flex();
    let cfg = Pi3Config::pi3().decoder.blocks;
    let block = Block::new(&mut ParamBuilder::fresh(&dev), "decoder.0", &cfg);
    for (name, views, scope) in [
        ("block frame N=2", 2, AttnScope::Frame),
        ("block frame N=8", 8, AttnScope::Frame),
        ("block global N=8", 8, AttnScope::Global { views: 8 }),
    ] {
        let x = Tensor::<3>::random(
            [views, TOKENS, cfg.embed_dim],
            Distribution::Normal(0.0, 1.0),
            &dev,
        );
        println!(
            "ROW {name}\t{}",
            time(repeats, || block.forward(x.clone(), None, scope))
        );
    }
    for (name, b, l) in [
        ("frame N=2", 2, TOKENS),
        ("frame N=8", 8, TOKENS),
        ("global N=2", 1, 2 * TOKENS),
        ("global N=8", 1, 8 * TOKENS),
    ] {
        let r = || {
            Tensor::<4>::random(
                [b, cfg.num_heads, l, cfg.head_dim()],
                Distribution::Normal(0.0, 1.0),
                &dev,
            )
        };
        let (q, k, v) = (r(), r(), r());
        let burn = time(repeats, || {
            attention(
                q.clone(),
                k.clone(),
                v.clone(),
                None,
                None,
                AttentionModuleOptions::default(),
            )
        });
        let ours = time(repeats, || {
            ott3r_nn::cpu::attention::attention(q.clone(), k.clone(), v.clone())
        });
        let diff = (attention(
            q.clone(),
            k.clone(),
            v.clone(),
            None,
            None,
            AttentionModuleOptions::default(),
        ) - ott3r_nn::cpu::attention::attention(q.clone(), k.clone(), v.clone()))
        .abs()
        .max()
        .into_scalar::<f32>();
        assert!(diff < 1e-5, "attention {name}: max difference {diff}");
        println!("ROW attention burn {name}\t{burn}");
        println!("ROW attention ours {name}\t{ours}");
    }
    for views in [2, 8] {
        let x = Tensor::<3>::random(
            [views, TOKENS, cfg.mlp_hidden_dim()],
            Distribution::Normal(0.0, 1.0),
            &dev,
        );
        let serial = time(repeats, || gelu(x.clone()));
        let split = time(repeats, || ott3r_nn::cpu::gelu::gelu(x.clone()));
        let diff = (gelu(x.clone()) - ott3r_nn::cpu::gelu::gelu(x.clone()))
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(diff < 1e-5, "gelu: max difference {diff}");
        println!("ROW gelu burn N={views}\t{serial}");
        println!("ROW gelu ours N={views}\t{split}");
    }
}

fn rows(exe: &std::path::Path, alloc: &str, repeats: usize) -> Vec<(String, f64)> {
    let out = Command::new(exe)
        .args(["--alloc", alloc, "--repeats", &repeats.to_string()])
        .output()
        .expect("run the bench's own binary");
    assert!(
        out.status.success(),
        "--alloc {alloc} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.strip_prefix("ROW "))
        .map(|l| {
            let (name, s) = l.split_once('\t').expect("ROW name\\tseconds");
            (name.to_string(), s.parse().expect("seconds"))
        })
        .collect()
}

fn main() {
    let (mut repeats, mut alloc) = (5, None::<String>);
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--bench" => {}
            "--repeats" => {
                repeats = it
                    .next()
                    .and_then(|v| v.parse().ok())
                    .filter(|&n| n > 0)
                    .expect("--repeats K")
            }
            "--alloc" => alloc = it.next(),
            other => panic!("unknown argument `{other}` (usage: kernels [--repeats K])"),
        }
    }
    match alloc.as_deref() {
        Some("system") => {
            assert!(
                ott3r_nn::alloc::disable(),
                "nothing large was allocated yet"
            );
            return child(repeats);
        }
        Some("reuse") => {
            child(repeats);
            let (reused, mapped) = ott3r_nn::alloc::counts();
            return println!("large blocks: {reused} reused, {mapped} mapped");
        }
        Some(other) => panic!("--alloc system|reuse, not `{other}`"),
        None => {}
    }
    let exe = std::env::current_exe().expect("own path");
    let system = rows(&exe, "system", repeats);
    let reuse = rows(&exe, "reuse", repeats);
    let find =
        |r: &[(String, f64)], k: &str| r.iter().find(|(n, _)| n == k).map(|x| x.1).expect("row");
    println!("median of {repeats} calls, seconds (2 = baseline / ours)");
    println!(
        "{:<22} {:>14} {:>14} {:>8}",
        "allocator", "system", "ReuseLarge", "ratio"
    );
    for name in ["block frame N=2", "block frame N=8", "block global N=8"] {
        let (a, b) = (find(&system, name), find(&reuse, name));
        println!("{name:<22} {a:>14.4} {b:>14.4} {:>7.2}x", a / b);
    }
    println!(
        "{:<22} {:>14} {:>14} {:>8}",
        "gelu (allocator)", "burn (1 core)", "cpu::gelu", "ratio"
    );
    for (alloc, r) in [("system", &system), ("reuse", &reuse)] {
        for v in [2, 8] {
            let (a, b) = (
                find(r, &format!("gelu burn N={v}")),
                find(r, &format!("gelu ours N={v}")),
            );
            let name = format!("N={v} ({alloc})");
            println!("{name:<22} {a:>14.4} {b:>14.4} {:>7.2}x", a / b);
        }
    }
    println!(
        "{:<22} {:>14} {:>14} {:>8}",
        "attention (reuse)", "burn flex", "cpu::attention", "ratio"
    );
    for name in ["frame N=2", "frame N=8", "global N=2", "global N=8"] {
        let (a, b) = (
            find(&reuse, &format!("attention burn {name}")),
            find(&reuse, &format!("attention ours {name}")),
        );
        println!("{name:<22} {a:>14.4} {b:>14.4} {:>7.2}x", a / b);
    }
}
