//! InCloud's structure-aware distillation: the angles of every triple of descriptors, the
//! teacher's against the student's, weighted by a sigmoid ramp over the step.

use super::DistillationTerm;
use crate::learn::config::DistillationConfig;
use crate::learn::distill::structure_aware_kd;
use crate::learn::step::{row_tensor, BatchForward};
use crate::learn::strategy::Memory;
use crate::model::encoder::Encoder;
use burn::tensor::Tensor;

pub struct StructureAware;

impl DistillationTerm for StructureAware {
    fn weight(&self, kd: &DistillationConfig, _ratio: f64, epoch: usize, epochs: usize) -> f64 {
        kd.structure_weight * kd.sigmoid(epoch, epochs)
    }

    /// InCloud (replay) distils every cloud of the batch; beside memory review, as LifelongPR
    /// does, only the memory's.
    fn term(&self, b: &BatchForward, teacher: &Encoder, memory: Memory) -> Option<Tensor<1>> {
        let margin = b.config.distillation.structure_margin;
        if memory != Memory::Review {
            let old = teacher.descriptor(b.clouds.clone()); // [2B, 256]
            return Some(structure_aware_kd(b.descriptors.clone(), old, margin));
        }
        let rows = b.memory_rows();
        (rows.len() >= 3).then(|| {
            let old = teacher.descriptor(b.clouds.clone().select(0, row_tensor(&rows, &b.plain())));
            let new = b.descriptors.clone().select(0, row_tensor(&rows, b.device));
            structure_aware_kd(new, old, margin)
        })
    }
}
