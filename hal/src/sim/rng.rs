//! A small deterministic random number generator (SplitMix64).
//!
//! The simulator must give the same frames for the same seed on every
//! platform and crate version, so it carries its own generator instead of
//! depending on one whose stream may change.

/// SplitMix64 (Steele, Lea and Flood 2014): one 64-bit add and a mixing
/// function per draw. Good enough statistically for scene generation and
/// sensor noise, and fast.
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
}

const GOLDEN_GAMMA: u64 = 0x9e37_79b9_7f4a_7c15;

/// The SplitMix64 finaliser: a bijective mix of 64 bits.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Derives an independent seed from a seed and a stream label, so that
/// changing one part of a scene (say, the number of drops) does not change
/// the random draws of another (the walkers).
pub fn derive_seed(seed: u64, stream: u64) -> u64 {
    mix64(seed ^ mix64(stream.wrapping_add(GOLDEN_GAMMA)))
}

impl Rng {
    /// A generator whose stream is fixed by `seed` alone.
    pub fn new(seed: u64) -> Self {
        Rng { state: seed }
    }

    /// The next 64 uniformly distributed bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN_GAMMA);
        mix64(self.state)
    }

    /// Uniform in [0, 1).
    #[inline]
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi) (or `lo` when the range is empty).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        if hi <= lo {
            lo
        } else {
            lo + (hi - lo) * self.next_f64()
        }
    }

    /// Approximately standard normal: the sum of four uniforms from one
    /// 64-bit draw (Irwin–Hall, variance 1/3), rescaled. Bounded at ±3.46,
    /// which is what a sensor-noise model wants anyway.
    #[inline]
    pub fn next_gaussish(&mut self) -> f32 {
        let r = self.next_u64();
        let sum = (r & 0xffff) + ((r >> 16) & 0xffff) + ((r >> 32) & 0xffff) + (r >> 48);
        // Each field is uniform on 0..=65535 with mean 32767.5.
        const SCALE: f32 = 1.732_050_8 / 65536.0; // sqrt(3) / 65536
        (sum as f32 - 4.0 * 32767.5) * SCALE
    }
}

#[cfg(test)]
mod tests {
    use super::Rng;
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn same_seed_same_stream() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        for _ in 0..100 {
            assert_eq!(a.next_u64(), b.next_u64());
        }
        assert_ne!(Rng::new(7).next_u64(), Rng::new(8).next_u64());
    }

    #[test]
    fn known_first_value() {
        // Reference value of SplitMix64 seeded with 0 (as in the original paper's code).
        assert_eq!(Rng::new(0).next_u64(), 0xe220_a839_7b1d_cdaf);
    }

    #[test]
    fn uniform_mean_and_gaussish_moments() {
        let mut rng = Rng::new(42);
        let n = 100_000;
        let mean: f64 = (0..n).map(|_| rng.next_f64()).sum::<f64>() / n as f64;
        assert!((mean - 0.5).abs() < 0.01, "mean {mean}");
        let samples: Vec<f64> = (0..n).map(|_| rng.next_gaussish() as f64).collect();
        let m = samples.iter().sum::<f64>() / n as f64;
        let var = samples.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n as f64;
        assert!(m.abs() < 0.02, "mean {m}");
        assert!((var - 1.0).abs() < 0.03, "variance {var}");
    }

    #[test]
    fn derived_streams_differ() {
        assert_ne!(derive_seed(1, 0), derive_seed(1, 1));
        assert_ne!(derive_seed(1, 0), derive_seed(2, 0));
    }

    proptest! {
        #[test]
        fn unit_interval(seed in any::<u64>()) {
            let mut rng = Rng::new(seed);
            for _ in 0..64 {
                let x = rng.next_f64();
                prop_assert!((0.0..1.0).contains(&x));
                let g = rng.next_gaussish();
                prop_assert!(g.abs() <= 3.47);
            }
        }

        #[test]
        fn range_stays_inside(seed in any::<u64>(), lo in -1e6f64..1e6, w in 0f64..1e6) {
            let mut rng = Rng::new(seed);
            let x = rng.range(lo, lo + w);
            prop_assert!(x >= lo && (x < lo + w || w == 0.0));
        }
    }
}
