//! A network's input: clouds subsampled to the backbone's point count and stacked into a
//! [B, N, 3] tensor. Evaluation subsamples each cloud with a seed of its own, so every backend
//! and every run describes the same points.

use crate::data::preprocess::Cloud;
use crate::rng::{mix, stream};
use burn::tensor::{Device, Tensor, TensorData};
use rand::seq::index::sample;
use rand::Rng;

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
