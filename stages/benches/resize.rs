//! The image resize every model input goes through (PIL-exact Lanczos, `io::preprocess`): a
//! 640x480 RGB frame (7-Scenes' size) to the recipe's 112x84 and to pi3's budget size, the
//! blocked horizontal pass against the first version's per-pixel one (the baseline, same
//! process, alternating), median of the rounds, then each pass alone. The two must give the
//! same bytes.
//!
//!     cargo bench -p ott3r --bench resize

use std::time::Instant;

use ott3r_stages::io::preprocess::{resize_lanczos_u8, resize_lanczos_u8_per_pixel};
use ott3r_stages::io::resolution::Resolution;

const ROUNDS: usize = 41;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let (w0, h0) = (640u32, 480u32);
    // A photo-like frame: smooth gradients with texture, deterministic.
    let img: Vec<u8> = (0..h0)
        .flat_map(|y| {
            (0..w0).flat_map(move |x| {
                let t = ((x * 7 + y * 13) ^ (x * y)) % 64;
                [
                    ((x * 255 / w0) as u8).wrapping_add(t as u8),
                    ((y * 255 / h0) as u8).wrapping_sub(t as u8),
                    (((x + y) % 256) as u8) ^ (t as u8),
                ]
            })
        })
        .collect();
    let pi3 = Resolution::default().target_size(w0, h0).unwrap();
    println!("resize of a {w0}x{h0} RGB frame, median of {ROUNDS} rounds, this machine:");
    // Then each pass alone: the horizontal one (blocked) and the vertical one (the same code,
    // compiled for AVX2 where the CPU has it).
    for (w1, h1) in [(112, 84), pi3, (112, h0), (w0, 84)] {
        let (mut old, mut new) = (Vec::new(), Vec::new());
        let mut same = true;
        for _ in 0..ROUNDS {
            let t = Instant::now();
            let a = resize_lanczos_u8_per_pixel(&img, w0, h0, 3, w1, h1);
            old.push(t.elapsed().as_secs_f64());
            let t = Instant::now();
            let b = resize_lanczos_u8(&img, w0, h0, 3, w1, h1);
            new.push(t.elapsed().as_secs_f64());
            same &= a == b;
        }
        let (o, n) = (median(old), median(new));
        println!(
            "  to {w1}x{h1}: per-pixel {:.3} ms, blocked {:.3} ms: {:.2}x; same bytes: {same}",
            o * 1e3,
            n * 1e3,
            o / n
        );
        assert!(same, "the blocked pass changed the bytes");
    }
}
