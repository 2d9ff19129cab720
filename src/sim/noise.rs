//! Deterministic noise: one seeded ChaCha stream per noise source, and the
//! correlated (Ornstein-Uhlenbeck) noise the wheel and slip models use.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Every independent source of randomness in the simulator. Each gets its own
/// stream of the seed, so adding draws to one source never changes another's
/// sequence (a render-mode run and a fast-mode run drive the robot identically).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoiseSource {
    /// Speed noise of wheel `i` (FL, FR, BL, BR).
    Wheel(u8),
    /// Random slip of the body.
    Slip,
    /// Rendered frame pixel noise.
    Pixels,
    /// Background texture of the rendered world.
    Texture,
    /// Corner noise of synthesised detections.
    Corners,
    /// Dropped frames.
    FrameDrops,
    /// Dropped serial bytes.
    SerialDrops,
    /// Bursts of lost frames.
    FrameBursts,
    /// Frame stamp jitter and per-frame delay.
    FrameTiming,
    /// Missed, false and wrongly decoded detections.
    Detections,
    /// The hand placement of the robot at the start.
    Placement,
    /// The tags' survey errors.
    TagSurvey,
    /// `--randomize`: the drawn robot, camera and room.
    Randomize,
}

impl NoiseSource {
    fn stream(self) -> u64 {
        match self {
            NoiseSource::Wheel(i) => u64::from(i),
            NoiseSource::Slip => 10,
            NoiseSource::Pixels => 11,
            NoiseSource::Texture => 12,
            NoiseSource::Corners => 13,
            NoiseSource::FrameDrops => 14,
            NoiseSource::SerialDrops => 15,
            NoiseSource::FrameBursts => 16,
            NoiseSource::FrameTiming => 17,
            NoiseSource::Detections => 18,
            NoiseSource::Placement => 19,
            NoiseSource::TagSurvey => 20,
            NoiseSource::Randomize => 21,
        }
    }
}

/// The ChaCha stream number of `source` (for RNGs seeded otherwise, e.g. per frame).
pub fn stream(source: NoiseSource) -> u64 {
    source.stream()
}

/// The RNG of `source` for `seed`.
pub fn rng(seed: u64, source: NoiseSource) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(source.stream());
    r
}

/// A standard normal draw.
pub fn normal(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

/// Unit-variance Ornstein-Uhlenbeck noise with correlation time `tau`, sampled
/// exactly for any step, so its statistics do not depend on the physics rate.
#[derive(Debug, Clone)]
pub struct OuNoise {
    /// Current value (unit variance in steady state).
    value: f64,
    /// Correlation time, s.
    tau: f64,
    /// Its own random stream.
    rng: ChaCha8Rng,
}

impl OuNoise {
    /// Noise started from its stationary distribution.
    pub fn new(tau: f64, mut rng: ChaCha8Rng) -> Self {
        let value = normal(&mut rng);
        Self { value, tau, rng }
    }

    /// Advance by `dt` and return the new value.
    pub fn step(&mut self, dt: f64) -> f64 {
        let a = (-dt / self.tau).exp();
        self.value = a * self.value + (1.0 - a * a).sqrt() * normal(&mut self.rng);
        self.value
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_are_independent_and_repeatable() {
        let a: u64 = rng(3, NoiseSource::Slip).gen();
        let b: u64 = rng(3, NoiseSource::Slip).gen();
        let c: u64 = rng(3, NoiseSource::Pixels).gen();
        let d: u64 = rng(4, NoiseSource::Slip).gen();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, d);
    }

    #[test]
    fn ou_noise_has_unit_variance_at_any_rate() {
        for dt in [0.001, 0.01] {
            let mut n = OuNoise::new(0.05, rng(1, NoiseSource::Slip));
            let k = 200_000;
            let (mut s, mut s2) = (0.0, 0.0);
            for _ in 0..k {
                let v = n.step(dt);
                s += v;
                s2 += v * v;
            }
            let mean = s / k as f64;
            let var = s2 / k as f64 - mean * mean;
            assert!(mean.abs() < 0.1, "dt {dt}: mean {mean}");
            assert!((var - 1.0).abs() < 0.15, "dt {dt}: var {var}");
        }
    }
}
