//! Training: the continual learner and its parts (objectives, feature pool, momentum encoder,
//! memory bank, distillation), pair batches, augmentation, the input pipeline and optimiser
//! settings.

pub mod adam;
pub mod augment;
pub mod config;
pub mod contrastive;
pub mod dataset;
pub mod distill;
pub mod embedder;
pub mod input;
pub mod learner;
pub mod loss;
pub mod memory;
pub mod momentum;
pub mod pairs;
pub mod pool;
pub mod recalibrate;
pub mod step;
pub mod strategy;
pub mod stream;
pub mod triplet;
