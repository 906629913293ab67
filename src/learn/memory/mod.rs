//! The memory bank of past places (REFERENCE §4): a fixed number of (anchor, positive) pairs
//! over the environments learnt so far, refreshed after each step from the environment just
//! finished. Two policies shape it, each composable with every method (`[training.memory]`):
//! a [`Selection`] (how large each environment's share is, and which of the new environment's
//! pairs enter) and a [`Forgetting`] (which pairs an old environment gives up when its share
//! shrinks). A policy is one file and one line of [`SELECTIONS`] or [`FORGETTINGS`]. The
//! default, balanced shares of random anchors with random eviction from the most represented
//! environment, is InCloud's and CCL's memory. The bank is saved beside every checkpoint, so a
//! resumed run reviews the same places.

pub mod balanced;
pub mod greedy;
pub mod greedy_scores;
pub mod herding;
pub mod proportional;
pub mod random_eviction;

use crate::data::tuples::Tuples;
use crate::error::{Error, IoContext, Result};
use crate::eval::knn::Descriptors;
use crate::fsutil::write_atomic;
use rand::{Rng, RngCore};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Every selection policy, by the name `[training.memory] selection` gives it.
pub const SELECTIONS: &[(&str, &dyn Selection)] = &[
    ("balanced", &balanced::Balanced),
    ("random", &proportional::Proportional),
    ("greedy", &greedy::Greedy),
    ("herding", &herding::Herding),
];

/// Every forgetting policy, by the name `[training.memory] forget` gives it.
pub const FORGETTINGS: &[(&str, &dyn Forgetting)] = &[
    ("random", &random_eviction::RandomEviction),
    ("greedy", &greedy::Greedy),
];

/// Which pairs of the environment just learnt enter the bank, and how large each
/// environment's share of it is. Its defaults are the balanced memory.
pub trait Selection: Sync {
    /// Whether it describes clouds with the model just trained (it then costs model time).
    fn embeds(&self) -> bool {
        false
    }

    /// Puts the usable anchors in the order [`Selection::choose`] reads them: shuffled.
    fn order(&self, anchors: &mut [usize], rng: &mut dyn RngCore) {
        rand::seq::SliceRandom::shuffle(anchors, rng);
    }

    /// Each environment's share once `environment` joins with `anchors` usable anchors:
    /// equal shares, of which only the new one is fixed (old environments give way from the
    /// most represented).
    fn shares(&self, bank: &mut MemoryBank, environment: usize, anchors: usize) -> Vec<usize> {
        let counts = bank.composition();
        let environments = counts.iter().filter(|&&c| c > 0).count() + 1;
        let mut t = vec![0; counts.len().max(environment + 1)];
        t[environment] = (bank.capacity / environments).min(anchors);
        t
    }

    /// The new environment's `intake.share` pairs: the first `share` of the (shuffled)
    /// anchors, each with a random positive.
    fn choose(
        &self,
        _bank: &MemoryBank,
        intake: &Intake,
        _embed: &mut dyn Embed,
        rng: &mut dyn RngCore,
    ) -> Vec<MemoryPair> {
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
}

/// Which pairs an old environment gives up when its share shrinks.
pub trait Forgetting: Sync {
    fn embeds(&self) -> bool {
        false
    }

    /// A score per held pair, looked at before any pair goes (none: the policy keeps none, and
    /// the pairs keep the scores they have).
    fn scores(&self, _bank: &MemoryBank, _embed: &mut dyn Embed) -> Vec<f64> {
        vec![]
    }

    /// Which of `held` (bank positions of the pairs of the environment giving way) goes.
    fn evict(&self, held: &[usize], scores: &[f64], rng: &mut dyn RngCore) -> usize;
}

/// What a selection chooses from.
pub struct Intake<'a> {
    pub environment: usize,
    pub tuples: &'a Tuples,
    /// The scans with a positive, in the order [`Selection::order`] left them.
    pub anchors: &'a [usize],
    pub share: usize,
    pub config: &'a MemoryConfig,
}

fn default_memory_pairs() -> usize {
    256
}
fn default_selection() -> String {
    "balanced".into()
}
fn default_forget() -> String {
    "random".into()
}
fn is_default_selection(s: &str) -> bool {
    s == "balanced"
}
fn is_default_forget(s: &str) -> bool {
    s == "random"
}
fn is_reward(m: &MemorySimilarity) -> bool {
    *m == MemorySimilarity::Reward
}

