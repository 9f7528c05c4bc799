//! Which frames form one N-view sample: pure functions over a scene's ordered frame list of
//! length `T`, following the OTT3R reference rules.
//!
//! Two strategies exist. *Temporal* samples are N consecutive frames (small baselines, easy
//! for the teacher). *Strided* samples spread N frames over the whole sequence with jitter
//! (wide baselines, the "hard" samples). A scene's sample `i` is strided or temporal by a
//! Bresenham interleaving of the hard ratio, so the mix is exact over any prefix of samples
//! rather than only in expectation.
//!
//! All randomness comes from the caller's [`Rng`], which callers seed per sample with
//! [`crate::rng::derive_seed`], so a sample never depends on the order samples are made in.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::rng::Rng;

/// How a sample's frames are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Strategy {
    /// N consecutive frames; see [`temporal`].
    Temporal,
    /// N frames spread over the sequence with jitter; see [`strided`].
    Strided,
}

impl Strategy {
    /// The serialized name: `"temporal"` or `"strided"`.
    pub fn as_str(&self) -> &'static str {
        match self {
            Strategy::Temporal => "temporal",
            Strategy::Strided => "strided",
        }
    }
}

/// Rounds to the nearest integer, ties to even (`2.5 -> 2`, `3.5 -> 4`), as `np.round` does;
/// `f64::round` would round ties away from zero and move tie frames off the reference.
fn round_half_even(x: f64) -> f64 {
    x.round_ties_even()
}

/// N consecutive frames: `[s, s+1, ..., s+N-1]` with `s` uniform in `[0, T-N]` inclusive;
/// all frames `[0, T)` when `T <= N`.
///
/// The paper only says "consecutive frames"; a uniformly random start is our choice, so
/// every window position is equally likely and every frame can appear.
pub fn temporal(t: usize, n: usize, rng: &mut Rng) -> Vec<usize> {
    if t <= n {
        return (0..t).collect();
    }
    // t > n, so the count of starts t - n + 1 is at least 2 and fits u64, and the draw,
    // being at most t - n, fits usize.
    let start = rng.below((t - n + 1) as u64) as usize;
    (start..start + n).collect()
}

/// The base positions `linspace(0, T-1, N)` with numpy's arithmetic: with step
/// `w = (T-1)/(N-1)`, `base_k = k * w` for `k < N-1` and `base_{N-1} = T-1` exactly.
///
/// Numpy multiplies by the rounded step rather than dividing `k*(T-1)` by `N-1`; the two
/// differ in the last bit for some `(T, N, k)` (e.g. `T=30, N=15, k=7`: `14.500000000000002`
/// against `14.5`), and that bit decides ties in [`round_half_even`], so it is copied.
fn linspace_bases(t: usize, n: usize) -> (Vec<f64>, f64) {
    let last = (t - 1) as f64;
    let w = last / (n - 1) as f64;
    let bases = (0..n)
        .map(|k| if k + 1 == n { last } else { k as f64 * w })
        .collect();
    (bases, w)
}

/// One strided draw: `clip(round_half_even(base_k + U(-jitter*w, +jitter*w)), 0, T-1)` for
/// every `k`, sorted ascending.
fn strided_draw(bases: &[f64], w: f64, last: f64, jitter: f64, rng: &mut Rng) -> Vec<usize> {
    let half = jitter * w;
    let mut indices: Vec<usize> = bases
        .iter()
        .map(|&b| {
            let x = round_half_even(b + rng.uniform(-half, half));
            // `clamp` passes NaN through (from a non-finite jitter); `as` maps it to 0, and
            // the resulting duplicates send the caller into its bounded retry loop.
            x.clamp(0.0, last) as usize
        })
        .collect();
    indices.sort_unstable();
    indices
}

/// Ascending and without repeats; `v` must already be sorted.
fn all_unique_sorted(v: &[usize]) -> bool {
    v.windows(2).all(|p| p[0] < p[1])
}

