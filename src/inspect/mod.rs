//! Looking at a benchmark before training on it: per-environment statistics and bird's-eye
//! images, so the differences between domains can be read and seen.

pub mod birdseye;
pub mod offsets;
pub mod summary;
