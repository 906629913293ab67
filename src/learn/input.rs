//! Turning clouds into network input: subsampling to the backbone's point count, augmentation,
//! and a background thread that prepares the next batches while the model trains.

use super::augment::{augment_cloud, BatchTransform};
use crate::data::preprocess::Cloud;
use crate::sim::rng::{mix, stream};
use burn::tensor::{Device, Tensor, TensorData};
use rand::seq::index::sample;
use rand::Rng;
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;

/// `points` points of `cloud`, chosen without replacement by `rng` (all, if it has fewer).
pub fn subsample(cloud: &[[f32; 3]], points: usize, rng: &mut impl Rng) -> Cloud {
    if cloud.len() <= points {
        let mut c = cloud.to_vec();
        while c.len() < points && !cloud.is_empty() {
            c.push(cloud[rng.gen_range(0..cloud.len())]);
        }
        return c;
    }
    let mut idx = sample(rng, cloud.len(), points).into_vec();
    idx.sort_unstable();
    idx.into_iter().map(|i| cloud[i]).collect()
}

/// The fixed subsample used at evaluation: seeded by the cloud's index, so every backend and
/// every run sees the same points.
pub fn eval_subsample(cloud: &[[f32; 3]], points: usize, index: usize) -> Cloud {
    subsample(cloud, points, &mut stream(mix(index as u64), &[0xE7A1]))
}

/// Flattens clouds of `points` points into a [B, points, 3] tensor.
pub fn to_tensor(clouds: &[Cloud], points: usize, device: &Device) -> Tensor<3> {
    let mut flat = Vec::with_capacity(clouds.len() * points * 3);
    for c in clouds {
        debug_assert_eq!(c.len(), points);
        for p in c {
            flat.extend_from_slice(p);
        }
    }
    Tensor::from_data(TensorData::new(flat, [clouds.len(), points, 3]), device)
}

/// A training batch ready for the network: scan indices and their prepared clouds.
pub struct PreparedBatch {
    pub indices: Vec<usize>,
    pub clouds: Vec<Cloud>,
}

/// Prepares `batches` on a background thread (two ahead), each seeded by `(seed, batch index)`.
pub fn prepare_in_background(
    clouds: Arc<Vec<Cloud>>,
    batches: Vec<Vec<usize>>,
    points: usize,
    augment: bool,
    seed: u64,
) -> Receiver<PreparedBatch> {
    let (tx, rx) = sync_channel(2);
    std::thread::spawn(move || {
        for (b, indices) in batches.into_iter().enumerate() {
            let mut rng = stream(seed, &[b as u64]);
            let transform = BatchTransform::sample(&mut rng);
            let prepared = indices
                .iter()
                .map(|&i| {
                    let mut c = subsample(&clouds[i], points, &mut rng);
                    if augment {
                        augment_cloud(&mut c, &mut rng);
                        for p in c.iter_mut() {
                            *p = transform.apply(*p);
                        }
                    }
                    c
                })
                .collect();
            if tx
                .send(PreparedBatch {
                    indices,
                    clouds: prepared,
                })
                .is_err()
            {
                return; // the trainer stopped early
            }
        }
    });
    rx
}