/// How many jittered redraws to try before giving up on jitter.
const MAX_RETRIES: usize = 1000;

/// N frames spread over the sequence: with `w = (T-1)/(N-1)` and `base_k` from
/// `linspace(0, T-1, N)` (numpy arithmetic), each index is
/// `clip(round_half_even(base_k + U(-jitter*w, +jitter*w)), 0, T-1)`, sorted ascending.
///
/// If the indices are not all distinct, all of them are redrawn with `retry_jitter` instead
/// of `jitter`, until distinct (the reference uses jitter 0.35 and retries at 0.40). The
/// reference retries forever; we stop after 1000 retries and return
/// `round_half_even(base_k)`, which is distinct whenever `T > N` since then `w > 1`.
///
/// Edge cases: `N == 0` gives no frames; `T <= N` gives all frames `[0, T)`; `N == 1` gives
/// one frame uniform in `[0, T-1]`.
///
/// `jitter` and `retry_jitter` are meant to lie in `[0, 0.5)`; other values do not panic but
/// make duplicates, and so the fallback, more likely.
pub fn strided(t: usize, n: usize, jitter: f64, retry_jitter: f64, rng: &mut Rng) -> Vec<usize> {
    if n == 0 {
        return Vec::new();
    }
    if t <= n {
        return (0..t).collect();
    }
    if n == 1 {
        // linspace(0, T-1, 1) is just [0], which would always pick the first frame;
        // a uniform frame keeps single-view samples covering the sequence.
        return vec![rng.below(t as u64) as usize];
    }
    let (bases, w) = linspace_bases(t, n);
    let last = (t - 1) as f64;

    let first = strided_draw(&bases, w, last, jitter, rng);
    if all_unique_sorted(&first) {
        return first;
    }
    for _ in 0..MAX_RETRIES {
        let retry = strided_draw(&bases, w, last, retry_jitter, rng);
        if all_unique_sorted(&retry) {
            return retry;
        }
    }
    bases
        .iter()
        .map(|&b| round_half_even(b).clamp(0.0, last) as usize)
        .collect()
}

/// Whether sample `i` of a scene is strided: `floor((i+1)*r) > floor(i*r)` with
/// `r = hard_ratio` (Bresenham interleaving).
///
/// Of the first `m` samples exactly `floor(m*r)` are strided, spread evenly: `r = 0` never,
/// `r = 1` always, `r = 0.5` alternates starting with temporal at `i = 0`. Ratios below 0
/// behave as 0 and above 1 as 1.
pub fn is_strided(i: usize, hard_ratio: f64) -> bool {
    ((i + 1) as f64 * hard_ratio).floor() > (i as f64 * hard_ratio).floor()
}

/// Samples to draw from a scene of `T` frames: `min(max_samples, passes · floor(T / N))`; 0
/// when `N == 0`.
///
/// `floor(T / N)` is the number of disjoint N-frame windows, so with one pass (the reference)
/// a scene is not sampled more densely than its frames can support; each further pass draws
/// as many again.
pub fn samples_per_scene(t: usize, n: usize, passes: usize, max_samples: usize) -> usize {
    t.checked_div(n)
        .map_or(0, |windows| windows.saturating_mul(passes).min(max_samples))
}

/// Windows of `n` consecutive frames covering all `t` frames in order, each sharing `overlap`
/// frames with the one before: starts 0, n - overlap, 2 (n - overlap), ..., and a last window
/// moved back to end at frame t - 1 (so it may share more than `overlap`). One window of all
/// frames when t <= n. Needs `overlap < n` (a step of at least one frame).
pub fn chunks(t: usize, n: usize, overlap: usize) -> Vec<Vec<usize>> {
    assert!(
        overlap < n,
        "chunks: overlap {overlap} must be below the window size {n}"
    );
    if t <= n {
        return if t == 0 {
            Vec::new()
        } else {
            vec![(0..t).collect()]
        };
    }
    let step = n - overlap;
    let mut out = Vec::new();
    let mut start = 0;
    loop {
        let s = start.min(t - n);
        out.push((s..s + n).collect());
        if s + n >= t {
            return out;
        }
        start += step;
    }
}

