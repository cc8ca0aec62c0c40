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
}

/// Layers of the ziggurat: 256, so a layer is one byte of a draw.
const LAYERS: usize = 256;
/// Where the base layer's tail starts, and every layer's area, for `exp(-x^2/2)`
/// in 256 layers (Marsaglia and Tsang, "The Ziggurat Method for Generating
/// Random Variables", J. Stat. Software 5(8), 2000).
const TAIL: f64 = 3.654_152_885_361_009;
const AREA: f64 = 0.004_928_673_233_99;

/// The ziggurat's tables: layer `i` spans `|x| < x[i]` between heights `f[i]`
/// and `f[i + 1]` (`x[0]` is the base layer's equivalent width, tail included).
struct Ziggurat {
    x: [f32; LAYERS + 1],
    f: [f32; LAYERS + 1],
    /// `x[i + 1] / x[i]`: a draw below it lies inside every layer's rectangle.
    inner: [f32; LAYERS],
}

fn ziggurat() -> &'static Ziggurat {
    static Z: std::sync::OnceLock<Ziggurat> = std::sync::OnceLock::new();
    Z.get_or_init(|| {
        let pdf = |x: f64| (-0.5 * x * x).exp();
        let mut x = [0.0f64; LAYERS + 1];
        x[0] = AREA / pdf(TAIL);
        x[1] = TAIL;
        for i in 1..LAYERS - 1 {
            x[i + 1] = (-2.0 * (AREA / x[i] + pdf(x[i])).ln()).sqrt();
        }
        x[LAYERS] = 0.0;
        let mut z = Ziggurat {
            x: [0.0; LAYERS + 1],
            f: [0.0; LAYERS + 1],
            inner: [0.0; LAYERS],
        };
        for i in 0..=LAYERS {
            z.x[i] = x[i] as f32;
            z.f[i] = pdf(x[i]) as f32;
        }
        for i in 0..LAYERS {
            z.inner[i] = (x[i + 1] / x[i]) as f32;
        }
        z
    })
}

/// A stream of standard normals by the ziggurat method: one 32-bit half of a
/// draw picks a layer and a point in it, and 99% of points are accepted by one
/// comparison (the polar method's logarithm per pair had been most of a
/// simulated capture's time).
#[derive(Clone, Debug)]
pub struct Normals {
    rng: Rng,
    spare: Option<u32>,
}

impl Normals {
    pub fn new(rng: Rng) -> Self {
        Normals { rng, spare: None }
    }

    fn bits(&mut self) -> u32 {
        match self.spare.take() {
            Some(b) => b,
            None => {
                let r = self.rng.next_u64();
                self.spare = Some((r >> 32) as u32);
                r as u32
            }
        }
    }

    /// Uniform in (0, 1].
    fn open01(&mut self) -> f64 {
        ((self.rng.next_u64() >> 11) + 1) as f64 / (1u64 << 53) as f64
    }

    pub fn draw(&mut self) -> f32 {
        const SCALE: f32 = 2.0 / (1u32 << 24) as f32;
        let z = ziggurat();
        loop {
            let b = self.bits();
            let i = (b & 0xFF) as usize;
            // Uniform in [-1, 1) from the other 24 bits.
            let u = (b >> 8) as f32 * SCALE - 1.0;
            if u.abs() < z.inner[i] {
                return u * z.x[i];
            }
            if i == 0 {
                // The tail beyond `TAIL` (Marsaglia 1964).
                loop {
                    let a = self.open01().ln() / TAIL;
                    let y = self.open01().ln();
                    if -2.0 * y >= a * a {
                        let t = (TAIL - a) as f32;
                        return if u < 0.0 { -t } else { t };
                    }
                }
            }
            let x = u * z.x[i];
            let h = z.f[i] + (z.f[i + 1] - z.f[i]) * self.open01() as f32;
            if h < (-0.5 * x * x).exp() {
                return x;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every layer has the same area, the top one included: the tables close.
    #[test]
    fn the_ziggurats_layers_have_equal_areas() {
        let z = ziggurat();
        let tail: f64 = 1.2533141373155 * libm_erfc(TAIL / 2f64.sqrt());
        let base = TAIL * (-0.5 * TAIL * TAIL).exp() + tail;
        assert!((base - AREA).abs() < 1e-9 * AREA, "base layer {base}");
        for i in 1..LAYERS {
            let a = z.x[i] as f64 * (z.f[i + 1] as f64 - z.f[i] as f64);
            assert!((a - AREA).abs() < 1e-4 * AREA, "layer {i}: area {a}");
        }
        assert_eq!(z.f[LAYERS], 1.0);
    }

    /// erfc by its continued fraction, enough for x > 2.
    fn libm_erfc(x: f64) -> f64 {
        let mut f = 0.0;
        for k in (1..200).rev() {
            f = (k as f64 / 2.0) / (x + f);
        }
        (-x * x).exp() / (std::f64::consts::PI.sqrt() * (x + f))
    }

    #[test]
    fn normals_are_independent_standard_normals() {
        let mut r = Normals::new(Rng::new(7));
        let n = 1_000_000;
        let (mut sum, mut sq, mut cross) = (0.0f64, 0.0f64, 0.0f64);
        let mut beyond = [0usize; 4];
        let mut last = 0.0f64;
        for _ in 0..n {
            let z = r.draw() as f64;
            cross += z * last;
            last = z;
            sum += z;
            sq += z * z;
            for (k, b) in beyond.iter_mut().enumerate() {
                *b += (z.abs() > (k + 1) as f64) as usize;
            }
        }
        let n = n as f64;
        let (mean, var) = (sum / n, sq / n - (sum / n).powi(2));
        // Standard errors: 1/sqrt(n) = 0.001 for the mean and for neighbours'
        // correlation, sqrt(2/n) = 0.0014 for the variance; bounds at 5 of them.
        assert!(mean.abs() < 0.005, "mean {mean}");
        assert!((var - 1.0).abs() < 0.007, "variance {var}");
        assert!(
            (cross / n).abs() < 0.005,
            "neighbours' correlation {}",
            cross / n
        );
        // Two-sided tails of the standard normal (the base layer's tail is
        // beyond 3.65), each within 5 standard errors.
        for (k, p) in [0.317_310_5, 0.045_500_3, 0.002_699_8, 0.000_063_3]
            .iter()
            .enumerate()
        {
            let seen = beyond[k] as f64 / n;
            let se = (p * (1.0 - p) / n).sqrt();
            assert!(
                (seen - p).abs() < 5.0 * se,
                "beyond {} sigma: {seen}, not {p}",
                k + 1
            );
        }
        // A stream is a function of its seed.
        let (mut x, mut y) = (
            Normals::new(Rng::derive(3, 4, 5)),
            Normals::new(Rng::derive(3, 4, 5)),
        );
        assert!((0..100).all(|_| x.draw() == y.draw()));
    }
}
