//! Chaining a sample onto the frames already placed: the Sim3 that maps its world onto theirs,
//! fitted on the pixels of the frames they share.
//!
//! A plain least-squares Umeyama (the reference's chunk alignment) is pulled by every pixel that
//! the two predictions disagree on: flying pixels at depth edges, sky, a moving object, a view
//! one chunk got wrong. A few percent of such pixels, metres off, move the whole chain. So the
//! fit starts from a least-median-of-squares guess and is then iteratively reweighted:
//! - the guess: the best of 64 Umeyama fits on 4 pairs drawn at random (a fixed seed: exports
//!   are reproducible) and of the weighted fit on all pairs, by the weighted median residual
//!   over at most 4,096 pairs; with a fifth of the pairs wrong, a draw of 4 is clean with
//!   probability 0.41, so 64 draws all fail with probability 1e-15;
//! - the prior weight of a pair is the product of its two confidences (sigmoid of the logits);
//! - its residual is relative, `|s R x + t - y| / |y - c|`, with `c` the placed frame's camera
//!   centre: a teacher's error grows with depth, and the ratio does not depend on the units;
//! - each round weighs a pair by Cauchy's `1 / (1 + (r / (2.385 sigma))^2)` (2.385: 95%
//!   efficiency on Gaussian residuals), with `sigma = 1.4826 median(r)`, the robust standard
//!   deviation (the median weighted by the prior weights, so pairs the teacher doubted do not
//!   set the scale), floored at 1e-9 (exact data);
//! - it stops when the transform moves no point by more than 1e-9 of the overlap's size, or
//!   after 30 rounds.

use ott3r_geom::umeyama::{umeyama_weighted, Sim3};
use ott3r_geom::GeomError;

/// Cauchy's tuning constant for 95% asymptotic efficiency at the normal distribution.
const CAUCHY_C: f64 = 2.385;
/// Median absolute deviation to standard deviation at the normal distribution.
const MAD_TO_SIGMA: f64 = 1.4826;
/// Relative residuals below this count as exact (keeps sigma positive on noiseless overlaps).
const SIGMA_FLOOR: f64 = 1e-9;
const MAX_ROUNDS: usize = 30;
/// Convergence: the largest move of the overlap's bounding points, relative to its extent.
const CONVERGED: f64 = 1e-9;
/// Random minimal fits for the starting guess, pairs in each, and the pairs that score them.
const DRAWS: usize = 64;
const DRAW_PAIRS: usize = 4;
const SCORE_PAIRS: usize = 4096;
const SEED: u64 = 0x5eed_c4a1;

/// One pair of the overlap: the same pixel of a shared frame in both predictions.
#[derive(Debug, Clone, Copy)]
pub struct OverlapPair {
    /// World point in the new sample's world.
    pub src: [f64; 3],
    /// World point in the placed frames' world.
    pub dst: [f64; 3],
    /// Distance of `dst` from its camera centre (the placed frame's depth along the ray).
    pub range: f64,
    /// Prior weight (product of the two confidences, in [0, 1]).
    pub weight: f64,
}

/// Why no chain link fits.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ChainError {
    #[error("overlap pair {pair} has range {range} (its placed point sits on the camera centre)")]
    Range { pair: usize, range: f64 },
    /// A weighted Umeyama fit failed.
    #[error(transparent)]
    Fit(#[from] GeomError),
    #[error("the fitted scale is {0}")]
    Scale(f64),
}

/// The fitted chain link and how well the overlap agrees under it.
#[derive(Debug, Clone, Copy)]
pub struct ChainFit {
    pub sim: Sim3,
    /// Median relative residual `|s R x + t - y| / |y - c|` under the final transform.
    pub median_residual: f64,
    pub rounds: usize,
}

