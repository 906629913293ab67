//! The environments a continual learner meets, in order, as a library user drives it: each
//! step's training set (the environment's pairs beside the memory's) and, once the step has
//! trained, the memory refreshed from the model just trained. The experiment runner adds
//! checkpoints, recall rows and resumption around these calls; a loop of one's own needs only
//! them and [`super::learner::ContinualLearner::train_step`].

use super::config::MemoryConfig;
use super::dataset::TrainingSet;
use super::embedder::ModelEmbedder;
use super::memory::MemoryBank;
use crate::data::environment::Environment;
use crate::data::tuples::Tuples;
use crate::model::encoder::Encoder;
use crate::rng::stream;
use burn::tensor::Device;
use std::time::Instant;

pub struct Stream<'a> {
    pub envs: &'a [Environment],
    /// Each environment's training tuples.
    pub tuples: Vec<Tuples>,
}

impl<'a> Stream<'a> {
    pub fn new(envs: &'a [Environment]) -> Stream<'a> {
        let tuples = envs
            .iter()
            .map(|e| {
                let positions = e.training.positions();
                Tuples::build(&positions, e.spec.positive_m, e.spec.non_negative_m())
            })
            .collect();
        Stream { envs, tuples }
    }

    /// Step `k`'s training set: environment `k`'s pairs, then the memory's.
    pub fn training_set(&self, k: usize, memory: &MemoryBank) -> TrainingSet {
        TrainingSet::continual(self.envs, &self.tuples, k, memory)
    }

    /// Every environment's training pairs at once (joint training's one step).
    pub fn joint(&self) -> TrainingSet {
        TrainingSet::joint(self.envs, &self.tuples)
    }

    /// Takes environment `k` into `memory` by `policy`, describing clouds with `model` (in
    /// evaluation mode, on the plain `device`) where the policy looks at descriptors; the
    /// seconds it took. Seeded by `seed` and `k`, so a rerun takes the same pairs.
    #[allow(clippy::too_many_arguments)]
    pub fn refresh_memory(
        &self,
        k: usize,
        model: &Encoder,
        points: usize,
        batch: usize,
        device: &Device,
        policy: &MemoryConfig,
        seed: u64,
        memory: &mut MemoryBank,
    ) -> f64 {
        let start = Instant::now();
        let mut embedder = ModelEmbedder {
            model,
            envs: self.envs,
            points,
            batch,
            device,
            rng: stream(seed, &[k as u64, 6]),
        };
        memory.refresh(
            k,
            &self.tuples[k],
            policy,
            &mut embedder,
            &mut stream(seed, &[k as u64, 5]),
        );
        start.elapsed().as_secs_f64()
    }
}
