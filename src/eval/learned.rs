//! Descriptors of a learned backbone, for evaluation.

use super::benchmark::Evaluation;
use super::knn::{Descriptors, Euclidean};
use super::recall::evaluate;
use crate::data::environment::{Environment, HeldOut};
use crate::data::preprocess::Cloud;
use crate::learn::input::{eval_subsample, to_tensor};
use crate::model::{Descriptor, DESCRIPTOR_DIM};
use burn::tensor::Device;

/// Runs `model` (in evaluation mode, on a plain device) over `clouds` in batches, each cloud
/// reduced to `points` by its fixed evaluation subsample.
pub fn describe(
    model: &dyn Descriptor,
    clouds: &[Cloud],
    points: usize,
    batch: usize,
    device: &Device,
) -> Descriptors {
    let mut data = Vec::with_capacity(clouds.len() * DESCRIPTOR_DIM);
    for (start, chunk) in (0..clouds.len())
        .step_by(batch.max(1))
        .map(|s| (s, &clouds[s..(s + batch).min(clouds.len())]))
    {
        let prepared: Vec<Cloud> = chunk
            .iter()
            .enumerate()
            .map(|(k, c)| eval_subsample(c, points, start + k))
            .collect();
        let out = model.describe(to_tensor(&prepared, points, device)); // [b, 256]
        data.extend(
            out.into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .expect("float descriptors"),
        );
    }
    Descriptors::new(DESCRIPTOR_DIM, data)
}

/// Recall of `model` on every environment's test set, with the descriptors behind it.
pub fn evaluate_backbone(
    model: &dyn Descriptor,
    points: usize,
    envs: &[Environment],
    batch: usize,
    device: &Device,
) -> Evaluation {
    evaluate_held_out(model, points, envs, HeldOut::Test, batch, device)
}

/// Recall of `model` on every environment's test or validation set.
pub fn evaluate_held_out(
    model: &dyn Descriptor,
    points: usize,
    envs: &[Environment],
    split: HeldOut,
    batch: usize,
    device: &Device,
) -> Evaluation {
    let mut recalls = vec![];
    let mut descriptors = vec![];
    for env in envs {
        let (set, eval) = env.held_out(split);
        let d = describe(model, &set.clouds, points, batch, device);
        let seconds: Vec<f64> = set.scans.iter().map(|s| s.seconds).collect();
        recalls.push(evaluate(
            &env.spec.name,
            &Euclidean(&d),
            &set.positions(),
            &seconds,
            eval,
        ));
        descriptors.push(d);
    }
    Evaluation {
        recalls,
        descriptors,
    }
}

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

impl crate::learn::memory::Embed for ModelEmbedder<'_> {
    fn embed(&mut self, environment: usize, scans: &[usize], augmented: bool) -> Descriptors {
        let training = &self.envs[environment].training;
        let clouds: Vec<Cloud> = scans
            .iter()
            .map(|&s| {
                let mut c = training.clouds[s].clone();
                if augmented {
                    crate::learn::augment::augment_cloud(&mut c, &mut self.rng);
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
