//! A batch's loss: the step's objective, plus λ times a distillation term from the frozen
//! teacher. Each term is one file behind [`ObjectiveTerm`] or [`DistillationTerm`], found by
//! the name a variant's `objective` or `distillation` key gives it ([`objective`],
//! [`distillation`]); the arithmetic they compose is in [`super::triplet`],
//! [`super::contrastive`] and [`super::distill`], tested against reference values there.

pub mod contrastive;
pub mod distribution;
pub mod structure_aware;
pub mod triplet;

use super::config::DistillationConfig;
use super::dataset::TrainingSet;
use super::pool::FeaturePool;
use super::step::{BatchForward, StepState};
use super::strategy::{Distillation, Memory, Objective};
use crate::model::encoder::Encoder;
use burn::tensor::{Device, Tensor};

/// What a step minimises on its own environment.
pub trait ObjectiveTerm: Sync {
    /// The key encoder and feature pool the term reads, built at the start of step `step`.
    fn begin(&self, _start: &StepStart) -> (Option<Encoder>, Option<FeaturePool>) {
        (None, None)
    }

    /// The batch's loss; it may update what the step holds (the key encoder, the pool).
    fn loss(&self, batch: &BatchForward, state: &mut StepState) -> Tensor<1>;
}

/// What keeps a continual step close to the teacher.
pub trait DistillationTerm: Sync {
    /// λ at `epoch` of `epochs`, for a step whose memory holds `memory_ratio` clouds per
    /// current cloud.
    fn weight(
        &self,
        kd: &DistillationConfig,
        memory_ratio: f64,
        epoch: usize,
        epochs: usize,
    ) -> f64;

    /// The term before λ, or none where the batch holds too little for it.
    fn term(&self, batch: &BatchForward, teacher: &Encoder, memory: Memory) -> Option<Tensor<1>>;
}

/// What a term may build from at the start of a step.
pub struct StepStart<'a> {
    pub student: &'a Encoder,
    pub set: &'a TrainingSet,
    pub step: usize,
    pub seed: u64,
    /// Points per cloud the backbone is fed.
    pub points: usize,
    /// The plain device the key encoder runs on.
    pub plain: &'a Device,
}

/// The objective a variant's `objective` names.
pub fn objective(o: Objective) -> &'static dyn ObjectiveTerm {
    match o {
        Objective::Triplet => &triplet::BatchHardTriplet,
        Objective::Contrastive => &contrastive::AsymmetricContrastive,
    }
}

/// The distillation term a variant's `distillation` names, if any.
pub fn distillation(d: Distillation) -> Option<&'static dyn DistillationTerm> {
    match d {
        Distillation::None => None,
        Distillation::StructureAware => Some(&structure_aware::StructureAware),
        Distillation::Distribution => Some(&distribution::DistributionKd),
    }
}
