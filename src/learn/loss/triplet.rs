//! Fine-tuning's and InCloud's objective: the batch-hard triplet loss on the descriptors.

use super::ObjectiveTerm;
use crate::learn::pairs::batch_masks;
use crate::learn::step::{BatchForward, StepState};
use crate::learn::triplet::batch_hard_triplet;
use burn::tensor::Tensor;

pub struct BatchHardTriplet;

impl ObjectiveTerm for BatchHardTriplet {
    fn loss(&self, b: &BatchForward, _state: &mut StepState) -> Tensor<1> {
        let (positive, negative) = batch_masks(&b.set.tuples, b.indices);
        let cfg = b.config;
        batch_hard_triplet(
            b.descriptors.clone(),
            &positive,
            &negative,
            cfg.margin,
            cfg.swap,
        )
        .0
    }
}
