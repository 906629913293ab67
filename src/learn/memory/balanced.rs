//! InCloud's and CCL's memory, and LifelongPR's "random" selection: every environment learnt
//! gets an equal share of the bank, filled with random anchors and a random positive each.

use super::{Embed, Intake, MemoryBank, MemoryPair, Selection};
use rand::{Rng, RngCore};

pub struct Balanced;

impl Selection for Balanced {
    fn choose(
        &self,
        _bank: &MemoryBank,
        intake: &Intake,
        _embed: &mut dyn Embed,
        rng: &mut dyn RngCore,
    ) -> Vec<MemoryPair> {
        random_pairs(intake, rng)
    }
}

/// The first `share` of the (shuffled) anchors, each with a random positive.
pub fn random_pairs(intake: &Intake, rng: &mut dyn RngCore) -> Vec<MemoryPair> {
    intake.anchors[..intake.share]
        .iter()
        .map(|&a| {
            let positives = &intake.tuples.positives[a];
            MemoryPair {
                environment: intake.environment,
                anchor: a,
                positive: positives[rng.gen_range(0..positives.len())] as usize,
                score: None,
            }
        })
        .collect()
}
