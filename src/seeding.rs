//! Seeded random streams: every draw in the toolkit comes from `stream(seed, purpose, item)`,
//! so results do not depend on thread count or on the order items are processed in.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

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
