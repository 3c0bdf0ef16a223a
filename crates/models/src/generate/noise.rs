//! Seeded random numbers drawn on the CPU: initial latents per pair and random weights.
//!
//! Each pair's noise comes from its own generator seeded by that pair's seed, so a pair's images
//! do not depend on which other pairs share its batch or on the device. The stream is gpcr's own
//! (SplitMix64 + Box-Muller), not PyTorch's: the same seed gives different noise than diffusers,
//! which is why parity tests pass explicit initial latents.

/// SplitMix64: tiny, fast, passes BigCrush, and every seed (0 included) gives a good stream.
#[derive(Debug, Clone)]
pub struct SplitMix {
    state: u64,
}

impl SplitMix {
    pub fn new(seed: u64) -> Self {
        SplitMix { state: seed }
    }

    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1) with 53 bits.
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in (-1, 1), f32 (for weights).
    #[inline]
    pub fn uniform_pm1(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 * (1.0 / (1u64 << 24) as f32)) * 2.0 - 1.0
    }

    /// `n` standard normal samples (Box-Muller, both outputs used).
    pub fn normals(&mut self, n: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(n + 1);
        while out.len() < n {
            // 1 - u lies in (0, 1]: the log never sees zero.
            let r = (-2.0 * (1.0 - self.uniform()).ln()).sqrt();
            let theta = std::f64::consts::TAU * self.uniform();
            out.push((r * theta.cos()) as f32);
            out.push((r * theta.sin()) as f32);
        }
        out.truncate(n);
        out
    }
}

/// The initial latent noise of one pair: `len` standard normals from the pair's seed.
pub fn pair_noise(seed: u64, len: usize) -> Vec<f32> {
    SplitMix::new(seed).normals(len)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normals_are_standard_and_seeded() {
        let a = pair_noise(7, 100_000);
        assert_eq!(a, pair_noise(7, 100_000));
        assert_ne!(a[..10], pair_noise(8, 10)[..]);
        let mean = a.iter().map(|&x| x as f64).sum::<f64>() / a.len() as f64;
        let var = a.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / a.len() as f64;
        assert!(mean.abs() < 0.01 && (var - 1.0).abs() < 0.02, "mean {mean} var {var}");
        // A prefix does not depend on the length asked for.
        assert_eq!(pair_noise(7, 11)[..], a[..11]);
    }
}
