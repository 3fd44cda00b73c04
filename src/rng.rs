//! A small, portable, seedable generator, so that seeded outputs (`osis init --seed S`, a
//! simulated split) are the same bytes on every machine: SplitMix64 (Steele et al. 2014).

/// SplitMix64 with uniform and normal draws.
#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// A generator for a named sub-stream, independent of the parent's position.
    pub fn derive(seed: u64, stream: &str) -> Self {
        let mut h = Self(seed ^ 0x5EED_0F05_1500_0000);
        for b in stream.bytes() {
            h.0 ^= b as u64;
            h.next_u64();
        }
        Self(h.next_u64())
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in (0, 1].
    pub fn unit(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 1.0) / (1u64 << 53) as f64
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.unit() - f64::EPSILON).max(0.0)
    }

    /// True with probability p.
    pub fn chance(&mut self, p: f64) -> bool {
        self.unit() <= p
    }

    /// Uniform integer in [0, n).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.unit() - f64::EPSILON).max(0.0) * n as f64) as usize % n.max(1)
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let (u1, u2) = (self.unit(), self.unit());
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: Vec<u64> = (0..4)
            .map(|_| SplitMix64::derive(1, "train/0").next_u64())
            .collect();
        assert!(a.windows(2).all(|w| w[0] == w[1]));
        assert_ne!(
            SplitMix64::derive(1, "train/0").next_u64(),
            SplitMix64::derive(1, "train/1").next_u64()
        );
        let mut r = SplitMix64::new(3);
        for _ in 0..1000 {
            let u = r.range(2.0, 3.0);
            assert!((2.0..3.0).contains(&u));
            assert!(r.below(7) < 7);
        }
    }
}
