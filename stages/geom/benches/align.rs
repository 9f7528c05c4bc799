//! Cost of one photometric pair alignment at the 7-Scenes recipe's resolution (112x84), on
//! the textured-plane scene, from no motion to a motion of 2-3° and 5 cm:
//! `cargo bench -p ott3r-geom --bench align` (`OTT3R_BENCH_TOL=1e-5` sets the stopping
//! tolerance to compare against the default).

use std::time::Instant;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use ott3r_geom::photometric::{align_pair, textured_plane, AlignConfig, PairPyramid};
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
    // Rounds of 20 pairs; the median round's time per pair (the VM's speed drifts, so one
    // long loop would mix fast and slow spells).
    let (rounds, reps) = (15, 20);
    let mut steps = 0;
    let mut err = 0.0;
    let mut times = Vec::with_capacity(rounds);
    for _ in 0..rounds {
        let start = Instant::now();
        for _ in 0..reps {
            let out = align_pair(&pts0, &img0, &img1, &k, &Isometry3::identity(), &cfg);
            steps = out.steps;
            err = (out.i_to_j * motion).rotation.angle().to_degrees();
        }
        times.push(start.elapsed().as_secs_f64() / f64::from(reps));
    }
    let (med, lo) = median_and_fastest(&mut times);
    println!(
        "align_pair {w}x{h}, tolerance {:e}: {:.2} ms per pair (median of {rounds} rounds; fastest {:.2}), {steps} Gauss-Newton steps, rotation error {err:.4}°",
        cfg.tolerance,
        med * 1e3,
        lo * 1e3
    );
    // The same pair split into its two parts: the pyramid (built once per pair) and one start.
    let median_of = |f: &dyn Fn()| {
        let mut t: Vec<f64> = (0..rounds)
            .map(|_| {
                let start = Instant::now();
                (0..reps).for_each(|_| f());
                start.elapsed().as_secs_f64() / f64::from(reps)
            })
            .collect();
        median_and_fastest(&mut t).0
    };
    let build = median_of(&|| {
        std::hint::black_box(PairPyramid::new(&pts0, &img0, &img1, &k, &cfg));
    });
    let pyramid = PairPyramid::new(&pts0, &img0, &img1, &k, &cfg);
    let one = median_of(&|| {
        std::hint::black_box(pyramid.align(&Isometry3::identity(), &cfg));
    });
    println!(
        "  of which: the pyramid {:.2} ms, one start {:.2} ms",
        build * 1e3,
        one * 1e3
    );
}

fn median_and_fastest(times: &mut [f64]) -> (f64, f64) {
    times.sort_by(f64::total_cmp);
    (times[times.len() / 2], times[0])
}
