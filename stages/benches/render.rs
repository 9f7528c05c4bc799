//! Renderer throughput: `cargo bench -p ott3r --bench render`.
//!
//! For each scene kind, renders a 60-frame 224x168 sequence once to warm up (thread pool,
//! caches), then times `render()` alone and `render()` plus both PNG encodes.

use ott3r_stages::kinds::synthetic::render::{encode_png_depth_mm, encode_png_rgb, render};
use ott3r_stages::kinds::synthetic::scene::{generate, SceneKind};
use std::hint::black_box;
use std::time::Instant;

const FRAMES: usize = 60;
const WIDTH: u32 = 224;
const HEIGHT: u32 = 168;
/// Timed passes over the sequence; the best pass is reported to damp noise from other work.
const PASSES: usize = 5;

fn main() {
    for (name, kind) in [("room", SceneKind::Room), ("object", SceneKind::Object)] {
        let scene = generate(kind, 1, FRAMES, WIDTH, HEIGHT);
        for cam in &scene.cameras {
            black_box(render(&scene, cam));
        }
        let best = |with_png: bool| {
            (0..PASSES)
                .map(|_| {
                    let start = Instant::now();
                    for cam in &scene.cameras {
                        let frame = render(&scene, cam);
                        if with_png {
                            black_box(encode_png_rgb(&frame));
                            black_box(encode_png_depth_mm(&frame));
                        }
                        black_box(frame);
                    }
                    start.elapsed().as_secs_f64()
                })
                .fold(f64::INFINITY, f64::min)
        };
        let render_only = FRAMES as f64 / best(false);
        let with_png = FRAMES as f64 / best(true);
        println!(
            "{name:<6} {WIDTH}x{HEIGHT}  render {render_only:.1} frames/s   render+png {with_png:.1} frames/s"
        );
    }
}
