//! Deterministic random numbers that never change across crate versions.
//!
//! Datasets must be reproducible from a recipe seed alone, so this module does not use an
//! external RNG crate whose streams could change on upgrade: the generator (xoshiro256**
//! seeded through SplitMix64) and every derived operation are fixed here, and any change to
//! their output is a breaking change to every dataset built with them.

/// xoshiro256** (Blackman & Vigna), seeded through SplitMix64 from a single `u64`.
///
/// Not cryptographically secure; meant for reproducible sampling only.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rng {
    s: [u64; 4],
}

/// One SplitMix64 step: `state += 0x9e3779b97f4a7c15`, then the standard output mix.
///
/// Used only for seeding, as the xoshiro authors recommend, so that nearby seeds (0, 1, 2, ...)
/// give unrelated, never all-zero, states.
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

impl Rng {
    /// A generator whose state words are the first four SplitMix64 outputs from `seed`.
    pub fn new(seed: u64) -> Rng {
        let mut sm = seed;
        let s = [
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
        ];
        Rng { s }
    }

    /// The next 64 random bits: `rotl(s1 * 5, 7) * 9`, then the xoshiro256 state transition.
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in `[0, 1)`: `(next_u64() >> 11) * 2^-53`.
    ///
    /// The top 53 bits are used because they fill an f64 mantissa exactly, so every value is
    /// a multiple of 2^-53 and 1.0 is never returned.
    pub fn f64(&mut self) -> f64 {
        const SCALE: f64 = 1.0 / (1u64 << 53) as f64;
        (self.next_u64() >> 11) as f64 * SCALE
    }

    /// Uniform in `[lo, hi)`: `lo + (hi - lo) * f64()`.
    ///
    /// Returns `lo` when `lo == hi`. Floating-point rounding can make the result equal `hi`
    /// for some wide ranges; callers that need a strict bound must clip.
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.f64()
    }

    /// Uniform integer in `[0, n)`, without modulo bias (Lemire's multiply-and-reject method):
    /// the high word of `x * n` (128-bit product), rejecting `x` whose low word falls below
    /// `2^64 mod n`.
    ///
    /// # Panics
    /// If `n == 0`, since the range `[0, 0)` is empty.
    pub fn below(&mut self, n: u64) -> u64 {
        assert!(
            n > 0,
            "Rng::below: n must be positive (the range [0, 0) is empty)"
        );
        let mut m = u128::from(self.next_u64()) * u128::from(n);
        let mut low = m as u64;
        if low < n {
            // 2^64 mod n, computed in u64 as (2^64 - n) mod n; only needed on this rare path.
            let threshold = n.wrapping_neg() % n;
            while low < threshold {
                m = u128::from(self.next_u64()) * u128::from(n);
                low = m as u64;
            }
        }
        (m >> 64) as u64
    }

    /// Shuffles `v` in place (Fisher-Yates, from the back: swap `v[i]` with `v[below(i + 1)]`
    /// for `i = len-1, ..., 1`), so every permutation is equally likely.
    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            // i + 1 <= v.len(), which fits u64, and the draw is <= i, which fits usize.
            let j = self.below(i as u64 + 1) as usize;
            v.swap(i, j);
        }
    }
}

