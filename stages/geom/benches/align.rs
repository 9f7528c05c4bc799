//! Cost of one photometric pair alignment at the 7-Scenes recipe's resolution (112x84), on
//! the textured-plane scene, from no motion to a motion of 2-3° and 5 cm:
//! `cargo bench -p ott3r-geom --bench align` (`OTT3R_BENCH_TOL=1e-5` sets the stopping
//! tolerance to compare against the default).

use std::time::Instant;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use ott3r_geom::photometric::{align_pair, textured_plane, AlignConfig};
use ott3r_geom::Intrinsics;

fn main() {
    let (w, h) = (112, 84);
    let k = Intrinsics {
        fx: 100.0,
        fy: 100.0,
        cx: 55.5,
        cy: 41.5,
    };
    let motion = Isometry3::from_parts(
        Translation3::new(0.05, 0.01, 0.0),
        UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.04, 0.02)),
    );
    let (img0, pts0) = textured_plane(&Isometry3::identity(), &k, w, h);
    let (img1, _) = textured_plane(&motion, &k, w, h);
    let mut cfg = AlignConfig::default();
    if let Ok(t) = std::env::var("OTT3R_BENCH_TOL") {
        cfg.tolerance = t.parse().expect("OTT3R_BENCH_TOL: a number");
    }
    let reps = 50;
    let mut steps = 0;
    let mut err = 0.0;
    let start = Instant::now();
    for _ in 0..reps {
        let out = align_pair(&pts0, &img0, &img1, &k, &Isometry3::identity(), &cfg);
        steps = out.steps;
        err = (out.i_to_j * motion).rotation.angle().to_degrees();
    }
    let per = start.elapsed().as_secs_f64() / f64::from(reps);
    println!(
        "align_pair {w}x{h}, tolerance {:e}: {:.2} ms per pair, {steps} Gauss-Newton steps, rotation error {err:.4}°",
        cfg.tolerance,
        per * 1e3
    );
}
