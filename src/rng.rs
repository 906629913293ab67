//! Deterministic random streams, for the generator and for training alike.
//!
//! Every random decision draws from a ChaCha stream whose seed is derived from the user's seed
//! and a path of labels (environment, run, scan, step, epoch …), so results do not depend on
//! thread scheduling or on the order in which independent parts run.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// SplitMix64 finaliser: a cheap, well-mixed 64-bit hash step.
pub fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// FNV-1a of a label, so string labels can join a seed path.
pub fn label(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// A stream for `seed` and the label path `path`.
pub fn stream(seed: u64, path: &[u64]) -> ChaCha8Rng {
    let s = path.iter().fold(mix(seed), |h, &p| mix(h ^ p));
    ChaCha8Rng::seed_from_u64(s)
}