/// The seed of one sample: the first 8 bytes, as a little-endian `u64`, of
/// `blake3(recipe_seed as 8 LE bytes ‖ scene as UTF-8 ‖ 0xFF ‖ index as 8 LE bytes)`.
///
/// A sample's randomness then depends only on (recipe seed, scene, sample index), never on
/// processing order, thread count or sharding. The layout is part of the dataset format and
/// must not change; the 0xFF separator (a byte that never occurs in UTF-8) marks the end of
/// the scene name unmistakably.
pub fn derive_seed(recipe_seed: u64, scene: &str, index: u64) -> u64 {
    let mut hasher = blake3::Hasher::new();
    hasher.update(&recipe_seed.to_le_bytes());
    hasher.update(scene.as_bytes());
    hasher.update(&[0xFF]);
    hasher.update(&index.to_le_bytes());
    let hash = hasher.finalize();
    let mut first = [0u8; 8];
    first.copy_from_slice(&hash.as_bytes()[..8]);
    u64::from_le_bytes(first)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix64_seeding_matches_reference_state() {
        // SplitMix64 from 0 as published with xoshiro256** (prng.di.unimi.it).
        let rng = Rng::new(0);
        assert_eq!(
            rng.s,
            [
                0xe220_a839_7b1d_cdaf,
                0x6e78_9e6a_a1b9_65f4,
                0x06c4_5d18_8009_454f,
                0xf88b_b8a8_724c_81ec,
            ]
        );
    }

    #[test]
    fn first_outputs_for_seed_zero_are_stable() {
        // Checked against an independent implementation of the reference xoshiro256** code
        // from that state; a change here silently changes every dataset.
        let mut rng = Rng::new(0);
        assert_eq!(rng.next_u64(), 0x99ec_5f36_cb75_f2b4);
        assert_eq!(rng.next_u64(), 0xbf6e_1f78_4956_452a);
        assert_eq!(rng.next_u64(), 0x1a5f_849d_4933_e6e0);
    }

    #[test]
    fn same_seed_same_stream_different_seed_different_stream() {
        let a: Vec<u64> = {
            let mut r = Rng::new(42);
            (0..8).map(|_| r.next_u64()).collect()
        };
        let b: Vec<u64> = {
            let mut r = Rng::new(42);
            (0..8).map(|_| r.next_u64()).collect()
        };
        let c: Vec<u64> = {
            let mut r = Rng::new(43);
            (0..8).map(|_| r.next_u64()).collect()
        };
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn f64_is_top_53_bits_in_unit_interval() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        for _ in 0..10_000 {
            let x = a.f64();
            assert!((0.0..1.0).contains(&x), "{x}");
            assert_eq!(x, (b.next_u64() >> 11) as f64 / (1u64 << 53) as f64);
        }
    }

    #[test]
    fn uniform_stays_in_range() {
        let mut rng = Rng::new(3);
        for _ in 0..10_000 {
            let x = rng.uniform(-2.5, 4.0);
            assert!((-2.5..4.0).contains(&x), "{x}");
        }
        assert_eq!(rng.uniform(1.5, 1.5), 1.5);
    }

    #[test]
    fn below_stays_in_range_and_is_roughly_uniform() {
        let mut rng = Rng::new(12345);
        let n = 6u64;
        let draws = 60_000;
        let mut counts = [0u32; 6];
        for _ in 0..draws {
            let x = rng.below(n);
            assert!(x < n);
            counts[x as usize] += 1;
        }
        // Expected 10,000 each with standard deviation ~91; +-600 is over 6 sigma.
        for (bucket, &c) in counts.iter().enumerate() {
            assert!((9_400..=10_600).contains(&c), "bucket {bucket}: {c}");
        }
    }

    #[test]
    fn below_handles_extremes() {
        let mut rng = Rng::new(1);
        for _ in 0..100 {
            assert_eq!(rng.below(1), 0);
        }
        // A bound just above 2^63 rejects almost half the raw draws: the loop must still end
        // and stay in range.
        let n = (1u64 << 63) + 1;
        for _ in 0..1000 {
            assert!(rng.below(n) < n);
        }
        let _ = rng.below(u64::MAX);
    }

    #[test]
    #[should_panic(expected = "n must be positive")]
    fn below_zero_panics() {
        Rng::new(0).below(0);
    }

    #[test]
    fn shuffle_is_a_permutation_and_deterministic() {
        let mut a: Vec<u32> = (0..50).collect();
        let mut b = a.clone();
        Rng::new(9).shuffle(&mut a);
        Rng::new(9).shuffle(&mut b);
        assert_eq!(a, b);
        assert_ne!(a, (0..50).collect::<Vec<_>>());
        let mut sorted = a.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, (0..50).collect::<Vec<_>>());

        let mut empty: [u8; 0] = [];
        Rng::new(0).shuffle(&mut empty);
        let mut one = [5];
        Rng::new(0).shuffle(&mut one);
        assert_eq!(one, [5]);
    }

    #[test]
    fn shuffle_reaches_every_permutation_of_three() {
        let mut seen = std::collections::HashMap::new();
        let mut rng = Rng::new(77);
        for _ in 0..6_000 {
            let mut v = [0, 1, 2];
            rng.shuffle(&mut v);
            *seen.entry(v).or_insert(0u32) += 1;
        }
        assert_eq!(seen.len(), 6);
        // Expected 1,000 each, standard deviation ~29.
        assert!(
            seen.values().all(|&c| (800..=1_200).contains(&c)),
            "{seen:?}"
        );
    }

    #[test]
    fn derive_seed_is_blake3_of_the_documented_layout() {
        let mut bytes = Vec::new();
        bytes.extend_from_slice(&7u64.to_le_bytes());
        bytes.extend_from_slice("scene_a".as_bytes());
        bytes.push(0xFF);
        bytes.extend_from_slice(&3u64.to_le_bytes());
        let hash = blake3::hash(&bytes);
        let mut first = [0u8; 8];
        first.copy_from_slice(&hash.as_bytes()[..8]);
        assert_eq!(derive_seed(7, "scene_a", 3), u64::from_le_bytes(first));
    }

    #[test]
    fn derive_seed_differs_when_any_component_differs() {
        let base = derive_seed(1, "scene", 0);
        assert_eq!(base, derive_seed(1, "scene", 0));
        assert_ne!(base, derive_seed(2, "scene", 0));
        assert_ne!(base, derive_seed(1, "scenf", 0));
        assert_ne!(base, derive_seed(1, "scene", 1));
        assert_ne!(base, derive_seed(1, "", 0));
        assert_ne!(derive_seed(1, "a", 0), derive_seed(1, "a\u{0}", 0));
    }
}
