//! The memory policies' view of a model: training clouds described by the model just trained
//! (LifelongPR's greedy selection and forgetting score places by their descriptors).

use super::augment::augment_cloud;
use super::memory::Embed;
use crate::data::environment::Environment;
use crate::data::preprocess::Cloud;
use crate::eval::knn::Descriptors;
use crate::eval::learned::describe;
use crate::model::Descriptor;
use burn::tensor::Device;

/// The memory policies' view of training clouds: a trained backbone in evaluation mode, with
/// LifelongPR's augmentation (the training one) for the augmented copies, seeded.
pub struct ModelEmbedder<'a> {
    pub model: &'a dyn Descriptor,
    pub envs: &'a [Environment],
    pub points: usize,
    pub batch: usize,
    pub device: &'a Device,
    pub rng: rand_chacha::ChaCha8Rng,
}

impl Embed for ModelEmbedder<'_> {
    fn embed(&mut self, environment: usize, scans: &[usize], augmented: bool) -> Descriptors {
        let training = &self.envs[environment].training;
        let clouds: Vec<Cloud> = scans
            .iter()
            .map(|&s| {
                let mut c = training.clouds[s].clone();
                if augmented {
                    augment_cloud(&mut c, &mut self.rng);
                }
                c
            })
            .collect();
        describe(self.model, &clouds, self.points, self.batch, self.device)
    }

    fn positions(&self, environment: usize) -> Vec<[f64; 2]> {
        self.envs[environment].training.positions()
    }
}
