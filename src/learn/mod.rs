//! Training: pair batches, augmentation, the input pipeline, losses, optimiser settings and
//! the per-step training loop.

pub mod augment;
pub mod config;
pub mod input;
pub mod pairs;
pub mod trainer;
pub mod triplet;
