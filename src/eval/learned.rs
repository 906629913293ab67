//! Descriptors of a learned backbone, for evaluation.

use super::knn::{Descriptors, Euclidean};
use super::recall::{evaluate, Evaluation};
use crate::data::environment::{Environment, HeldOut};
use crate::data::preprocess::Cloud;
use crate::model::input::{eval_subsample, to_tensor};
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
