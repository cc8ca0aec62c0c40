//! A small seeded random number generator (SplitMix64) for the simulated world.
//! Deterministic across platforms and thread counts: every stream is derived
//! from (seed, purpose, index), never from shared state.

#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    /// An independent stream for `(seed, a, b)`.
    pub fn derive(seed: u64, a: u64, b: u64) -> Self {
        let mut r = Rng::new(seed);
        r.0 ^= a.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        r.next_u64();
        r.0 ^= b.wrapping_mul(0x94D0_49BB_1331_11EB);
        r.next_u64();
        r
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Two independent standard normals (Marsaglia's polar method: a point
    /// uniform in the unit disc, one logarithm and one square root for the
    /// pair; Box-Muller's cosine and second logarithm per value were 45% of a
    /// simulated capture's time).
    pub fn normal_pair(&mut self) -> (f32, f32) {
        const SCALE: f64 = 2.0 / (1u64 << 53) as f64;
        loop {
            let u = (self.next_u64() >> 11) as f64 * SCALE - 1.0;
            let v = (self.next_u64() >> 11) as f64 * SCALE - 1.0;
            let s = u * u + v * v;
            if s > 0.0 && s < 1.0 {
                let m = (-2.0 * s.ln() / s).sqrt();
                return ((u * m) as f32, (v * m) as f32);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_pairs_are_independent_standard_normals() {
        let mut r = Rng::new(7);
        let n = 400_000;
        let (mut sum, mut sq, mut cross) = (0.0f64, 0.0f64, 0.0f64);
        let (mut beyond2, mut beyond3) = (0usize, 0usize);
        for _ in 0..n / 2 {
            let (a, b) = r.normal_pair();
            cross += a as f64 * b as f64;
            for z in [a as f64, b as f64] {
                sum += z;
                sq += z * z;
                beyond2 += (z.abs() > 2.0) as usize;
                beyond3 += (z.abs() > 3.0) as usize;
            }
        }
        let n = n as f64;
        let (mean, var) = (sum / n, sq / n - (sum / n).powi(2));
        // Standard errors: 1/sqrt(n) = 0.0016 for the mean, sqrt(2/n) = 0.0022
        // for the variance; bounds at about 5 of them.
        assert!(mean.abs() < 0.008, "mean {mean}");
        assert!((var - 1.0).abs() < 0.012, "variance {var}");
        assert!(
            (cross / (n / 2.0)).abs() < 0.012,
            "pair correlation {}",
            cross / (n / 2.0)
        );
        // Two-sided tails of the standard normal: 4.550% beyond 2, 0.270% beyond 3.
        let (p2, p3) = (beyond2 as f64 / n, beyond3 as f64 / n);
        assert!((p2 - 0.0455).abs() < 0.0017, "beyond 2 sigma {p2}");
        assert!((p3 - 0.0027).abs() < 0.0004, "beyond 3 sigma {p3}");
        // A stream is a function of its seed.
        let (mut x, mut y) = (Rng::derive(3, 4, 5), Rng::derive(3, 4, 5));
        assert!((0..100).all(|_| x.normal_pair() == y.normal_pair()));
    }
}