/// One sample: which strategy chose it and its frame indices (sorted, distinct, in `[0, T)`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct SampleSpec {
    pub strategy: Strategy,
    pub frames: Vec<usize>,
}

/// Sample `index` of a scene: [`strided`]`(T, N, jitter, retry_jitter)` when
/// [`is_strided`]`(index, hard_ratio)`, otherwise [`temporal`]`(T, N)`.
pub fn sample(
    t: usize,
    n: usize,
    index: usize,
    hard_ratio: f64,
    jitter: f64,
    retry_jitter: f64,
    rng: &mut Rng,
) -> SampleSpec {
    if is_strided(index, hard_ratio) {
        SampleSpec {
            strategy: Strategy::Strided,
            frames: strided(t, n, jitter, retry_jitter, rng),
        }
    } else {
        SampleSpec {
            strategy: Strategy::Temporal,
            frames: temporal(t, n, rng),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_cover_every_frame_in_order_with_the_overlap() {
        assert_eq!(chunks(0, 4, 1), Vec::<Vec<usize>>::new());
        assert_eq!(chunks(3, 4, 1), vec![vec![0, 1, 2]]);
        assert_eq!(chunks(4, 4, 1), vec![vec![0, 1, 2, 3]]);
        assert_eq!(chunks(7, 4, 1), vec![vec![0, 1, 2, 3], vec![3, 4, 5, 6]]);
        // The last window moves back to end at the last frame: it shares 3 frames, not 1.
        assert_eq!(chunks(6, 4, 1), vec![vec![0, 1, 2, 3], vec![2, 3, 4, 5]]);
        for (t, n, o) in [(100, 8, 2), (37, 5, 4), (9, 8, 7), (1000, 20, 4)] {
            let w = chunks(t, n, o);
            let mut seen = vec![false; t];
            for (i, win) in w.iter().enumerate() {
                assert_eq!(win.len(), n);
                assert!(win.windows(2).all(|p| p[1] == p[0] + 1));
                if i > 0 {
                    let shared = win.iter().filter(|f| w[i - 1].contains(f)).count();
                    assert!(shared >= o, "window {i} of ({t},{n},{o}) shares {shared}");
                }
                win.iter().for_each(|&f| seen[f] = true);
            }
            assert!(seen.iter().all(|&s| s), "({t},{n},{o}) misses a frame");
        }
    }
    // Not the prelude glob: it exports proptest's own `Rng` and `Strategy` traits.
    use proptest::prelude::{any, prop_assert, prop_assert_eq, proptest, TestCaseError};

    fn no_jitter(t: usize, n: usize) -> Vec<usize> {
        strided(t, n, 0.0, 0.0, &mut Rng::new(0))
    }

    #[test]
    fn strategy_names_and_serde() {
        assert_eq!(Strategy::Temporal.as_str(), "temporal");
        assert_eq!(Strategy::Strided.as_str(), "strided");
        for s in [Strategy::Temporal, Strategy::Strided] {
            let json = serde_json::to_string(&s).expect("serialize");
            assert_eq!(json, format!("\"{}\"", s.as_str()));
            let back: Strategy = serde_json::from_str(&json).expect("deserialize");
            assert_eq!(back, s);
        }
        assert!(serde_json::from_str::<Strategy>("\"Temporal\"").is_err());
    }

    #[test]
    fn round_half_even_matches_numpy() {
        assert_eq!(round_half_even(0.5), 0.0);
        assert_eq!(round_half_even(1.5), 2.0);
        assert_eq!(round_half_even(2.5), 2.0);
        assert_eq!(round_half_even(3.5), 4.0);
        assert_eq!(round_half_even(2.4999), 2.0);
        assert_eq!(round_half_even(2.5001), 3.0);
        assert_eq!(round_half_even(-0.5), 0.0);
        assert_eq!(round_half_even(-1.5), -2.0);
    }

    #[test]
    fn strided_without_jitter_is_rounded_linspace() {
        // linspace(0, 9, 4) = 0, 3, 6, 9.
        assert_eq!(no_jitter(10, 4), vec![0, 3, 6, 9]);
        // linspace(0, 10, 3) = 0, 5, 10.
        assert_eq!(no_jitter(11, 3), vec![0, 5, 10]);
        // linspace(0, 5, 3) = 0, 2.5, 5; the tie goes to the even 2.
        assert_eq!(no_jitter(6, 3), vec![0, 2, 5]);
        // linspace(0, 7, 3) = 0, 3.5, 7; the tie goes to the even 4.
        assert_eq!(no_jitter(8, 3), vec![0, 4, 7]);
        // linspace(0, 1, 2) = 0, 1.
        assert_eq!(no_jitter(2, 2), vec![0, 1]);
    }

    #[test]
    fn strided_without_jitter_long_sequence() {
        // base_k = k * 999/19, 999/19 = 52.5789...
        let v = no_jitter(1000, 20);
        assert_eq!(v.len(), 20);
        assert_eq!(v[0], 0);
        assert_eq!(v[1], 53); // 52.58
        assert_eq!(v[2], 105); // 105.16
        assert_eq!(v[3], 158); // 157.74
        assert_eq!(v[4], 210); // 210.32
        assert_eq!(v[5], 263); // 262.89
        assert_eq!(v[10], 526); // 525.79
        assert_eq!(v[18], 946); // 946.42
        assert_eq!(v[19], 999);
    }

    #[test]
    fn strided_follows_numpy_linspace_bits_at_ties() {
        // w = 29/14 rounds to 2.0714285714285716, and 7 * w to 14.500000000000002, which
        // np.round takes to 15 (exact 7*29/14 = 14.5 would go to 14).
        let v = no_jitter(30, 15);
        assert_eq!(v[6], 12); // 12.43
        assert_eq!(v[7], 15);
        assert_eq!(v[8], 17); // 16.57
    }

    #[test]
    fn strided_edge_cases() {
        assert_eq!(no_jitter(20, 20), (0..20).collect::<Vec<_>>());
        assert_eq!(no_jitter(5, 8), vec![0, 1, 2, 3, 4]);
        assert_eq!(no_jitter(0, 3), Vec::<usize>::new());
        assert_eq!(no_jitter(10, 0), Vec::<usize>::new());
        assert_eq!(no_jitter(1, 1), vec![0]);
    }

    #[test]
    fn strided_single_view_is_uniform_over_frames() {
        let mut rng = Rng::new(5);
        let mut seen = [false; 10];
        for _ in 0..1000 {
            let v = strided(10, 1, 0.35, 0.4, &mut rng);
            assert_eq!(v.len(), 1);
            seen[v[0]] = true;
        }
        assert!(seen.iter().all(|&s| s));
    }

    #[test]
    fn strided_falls_back_to_base_positions() {
        // Jitter of +-10 frames over 21 frames clips most draws to the ends, so 20 distinct
        // indices never come up and the fallback applies: round_half_even(k * 20/19), where
        // 9 * 20/19 = 9.47 -> 9 and 10 * 20/19 = 10.53 -> 11.
        let v = strided(21, 20, 10.0, 10.0, &mut Rng::new(1));
        let expected: Vec<usize> = (0..10).chain(11..21).collect();
        assert_eq!(v, expected);
    }

    #[test]
    fn strided_retries_with_retry_jitter() {
        // The first draw (jitter +-10 frames) is as good as never distinct; a zero retry
        // jitter then gives the base positions on the first retry.
        let v = strided(21, 20, 10.0, 0.0, &mut Rng::new(2));
        let expected: Vec<usize> = (0..10).chain(11..21).collect();
        assert_eq!(v, expected);
    }

    #[test]
    fn strided_non_finite_jitter_does_not_panic() {
        for j in [f64::NAN, f64::INFINITY, -1.0] {
            let v = strided(100, 10, j, j, &mut Rng::new(3));
            assert_eq!(v.len(), 10);
            assert!(all_unique_sorted(&v));
            assert!(v.iter().all(|&i| i < 100));
        }
    }

    #[test]
    fn temporal_windows_are_consecutive_and_cover_all_starts() {
        let mut rng = Rng::new(11);
        let mut starts = [0u32; 3];
        for _ in 0..3000 {
            let v = temporal(5, 3, &mut rng);
            assert_eq!(v.len(), 3);
            assert_eq!(v[1], v[0] + 1);
            assert_eq!(v[2], v[0] + 2);
            assert!(v[2] <= 4);
            starts[v[0]] += 1;
        }
        // Expected 1,000 each.
        assert!(
            starts.iter().all(|&c| (850..=1150).contains(&c)),
            "{starts:?}"
        );
    }

    #[test]
    fn temporal_edge_cases() {
        let mut rng = Rng::new(0);
        assert_eq!(temporal(3, 5, &mut rng), vec![0, 1, 2]);
        assert_eq!(temporal(4, 4, &mut rng), vec![0, 1, 2, 3]);
        assert_eq!(temporal(0, 2, &mut rng), Vec::<usize>::new());
        assert_eq!(temporal(7, 0, &mut rng), Vec::<usize>::new());
    }

    fn strided_pattern(r: f64, len: usize) -> Vec<bool> {
        (0..len).map(|i| is_strided(i, r)).collect()
    }

    #[test]
    fn is_strided_interleaves() {
        assert_eq!(strided_pattern(0.0, 6), vec![false; 6]);
        assert_eq!(strided_pattern(1.0, 6), vec![true; 6]);
        let (f, t) = (false, true);
        assert_eq!(strided_pattern(0.5, 6), vec![f, t, f, t, f, t]);
        // floor((i+1)*0.3) for i = 0..=10: 0 0 0 1 1 1 2 2 2 3 3, against floor(i*0.3):
        // 0 0 0 0 1 1 1 2 2 2 3; strided where they step up, at i = 3, 6, 9.
        assert_eq!(
            strided_pattern(0.3, 11),
            vec![f, f, f, t, f, f, t, f, f, t, f]
        );
        assert_eq!(strided_pattern(-0.5, 4), vec![false; 4]);
        assert_eq!(strided_pattern(2.0, 4), vec![true; 4]);
    }

    #[test]
    fn is_strided_count_is_exact_over_prefixes() {
        for &r in &[0.25, 0.3, 0.5, 0.7] {
            for m in 0..200usize {
                let count = (0..m).filter(|&i| is_strided(i, r)).count();
                assert_eq!(count, (m as f64 * r).floor() as usize, "r={r}, m={m}");
            }
        }
    }

    #[test]
    fn samples_per_scene_cases() {
        assert_eq!(samples_per_scene(20, 20, 1, 5), 1);
        assert_eq!(samples_per_scene(10, 20, 1, 5), 0);
        assert_eq!(samples_per_scene(1000, 20, 1, 3), 3);
        assert_eq!(samples_per_scene(1000, 20, 1, 100), 50);
        assert_eq!(samples_per_scene(1019, 20, 1, 100), 50);
        assert_eq!(samples_per_scene(1000, 0, 1, 100), 0);
        assert_eq!(samples_per_scene(0, 4, 1, 100), 0);
        assert_eq!(samples_per_scene(1000, 20, 1, 0), 0);
        // Further passes draw floor(T / N) more each, still under the cap.
        assert_eq!(samples_per_scene(1000, 20, 3, 1000), 150);
        assert_eq!(samples_per_scene(1000, 20, 3, 120), 120);
        assert_eq!(samples_per_scene(19, 20, 8, 1000), 0);
    }

    #[test]
    fn sample_picks_strategy_by_index() {
        let mut rng = Rng::new(4);
        let a = sample(100, 10, 0, 0.5, 0.35, 0.4, &mut rng);
        assert_eq!(a.strategy, Strategy::Temporal);
        assert_eq!(a.frames.len(), 10);
        assert!(a.frames.windows(2).all(|p| p[1] == p[0] + 1));
        let b = sample(100, 10, 1, 0.5, 0.35, 0.4, &mut rng);
        assert_eq!(b.strategy, Strategy::Strided);
        assert_eq!(b.frames.len(), 10);
        assert_eq!(
            sample(100, 10, 7, 0.0, 0.35, 0.4, &mut rng).strategy,
            Strategy::Temporal
        );
        assert_eq!(
            sample(100, 10, 7, 1.0, 0.35, 0.4, &mut rng).strategy,
            Strategy::Strided
        );
    }

    #[test]
    fn sample_is_reproducible_from_its_seed() {
        let seed = crate::rng::derive_seed(9, "scene", 4);
        let a = sample(500, 16, 4, 0.5, 0.35, 0.4, &mut Rng::new(seed));
        let b = sample(500, 16, 4, 0.5, 0.35, 0.4, &mut Rng::new(seed));
        assert_eq!(a, b);
        let json = serde_json::to_string(&a).expect("serialize");
        assert!(json.contains("\"strategy\":\"temporal\""), "{json}");
    }

    fn check_indices(v: &[usize], t: usize, n: usize) -> Result<(), TestCaseError> {
        prop_assert_eq!(v.len(), t.min(n));
        prop_assert!(all_unique_sorted(v), "not sorted and unique: {:?}", v);
        prop_assert!(v.iter().all(|&i| i < t), "out of range: {:?}", v);
        Ok(())
    }

    proptest! {
        #[test]
        fn prop_strided_indices_are_valid_and_spread(
            t in 1usize..2000,
            n in 1usize..64,
            seed in any::<u64>(),
            jitter in 0.0f64..=0.5,
            retry_jitter in 0.0f64..=0.5,
        ) {
            let v = strided(t, n, jitter, retry_jitter, &mut Rng::new(seed));
            check_indices(&v, t, n)?;
            if t > n && n >= 2 {
                let w = (t - 1) as f64 / (n - 1) as f64;
                // Either draw may have produced the result, so bound by the larger jitter.
                let j = jitter.max(retry_jitter);
                let eps = 1e-9;
                let first = v[0] as f64;
                let last = v[n - 1] as f64;
                prop_assert!(first <= j * w + 0.5 + eps, "first {} with w {}", first, w);
                prop_assert!(
                    last >= (t - 1) as f64 - j * w - 0.5 - eps,
                    "last {} with w {}", last, w
                );
                let lo = w * (1.0 - 2.0 * j) - 1.0 - eps;
                let hi = w * (1.0 + 2.0 * j) + 1.0 + eps;
                for p in v.windows(2) {
                    let gap = (p[1] - p[0]) as f64;
                    prop_assert!(lo <= gap && gap <= hi, "gap {} outside [{}, {}]", gap, lo, hi);
                }
            }
        }

        #[test]
        fn prop_temporal_indices_are_valid_and_consecutive(
            t in 1usize..2000,
            n in 1usize..64,
            seed in any::<u64>(),
        ) {
            let v = temporal(t, n, &mut Rng::new(seed));
            check_indices(&v, t, n)?;
            prop_assert!(v.windows(2).all(|p| p[1] == p[0] + 1));
        }

        #[test]
        fn prop_sample_indices_are_valid(
            t in 1usize..2000,
            n in 1usize..64,
            index in 0usize..1000,
            hard_ratio in 0.0f64..=1.0,
            seed in any::<u64>(),
            jitter in 0.0f64..=0.5,
        ) {
            let s = sample(t, n, index, hard_ratio, jitter, 0.4, &mut Rng::new(seed));
            check_indices(&s.frames, t, n)?;
            let expected = if is_strided(index, hard_ratio) {
                Strategy::Strided
            } else {
                Strategy::Temporal
            };
            prop_assert_eq!(s.strategy, expected);
        }
    }
}
