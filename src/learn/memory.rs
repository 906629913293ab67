//! The memory bank of past places (REFERENCE §4): a fixed number of (anchor, positive) pairs,
//! balanced over the environments learnt so far, refreshed after each step from the
//! environment just finished. When full, pairs are evicted from the most represented
//! environment. The bank is saved beside every checkpoint, so a resumed run reviews the same
//! places.

use crate::data::tuples::Tuples;
use crate::error::{Error, IoContext, Result};
use crate::fsutil::write_atomic;
use rand::seq::SliceRandom;
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One remembered pair: scan indices into the training set of environment `environment`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct MemoryPair {
    /// Index of the environment in the protocol.
    pub environment: usize,
    pub anchor: usize,
    pub positive: usize,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MemoryBank {
    pub capacity: usize,
    pub pairs: Vec<MemoryPair>,
}

impl MemoryBank {
    pub fn new(capacity: usize) -> MemoryBank {
        MemoryBank {
            capacity,
            pairs: vec![],
        }
    }

    pub fn len(&self) -> usize {
        self.pairs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.pairs.is_empty()
    }

    /// Pairs held per environment index (up to the largest index present).
    pub fn composition(&self) -> Vec<usize> {
        let n = self
            .pairs
            .iter()
            .map(|p| p.environment + 1)
            .max()
            .unwrap_or(0);
        let mut counts = vec![0; n];
        for p in &self.pairs {
            counts[p.environment] += 1;
        }
        counts
    }

    /// Takes in environment `environment` (its training `tuples`): it gets an equal share of
    /// the capacity, room being made by evicting random pairs of the most represented
    /// environment. Anchors are distinct scans with at least one positive.
    pub fn refresh(&mut self, environment: usize, tuples: &Tuples, rng: &mut impl Rng) {
        self.pairs.retain(|p| p.environment != environment);
        let environments = self.composition().iter().filter(|&&c| c > 0).count() + 1;
        let mut anchors: Vec<usize> = (0..tuples.len())
            .filter(|&i| !tuples.positives[i].is_empty())
            .collect();
        anchors.shuffle(rng);
        let share = (self.capacity / environments).min(anchors.len());
        while self.pairs.len() + share > self.capacity {
            let counts = self.composition();
            let most = (0..counts.len())
                .max_by_key(|&e| (counts[e], std::cmp::Reverse(e)))
                .expect("a full bank holds pairs");
            let held: Vec<usize> = (0..self.pairs.len())
                .filter(|&i| self.pairs[i].environment == most)
                .collect();
            let evict = held[rng.gen_range(0..held.len())];
            self.pairs.remove(evict);
        }
        for &a in &anchors[..share] {
            let positives = &tuples.positives[a];
            self.pairs.push(MemoryPair {
                environment,
                anchor: a,
                positive: positives[rng.gen_range(0..positives.len())] as usize,
            });
        }
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        write_atomic(path, serde_json::to_string_pretty(self).unwrap().as_bytes())
    }

    pub fn load(path: &Path) -> Result<MemoryBank> {
        let text = std::fs::read_to_string(path).at(path)?;
        serde_json::from_str(&text).map_err(|e| Error::format(path, e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn line(n: usize) -> Tuples {
        let positions: Vec<[f64; 2]> = (0..n).map(|i| [i as f64 * 4.0, 0.0]).collect();
        Tuples::build(&positions, 10.0, 50.0)
    }

    #[test]
    fn stays_balanced_over_four_environments() {
        let mut bank = MemoryBank::new(256);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for env in 0..4 {
            bank.refresh(env, &line(400), &mut rng);
            let counts = bank.composition();
            assert_eq!(bank.len(), 256, "after {} environments", env + 1);
            assert_eq!(counts.len(), env + 1);
            let (lo, hi) = (counts.iter().min().unwrap(), counts.iter().max().unwrap());
            assert!(hi - lo <= 1, "unbalanced after {}: {counts:?}", env + 1);
        }
        for p in &bank.pairs {
            assert!(line(400).positives[p.anchor].contains(&(p.positive as u32)));
        }
    }

    #[test]
    fn a_small_environment_gives_what_it_has() {
        let mut bank = MemoryBank::new(256);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        bank.refresh(0, &line(400), &mut rng);
        bank.refresh(1, &line(40), &mut rng);
        assert_eq!(bank.composition(), vec![216, 40]);
    }
}
