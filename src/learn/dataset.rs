//! The samples one training step sees: the new environment's training scans first, then the
//! memory's clouds (or, for joint training, every environment's scans), with one set of tuples
//! over all of them. Samples of different environments are never non-negatives of each other.

use super::memory::MemoryBank;
use crate::data::environment::{Environment, ScanSet};
use crate::data::preprocess::Cloud;
use crate::data::tuples::Tuples;
use std::sync::Arc;

pub struct TrainingSet {
    /// What the step is called in logs (the environment's name, or "joint").
    pub name: String,
    pub clouds: Arc<Vec<Cloud>>,
    pub tuples: Tuples,
    /// Samples `0..current` are the step's own scans; anchors of ordinary batches.
    pub current: usize,
    /// Memory pairs as sample indices (all ≥ `current`).
    pub memory_pairs: Vec<[usize; 2]>,
}

impl TrainingSet {
    /// Sets of one environment and the memory, side by side.
    fn from_parts(
        name: String,
        parts: Vec<(Vec<Cloud>, Tuples)>,
        current_parts: usize,
    ) -> TrainingSet {
        let current = parts[..current_parts].iter().map(|p| p.0.len()).sum();
        let tuples = Tuples::concat(&parts.iter().map(|p| p.1.clone()).collect::<Vec<_>>());
        let clouds = parts.into_iter().flat_map(|p| p.0).collect();
        TrainingSet {
            name,
            clouds: Arc::new(clouds),
            tuples,
            current,
            memory_pairs: vec![],
        }
    }

    /// One set of scans alone (no memory).
    pub fn single(name: &str, set: &ScanSet, tuples: &Tuples) -> TrainingSet {
        TrainingSet::from_parts(name.into(), vec![(set.clouds.clone(), tuples.clone())], 1)
    }

    /// Environment `step`'s training scans followed by the memory's clouds.
    pub fn continual(
        envs: &[Environment],
        tuples: &[Tuples],
        step: usize,
        memory: &MemoryBank,
    ) -> TrainingSet {
        let mut parts = vec![(envs[step].training.clouds.clone(), tuples[step].clone())];
        let mut memory_pairs = vec![];
        let mut offset = envs[step].training.len();
        for (e, env) in envs.iter().enumerate() {
            let pairs: Vec<_> = memory.pairs.iter().filter(|p| p.environment == e).collect();
            if pairs.is_empty() {
                continue;
            }
            let scans: Vec<usize> = pairs.iter().flat_map(|p| [p.anchor, p.positive]).collect();
            let positions: Vec<[f64; 2]> = scans
                .iter()
                .map(|&i| env.training.scans[i].position)
                .collect();
            let clouds = scans
                .iter()
                .map(|&i| env.training.clouds[i].clone())
                .collect();
            let part_tuples =
                Tuples::build(&positions, env.spec.positive_m, env.spec.non_negative_m());
            memory_pairs.extend((0..pairs.len()).map(|k| [offset + 2 * k, offset + 2 * k + 1]));
            offset += scans.len();
            parts.push((clouds, part_tuples));
        }
        let mut set = TrainingSet::from_parts(envs[step].spec.name.clone(), parts, 1);
        set.memory_pairs = memory_pairs;
        set
    }

    /// Every environment's training scans at once (the joint-training upper bound).
    pub fn joint(envs: &[Environment], tuples: &[Tuples]) -> TrainingSet {
        let parts: Vec<_> = envs
            .iter()
            .zip(tuples)
            .map(|(e, t)| (e.training.clouds.clone(), t.clone()))
            .collect();
        let n = parts.len();
        TrainingSet::from_parts(crate::eval::metrics::JOINT.into(), parts, n)
    }

    pub fn len(&self) -> usize {
        self.clouds.len()
    }

    pub fn is_empty(&self) -> bool {
        self.clouds.is_empty()
    }

    /// Memory clouds in the set.
    pub fn memory_len(&self) -> usize {
        self.len() - self.current
    }
}