/// `[training.memory]`: the memory bank of past places (REFERENCE §4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MemoryConfig {
    /// Capacity in pairs (anchor + positive).
    #[serde(default = "default_memory_pairs")]
    pub pairs: usize,
    /// Memory pairs beside every current batch under `memory = "review"`
    /// (default: `pairs_per_batch`).
    #[serde(default)]
    pub pairs_per_batch: Option<usize>,
    /// A name of [`SELECTIONS`].
    #[serde(
        default = "default_selection",
        skip_serializing_if = "is_default_selection"
    )]
    pub selection: String,
    /// A name of [`FORGETTINGS`].
    #[serde(default = "default_forget", skip_serializing_if = "is_default_forget")]
    pub forget: String,
    /// The sign of the greedy score's similarity-to-memory term.
    #[serde(default, skip_serializing_if = "is_reward")]
    pub memory_similarity: MemorySimilarity,
}

impl Default for MemoryConfig {
    fn default() -> Self {
        MemoryConfig {
            pairs: default_memory_pairs(),
            pairs_per_batch: None,
            selection: default_selection(),
            forget: default_forget(),
            memory_similarity: MemorySimilarity::default(),
        }
    }
}

/// How the greedy score treats a candidate's closeness to what the memory already holds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MemorySimilarity {
    /// Added, as in LifelongPR's release (it favours places like those already held).
    #[default]
    Reward,
    /// Subtracted, as the paper's text describes (it favours places unlike them).
    Penalise,
}

fn find<T: ?Sized>(table: &[(&str, &'static T)], name: &str) -> Option<&'static T> {
    table.iter().find(|(n, _)| *n == name).map(|(_, p)| *p)
}

fn names<T: ?Sized>(table: &[(&str, &T)]) -> String {
    table.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")
}

impl MemoryConfig {
    pub fn selection(&self) -> &'static dyn Selection {
        find(SELECTIONS, &self.selection).expect("validated: a known selection")
    }

    pub fn forgetting(&self) -> &'static dyn Forgetting {
        find(FORGETTINGS, &self.forget).expect("validated: a known forgetting policy")
    }

    /// Whether the policies describe clouds (and so need an embedder and model time).
    pub fn embeds(&self) -> bool {
        self.selection().embeds() || self.forgetting().embeds()
    }

    /// Refuses a policy name no file registers, listing those that exist.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if find(SELECTIONS, &self.selection).is_none() {
            return Err(format!(
                "training.memory.selection = \"{}\" is not a selection policy ({})",
                self.selection,
                names(SELECTIONS)
            ));
        }
        if find(FORGETTINGS, &self.forget).is_none() {
            return Err(format!(
                "training.memory.forget = \"{}\" is not a forgetting policy ({})",
                self.forget,
                names(FORGETTINGS)
            ));
        }
        Ok(())
    }
}

/// One remembered pair: scan indices into the training set of environment `environment`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MemoryPair {
    /// Index of the environment in the protocol.
    pub environment: usize,
    pub anchor: usize,
    pub positive: usize,
    /// The greedy policies' score (normalised over the environment's pairs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score: Option<f64>,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MemoryBank {
    pub capacity: usize,
    pub pairs: Vec<MemoryPair>,
    /// Training anchors seen per environment (kept under `selection = "random"`, whose shares
    /// follow them).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub seen: Vec<usize>,
}

/// Describes training scans with the model just trained, for the greedy policies.
pub trait Embed {
    /// Descriptors of `scans` of environment `environment`'s training set, in that order;
    /// with `augmented`, of augmented copies of them.
    fn embed(&mut self, environment: usize, scans: &[usize], augmented: bool) -> Descriptors;
    /// Positions of every training scan of the environment.
    fn positions(&self, environment: usize) -> Vec<[f64; 2]>;
}

/// For policies that look at no descriptor.
pub struct NoEmbedding;

impl Embed for NoEmbedding {
    fn embed(&mut self, _: usize, _: &[usize], _: bool) -> Descriptors {
        unreachable!("only the greedy policies embed, and they are given an embedder")
    }
    fn positions(&self, _: usize) -> Vec<[f64; 2]> {
        unreachable!("only the greedy policies embed, and they are given an embedder")
    }
}

