//! LifelongPR's greedy policies (`selection = "greedy"`, `forget = "greedy"`): the new
//! environment's pairs picked by their scores under the model just trained, and an old
//! environment's least informative pairs given up first ([`super::greedy_scores`]).

use super::greedy_scores::{keep_scores, select, Views};
use super::{Embed, Forgetting, Intake, MemoryBank, MemoryPair, Selection};
use rand::RngCore;

pub struct Greedy;

impl Selection for Greedy {
    fn embeds(&self) -> bool {
        true
    }

    /// Scores rank the anchors; their order is theirs.
    fn order(&self, _anchors: &mut [usize], _rng: &mut dyn RngCore) {}

    fn choose(
        &self,
        bank: &MemoryBank,
        intake: &Intake,
        embed: &mut dyn Embed,
        rng: &mut dyn RngCore,
    ) -> Vec<MemoryPair> {
        let all: Vec<usize> = (0..intake.tuples.len()).collect();
        let plain = embed.embed(intake.environment, &all, false);
        let augmented = embed.embed(intake.environment, &all, true);
        let positions = embed.positions(intake.environment);
        let memory = bank.anchor_descriptors(embed, false);
        let views = Views {
            plain: &plain,
            augmented: &augmented,
            positions: &positions,
        };
        select(
            &views,
            intake.tuples,
            intake.anchors,
            intake.share,
            &memory,
            intake.config.memory_similarity,
            rng,
        )
        .into_iter()
        .map(|c| MemoryPair {
            environment: intake.environment,
            anchor: c.anchor,
            positive: c.positive,
            score: Some(c.score),
        })
        .collect()
    }
}

impl Forgetting for Greedy {
    fn embeds(&self) -> bool {
        true
    }

    /// Every held pair's keep score under the new model, per environment.
    fn scores(&self, bank: &MemoryBank, embed: &mut dyn Embed) -> Vec<f64> {
        let plain = bank.anchor_descriptors(embed, false);
        let augmented = bank.anchor_descriptors(embed, true);
        let mut keep = vec![0.0; bank.pairs.len()];
        for e in 0..bank.composition().len() {
            let idx = bank.held_by(e);
            let stored: Vec<f64> = idx
                .iter()
                .map(|&i| bank.pairs[i].score.unwrap_or(1.0 / idx.len() as f64))
                .collect();
            let pick = |d: &[Vec<f32>]| idx.iter().map(|&i| d[i].clone()).collect::<Vec<_>>();
            let scores = keep_scores(&pick(&plain), &pick(&augmented), &stored);
            for (&i, s) in idx.iter().zip(scores) {
                keep[i] = s;
            }
        }
        keep
    }

    /// The lowest keep score goes first.
    fn evict(&self, held: &[usize], scores: &[f64], _rng: &mut dyn RngCore) -> usize {
        *held
            .iter()
            .min_by(|&&a, &&b| scores[a].total_cmp(&scores[b]).then(a.cmp(&b)))
            .expect("the environment holds pairs")
    }
}
