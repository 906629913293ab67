//! What lives for one continual step (the frozen teacher, the momentum encoder, the feature
//! pool) and what one batch of it hands the loss terms: the learner owns the loop, the terms
//! of [`super::loss`] read these.

use super::config::TrainingConfig;
use super::dataset::TrainingSet;
use super::pool::FeaturePool;
use crate::model::encoder::Encoder;
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand_chacha::ChaCha8Rng;

/// What lives for one step only: the frozen teacher, the key encoder and the feature pool.
pub struct StepState {
    /// The model as the previous step left it, in evaluation mode on a plain device.
    pub teacher: Option<Encoder>,
    /// The momentum encoder, in evaluation mode on a plain device.
    pub key: Option<Encoder>,
    pub pool: Option<FeaturePool>,
    /// λ's ratio: memory clouds per current cloud.
    pub memory_ratio: f64,
    /// The stream the pool's negatives are drawn from.
    pub draws: ChaCha8Rng,
}

/// One batch `[A; P]` as the student saw it.
pub struct BatchForward<'a> {
    pub set: &'a TrainingSet,
    /// The batch's samples: the step's own below `set.current`, memory clouds from there on.
    pub indices: &'a [usize],
    pub step: usize,
    pub student: &'a Encoder,
    pub config: &'a TrainingConfig,
    /// The autodiff device the student trains on.
    pub device: &'a Device,
    /// The clouds `[2B, N, 3]` on the plain device, for the teacher and the key encoder.
    pub clouds: Tensor<3>,
    /// The student's descriptors `[2B, 256]`.
    pub descriptors: Tensor<2>,
    /// The student's projections `[2B, D]` (the descriptors without a projector).
    pub projections: Tensor<2>,
}

impl BatchForward<'_> {
    /// The plain device the teacher and the key encoder run on.
    pub fn plain(&self) -> Device {
        self.device.clone().without_autodiff()
    }

    /// The batch rows that are memory clouds (under review, the batch's second part).
    pub fn memory_rows(&self) -> Vec<i64> {
        (0..self.indices.len())
            .filter(|&r| self.indices[r] >= self.set.current)
            .map(|r| r as i64)
            .collect()
    }
}

/// `rows` as an index tensor on `device`.
pub fn row_tensor(rows: &[i64], device: &Device) -> Tensor<1, Int> {
    Tensor::from_data(TensorData::new(rows.to_vec(), [rows.len()]), device)
}