/// The robust Sim3 from `pairs[i].src` onto `pairs[i].dst` (module doc).
pub fn robust_sim3(pairs: &[OverlapPair]) -> Result<ChainFit, ChainError> {
    if let Some((i, p)) = pairs
        .iter()
        .enumerate()
        .find(|(_, p)| !(p.range.is_finite() && p.range > 0.0))
    {
        return Err(ChainError::Range {
            pair: i,
            range: p.range,
        });
    }
    let src: Vec<[f64; 3]> = pairs.iter().map(|p| p.src).collect();
    let dst: Vec<[f64; 3]> = pairs.iter().map(|p| p.dst).collect();
    let prior: Vec<f64> = pairs.iter().map(|p| p.weight).collect();
    let extent = bounding_extent(&src).max(f64::MIN_POSITIVE);
    let residuals = |s: &Sim3| -> Vec<f64> {
        pairs
            .iter()
            .map(|p| dist(s.apply(p.src), p.dst) / p.range)
            .collect()
    };

    let mut sim = starting_guess(pairs, &src, &dst, &prior)?;
    let mut rounds = 1;
    while rounds < MAX_ROUNDS {
        let r = residuals(&sim);
        let sigma = (MAD_TO_SIGMA * weighted_median(&r, &prior)).max(SIGMA_FLOOR);
        let w: Vec<f64> = r
            .iter()
            .zip(&prior)
            .map(|(&r, &w0)| w0 / (1.0 + (r / (CAUCHY_C * sigma)).powi(2)))
            .collect();
        let next = umeyama_weighted(&src, &dst, Some(&w), true)?;
        rounds += 1;
        let moved = corners(&src)
            .iter()
            .map(|&c| dist(next.apply(c), sim.apply(c)))
            .fold(0.0, f64::max);
        sim = next;
        if moved <= CONVERGED * extent * sim.scale {
            break;
        }
    }
    if !(sim.scale.is_finite() && sim.scale > 0.0) {
        return Err(ChainError::Scale(sim.scale));
    }
    Ok(ChainFit {
        sim,
        median_residual: weighted_median(&residuals(&sim), &prior),
        rounds,
    })
}