impl MemoryBank {
    pub fn new(capacity: usize) -> MemoryBank {
        MemoryBank {
            capacity,
            pairs: vec![],
            seen: vec![],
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

    /// Takes in environment `environment` (its training `tuples`) under `policy`. Anchors are
    /// distinct scans with at least one positive.
    pub fn refresh(
        &mut self,
        environment: usize,
        tuples: &Tuples,
        policy: &MemoryConfig,
        embed: &mut dyn Embed,
        rng: &mut dyn RngCore,
    ) {
        let (selection, forgetting) = (policy.selection(), policy.forgetting());
        self.pairs.retain(|p| p.environment != environment);
        let mut anchors: Vec<usize> = (0..tuples.len())
            .filter(|&i| !tuples.positives[i].is_empty())
            .collect();
        selection.order(&mut anchors, rng);
        let targets = selection.shares(self, environment, anchors.len());
        let share = targets[environment];
        let mut keep = forgetting.scores(self, embed);
        while self.pairs.len() + share > self.capacity {
            let counts = self.composition();
            let from = (0..counts.len())
                .max_by_key(|&e| (counts[e] as i64 - targets[e] as i64, std::cmp::Reverse(e)))
                .expect("a full bank holds pairs");
            let evict = forgetting.evict(&self.held_by(from), &keep, rng);
            self.pairs.remove(evict);
            if !keep.is_empty() {
                keep.remove(evict);
            }
        }
        if keep.is_empty() {
            keep = self.pairs.iter().map(|p| p.score.unwrap_or(0.0)).collect();
        }
        self.renormalise(&keep);
        let intake = Intake {
            environment,
            tuples,
            anchors: &anchors,
            share,
            config: policy,
        };
        let chosen = selection.choose(self, &intake, embed, rng);
        self.pairs.extend(chosen);
    }

    /// Bank positions of the pairs environment `e` holds.
    pub fn held_by(&self, e: usize) -> Vec<usize> {
        (0..self.pairs.len())
            .filter(|&i| self.pairs[i].environment == e)
            .collect()
    }

    /// Descriptors of every held pair's anchor (plain or augmented), in bank order.
    pub fn anchor_descriptors(&self, embed: &mut dyn Embed, augmented: bool) -> Vec<Vec<f32>> {
        let mut out = vec![vec![]; self.pairs.len()];
        for e in 0..self.composition().len() {
            let idx = self.held_by(e);
            if idx.is_empty() {
                continue;
            }
            let scans: Vec<usize> = idx.iter().map(|&i| self.pairs[i].anchor).collect();
            let d = embed.embed(e, &scans, augmented);
            for (r, &i) in idx.iter().enumerate() {
                out[i] = d.row(r).to_vec();
            }
        }
        out
    }

    /// Stores the kept pairs' scores, normalised to sum 1 within each environment (pairs of an
    /// environment without scores stay without).
    fn renormalise(&mut self, keep: &[f64]) {
        for e in 0..self.composition().len() {
            let total: f64 = self.held_by(e).into_iter().map(|i| keep[i]).sum();
            for (p, &k) in self.pairs.iter_mut().zip(keep) {
                if p.environment == e && total > 0.0 {
                    p.score = Some(k / total);
                }
            }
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

    fn balanced() -> MemoryConfig {
        MemoryConfig::default()
    }

    fn line(n: usize) -> Tuples {
        let positions: Vec<[f64; 2]> = (0..n).map(|i| [i as f64 * 4.0, 0.0]).collect();
        Tuples::build(&positions, 10.0, 50.0)
    }

    #[test]
    fn stays_balanced_over_four_environments() {
        let mut bank = MemoryBank::new(256);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for env in 0..4 {
            bank.refresh(env, &line(400), &balanced(), &mut NoEmbedding, &mut rng);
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
        bank.refresh(0, &line(400), &balanced(), &mut NoEmbedding, &mut rng);
        bank.refresh(1, &line(40), &balanced(), &mut NoEmbedding, &mut rng);
        assert_eq!(bank.composition(), vec![216, 40]);
    }

    /// Toy descriptors: scan i of a line sits at place i / 4 (four look-alike scans per place)
    /// on a circle, so neighbours are similar and the same place is near-identical; augmented
    /// copies are rotated by a scan-dependent angle (odd scans are "uncertain").
    struct Toy;

    impl Embed for Toy {
        fn embed(&mut self, environment: usize, scans: &[usize], augmented: bool) -> Descriptors {
            let mut data = vec![];
            for &s in scans {
                let mut a = (s / 4) as f32 * 0.05 + environment as f32;
                if augmented {
                    a += if s % 2 == 1 { 0.5 } else { 0.01 };
                }
                data.extend([a.cos(), a.sin(), 0.1 * (s % 4) as f32]);
            }
            Descriptors::new(3, data)
        }
        fn positions(&self, _: usize) -> Vec<[f64; 2]> {
            (0..400).map(|i| [i as f64 * 4.0, 0.0]).collect()
        }
    }

    fn policy(selection: &str, forget: &str) -> MemoryConfig {
        MemoryConfig {
            selection: selection.into(),
            forget: forget.into(),
            ..MemoryConfig::default()
        }
    }

    #[test]
    fn random_selection_shares_follow_the_anchors_seen() {
        let mut bank = MemoryBank::new(256);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let p = policy("random", "random");
        bank.refresh(0, &line(400), &p, &mut NoEmbedding, &mut rng);
        assert_eq!(bank.composition(), vec![256]);
        bank.refresh(1, &line(40), &p, &mut NoEmbedding, &mut rng);
        // 400 : 40 anchors of 440 → 232.7 : 23.3 pairs.
        assert_eq!(bank.composition(), vec![233, 23]);
        bank.refresh(2, &line(400), &p, &mut NoEmbedding, &mut rng);
        assert_eq!(bank.composition(), vec![122, 12, 122]);
        let saved: MemoryBank =
            serde_json::from_str(&serde_json::to_string(&bank).unwrap()).unwrap();
        assert_eq!(saved, bank);
    }

    #[test]
    fn every_policy_pair_fills_the_bank_with_valid_pairs_deterministically() {
        let dir = tempfile::tempdir().unwrap();
        for (selection, _) in SELECTIONS {
            for (forget, _) in FORGETTINGS {
                let p = policy(selection, forget);
                let run = || {
                    let mut bank = MemoryBank::new(64);
                    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
                    for env in 0..3 {
                        bank.refresh(env, &line(400), &p, &mut Toy, &mut rng);
                        assert_eq!(bank.len(), 64, "{p:?}, after {env}");
                    }
                    bank
                };
                let bank = run();
                assert_eq!(bank, run(), "{p:?} is not deterministic");
                let file = dir.path().join("memory.json");
                bank.save(&file).unwrap();
                assert_eq!(
                    MemoryBank::load(&file).unwrap(),
                    bank,
                    "{p:?}: scores changed on disk"
                );
                let tuples = line(400);
                for pair in &bank.pairs {
                    assert!(tuples.positives[pair.anchor].contains(&(pair.positive as u32)));
                }
                let counts = bank.composition();
                assert!(counts.iter().max().unwrap() - counts.iter().min().unwrap() <= 1);
                let anchors: std::collections::HashSet<_> = bank
                    .pairs
                    .iter()
                    .map(|p| (p.environment, p.anchor))
                    .collect();
                assert_eq!(anchors.len(), bank.len(), "{p:?}: an anchor twice");
                if p.embeds() {
                    for env in 0..3 {
                        let scores: Vec<f64> = bank
                            .pairs
                            .iter()
                            .filter(|q| q.environment == env)
                            .filter_map(|q| q.score)
                            .collect();
                        if !scores.is_empty() {
                            assert!((scores.iter().sum::<f64>() - 1.0).abs() < 1e-9, "{p:?}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn greedy_selection_spreads_over_the_clusters_and_prefers_uncertain_scans() {
        let mut bank = MemoryBank::new(40);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let p = policy("greedy", "random");
        bank.refresh(0, &line(400), &p, &mut Toy, &mut rng);
        // 8 clusters along a 1.6 km line: the pick covers the whole line, not one stretch.
        let mut xs: Vec<usize> = bank.pairs.iter().map(|p| p.anchor).collect();
        xs.sort();
        assert!(xs[0] < 60 && xs[xs.len() - 1] > 340, "{xs:?}");
        // Their augmented copies differ more: odd scans are the more uncertain.
        let odd = bank.pairs.iter().filter(|p| p.anchor % 2 == 1).count();
        assert!(odd * 4 > bank.len() * 3, "{odd} of {}", bank.len());
    }

    #[test]
    fn greedy_forgetting_gives_up_look_alikes_first() {
        // Scans 0–31 are 32 distinct places; scans 32–63 are 8 more places seen 4 times each.
        // Shrinking environment 0 to half keeps the distinct ones.
        fn place(s: usize) -> usize {
            if s < 32 {
                s
            } else {
                32 + (s - 32) / 4
            }
        }
        struct Places;
        impl Embed for Places {
            fn embed(&mut self, _: usize, scans: &[usize], _: bool) -> Descriptors {
                let mut data = vec![];
                for &s in scans {
                    let mut d = [0.0f32; 40];
                    d[place(s)] = 1.0;
                    d[(place(s) + 1) % 40] = 1e-3 * (s % 4) as f32;
                    data.extend(d);
                }
                Descriptors::new(40, data)
            }
            fn positions(&self, _: usize) -> Vec<[f64; 2]> {
                vec![[0.0, 0.0]; 400]
            }
        }
        let mut bank = MemoryBank::new(64);
        bank.pairs = (0..64)
            .map(|a| MemoryPair {
                environment: 0,
                anchor: a,
                positive: 0,
                score: None,
            })
            .collect();
        let keep = greedy::Greedy.scores(&bank, &mut Places);
        assert!((keep.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let p = policy("balanced", "greedy");
        bank.refresh(1, &line(400), &p, &mut Places, &mut rng);
        assert_eq!(bank.composition(), vec![32, 32]);
        let mut kept: Vec<usize> = bank
            .pairs
            .iter()
            .filter(|p| p.environment == 0)
            .map(|p| p.anchor)
            .collect();
        kept.sort();
        assert_eq!(kept, (0..32).collect::<Vec<_>>());
    }
}
