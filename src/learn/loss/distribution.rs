//! CCL's distribution distillation (Sec. III-C): on the batch's memory clouds, the teacher's
//! similarity distribution distilled into the student's, weighted by the memory's share of
//! the step (or a sigmoid ramp).

use super::DistillationTerm;
use crate::learn::config::{DistillationConfig, KdWeighting};
use crate::learn::distill::distribution_kd;
use crate::learn::step::{row_tensor, BatchForward};
use crate::learn::strategy::Memory;
use crate::model::encoder::Encoder;
use burn::tensor::Tensor;

pub struct DistributionKd;

impl DistillationTerm for DistributionKd {
    fn weight(&self, kd: &DistillationConfig, ratio: f64, epoch: usize, epochs: usize) -> f64 {
        match kd.weighting {
            KdWeighting::Ratio => ratio,
            KdWeighting::Sigmoid => kd.sigmoid(epoch, epochs),
        }
    }

    fn term(&self, b: &BatchForward, teacher: &Encoder, _memory: Memory) -> Option<Tensor<1>> {
        let kd = &b.config.distillation;
        let rows = b.memory_rows();
        (rows.len() >= 2).then(|| {
            let (_, z_old) =
                teacher.forward(b.clouds.clone().select(0, row_tensor(&rows, &b.plain())));
            let z_new = b.projections.clone().select(0, row_tensor(&rows, b.device));
            distribution_kd(z_new, z_old, kd.temperature, kd.diagonal)
        })
    }
}