/// The least-median guess (module doc).
fn starting_guess(
    pairs: &[OverlapPair],
    src: &[[f64; 3]],
    dst: &[[f64; 3]],
    prior: &[f64],
) -> Result<Sim3, ChainError> {
    let all = umeyama_weighted(src, dst, Some(prior), true)?;
    let step = pairs.len().div_ceil(SCORE_PAIRS).max(1);
    let scored: Vec<&OverlapPair> = pairs.iter().step_by(step).collect();
    let score = |s: &Sim3| -> f64 {
        let r: Vec<f64> = scored
            .iter()
            .map(|p| dist(s.apply(p.src), p.dst) / p.range)
            .collect();
        let w: Vec<f64> = scored.iter().map(|p| p.weight).collect();
        weighted_median(&r, &w)
    };
    let usable: Vec<usize> = (0..pairs.len()).filter(|&i| prior[i] > 0.0).collect();
    let (mut best, mut best_score) = (all, score(&all));
    if usable.len() <= DRAW_PAIRS {
        return Ok(best);
    }
    let mut rng = crate::rng::Rng::new(SEED);
    for _ in 0..DRAWS {
        let pick: Vec<usize> = (0..DRAW_PAIRS)
            .map(|_| usable[rng.below(usable.len() as u64) as usize])
            .collect();
        let (s4, d4): (Vec<[f64; 3]>, Vec<[f64; 3]>) =
            pick.iter().map(|&i| (src[i], dst[i])).unzip();
        // Degenerate draws (repeated or collinear pairs) simply do not compete.
        let Ok(cand) = umeyama_weighted(&s4, &d4, None, true) else {
            continue;
        };
        if !(cand.scale.is_finite() && cand.scale > 0.0) {
            continue;
        }
        let sc = score(&cand);
        if sc < best_score {
            (best, best_score) = (cand, sc);
        }
    }
    Ok(best)
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// The 8 corners of the points' axis-aligned bounding box.
fn corners(pts: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let (lo, hi) = bounds(pts);
    (0..8)
        .map(|k| std::array::from_fn(|a| if k >> a & 1 == 0 { lo[a] } else { hi[a] }))
        .collect()
}

fn bounds(pts: &[[f64; 3]]) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in pts {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

fn bounding_extent(pts: &[[f64; 3]]) -> f64 {
    let (lo, hi) = bounds(pts);
    dist(lo, hi)
}

/// The smallest value whose cumulative weight (values ascending) reaches half the total; 0 when
/// no value has positive weight.
fn weighted_median(v: &[f64], w: &[f64]) -> f64 {
    let mut s: Vec<(f64, f64)> = v
        .iter()
        .zip(w)
        .filter(|(x, w)| x.is_finite() && **w > 0.0)
        .map(|(&x, &w)| (x, w))
        .collect();
    s.sort_by(|a, b| a.0.total_cmp(&b.0));
    let half = s.iter().map(|p| p.1).sum::<f64>() / 2.0;
    let mut acc = 0.0;
    for (x, w) in &s {
        acc += w;
        if acc >= half {
            return *x;
        }
    }
    0.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};
    use ott3r_geom::umeyama::umeyama;

    /// Pairs on a bumpy surface 2-4 units in front of a camera at the origin, `dst = g(src)`.
    fn pairs(g: &Sim3, n: usize) -> Vec<OverlapPair> {
        (0..n)
            .map(|i| {
                let (u, v) = (
                    (i % 50) as f64 / 50.0 - 0.5,
                    (i / 50) as f64 / (n / 50) as f64 - 0.5,
                );
                let z = 3.0 + 0.5 * (7.0 * u).sin() * (5.0 * v).cos();
                let dst = [u * z, v * z, z];
                // src = g^-1(dst)
                let d = Vector3::from(dst) - g.translation;
                let s = g.rotation.transpose() * d / g.scale;
                OverlapPair {
                    src: [s.x, s.y, s.z],
                    dst,
                    range: Vector3::from(dst).norm(),
                    weight: 1.0,
                }
            })
            .collect()
    }

    fn truth() -> Sim3 {
        Sim3 {
            scale: 0.4,
            rotation: *Rotation3::from_euler_angles(0.3, -0.5, 1.1).matrix(),
            translation: Vector3::new(0.7, -1.2, 2.0),
        }
    }

    fn error(a: &Sim3, b: &Sim3) -> f64 {
        ((a.scale - b.scale) / b.scale)
            .abs()
            .max((a.rotation - b.rotation).abs().max())
            .max((a.translation - b.translation).abs().max())
    }

    #[test]
    fn exact_overlaps_give_the_transform_and_a_zero_residual() {
        let p = pairs(&truth(), 2000);
        let fit = robust_sim3(&p).unwrap();
        assert!(error(&fit.sim, &truth()) < 1e-9, "{:?}", fit.sim);
        assert!(fit.median_residual < 1e-9);
    }

    #[test]
    fn a_fifth_of_flying_pixels_moves_least_squares_but_not_the_robust_fit() {
        let mut p = pairs(&truth(), 5000);
        // Every fifth pair: the new prediction puts the pixel 1.5-3x deeper along its ray, as
        // flying pixels at a depth edge or a misjudged sky do; confidence stays high.
        for (k, q) in p.iter_mut().enumerate().filter(|(k, _)| k % 5 == 0) {
            let f = 1.5 + (k % 7) as f64 / 4.0;
            let g = truth();
            let moved =
                (g.rotation.transpose() * (Vector3::from(q.dst) * f - g.translation)) / g.scale;
            q.src = [moved.x, moved.y, moved.z];
        }
        // Small noise on every pair (0.2% of depth).
        for (k, q) in p.iter_mut().enumerate() {
            let e = 0.002 * q.range * ((k as f64 * 12.9898).sin() * 43758.5453).fract();
            q.dst[k % 3] += e;
        }
        let (src, dst): (Vec<_>, Vec<_>) = p.iter().map(|q| (q.src, q.dst)).unzip();
        let ls = umeyama(&src, &dst, true).unwrap();
        let fit = robust_sim3(&p).unwrap();
        let (e_ls, e_rob) = (error(&ls, &truth()), error(&fit.sim, &truth()));
        assert!(e_ls > 0.05, "least squares should be pulled off: {e_ls}");
        assert!(
            e_rob < 2e-3,
            "robust fit off by {e_rob} (least squares {e_ls}), {} rounds",
            fit.rounds
        );
        assert!(fit.median_residual < 0.003, "{}", fit.median_residual);
    }

    #[test]
    fn confidence_weights_discount_the_doubtful_pairs() {
        // Half the pairs are wrong but the teacher said so: their weight is 1e-3.
        let mut p = pairs(&truth(), 2000);
        for q in p.iter_mut().step_by(2) {
            q.src = [q.src[0] + 1.0, q.src[1] * 2.0, q.src[2] - 0.5];
            q.weight = 1e-3;
        }
        let fit = robust_sim3(&p).unwrap();
        assert!(error(&fit.sim, &truth()) < 1e-6, "{:?}", fit.sim);
    }

    #[test]
    fn the_weighted_median_follows_the_weights() {
        assert_eq!(weighted_median(&[1.0, 2.0, 3.0], &[1.0, 1.0, 1.0]), 2.0);
        assert_eq!(weighted_median(&[1.0, 2.0, 3.0], &[0.1, 0.1, 5.0]), 3.0);
        assert_eq!(weighted_median(&[5.0, f64::NAN], &[0.0, 1.0]), 0.0);
    }

    #[test]
    fn a_pair_on_the_camera_centre_is_an_error() {
        let mut p = pairs(&truth(), 100);
        p[7].range = 0.0;
        assert!(robust_sim3(&p).unwrap_err().to_string().contains("pair 7"));
    }
}
