//! Seeded random streams: every draw in the toolkit comes from `stream(seed, purpose, item)`,
//! so results do not depend on thread count or on the order items are processed in.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// What a random stream is for; keeps streams of different stages independent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Purpose {
    RoutePlan = 1,
    RoutePair = 2,
    Classes = 3,
    Split = 4,
    Augment = 5,
    Flight = 6,
    FlightImage = 7,
    /// Expert rollouts that training flies for off-route views.
    Rollout = 8,
    /// The seed a flight hands its policy (different for every repeat of a flight).
    PolicySeed = 9,
    /// Resampling test routes for the intervals of the rates.
    Bootstrap = 10,
    /// The frames `validate --sample N` compares with the map.
    ValidateSample = 11,
}

/// A standard normal draw (Box-Muller, one uniform pair per draw).
pub fn standard_normal(rng: &mut impl rand::Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// The random stream of one item (a route, a frame, a flight) for one purpose.
pub fn stream(seed: u64, purpose: Purpose, item: u64) -> ChaCha8Rng {
    // Mix the purpose into the key (splitmix64 finaliser) and use the item as the stream id.
    let mut z = seed ^ (purpose as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    let mut rng = ChaCha8Rng::seed_from_u64(z);
    rng.set_stream(item);
    rng
}

/// A uniform range `[min, max)` to draw from (a single value when `min == max`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Range {
    pub min: f64,
    pub max: f64,
}

impl Range {
    pub const fn new(min: f64, max: f64) -> Range {
        Range { min, max }
    }

    pub fn sample(&self, rng: &mut impl Rng) -> f64 {
        if self.max > self.min {
            rng.random_range(self.min..self.max)
        } else {
            self.min
        }
    }

    /// Whether both ends are finite, ordered, and within `[lo, hi]`.
    pub fn within(&self, lo: f64, hi: f64) -> bool {
        self.min.is_finite() && self.max.is_finite() && self.min <= self.max && self.min >= lo && self.max <= hi
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: u64 = stream(7, Purpose::RoutePlan, 3).random();
        let b: u64 = stream(7, Purpose::RoutePlan, 3).random();
        let c: u64 = stream(7, Purpose::RoutePlan, 4).random();
        let d: u64 = stream(7, Purpose::Classes, 3).random();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, d);
    }
}
