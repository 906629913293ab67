//! `forget = "random"`: the environment giving way loses a random pair.

use super::Forgetting;
use rand::{Rng, RngCore};

pub struct RandomEviction;

impl Forgetting for RandomEviction {
    fn evict(&self, held: &[usize], _scores: &[f64], rng: &mut dyn RngCore) -> usize {
        held[rng.gen_range(0..held.len())]
    }
}
