//! The projection head of contrastive training: Linear(256→256, no bias) → BatchNorm → ReLU →
//! Linear(256→128). Used only in training; evaluation uses the backbone's descriptor.

use crate::ops::norm::batch_norm;
use burn::module::Module;
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

#[derive(Module, Debug)]
pub struct ProjectionHead {
    hidden: Linear,
    norm: BatchNorm,
    out: Linear,
}

impl ProjectionHead {
    pub fn new(input: usize, output: usize, device: &Device) -> ProjectionHead {
        ProjectionHead {
            hidden: LinearConfig::new(input, input)
                .with_bias(false)
                .init(device),
            norm: BatchNormConfig::new(input).init(device),
            out: LinearConfig::new(input, output).init(device),
        }
    }

    /// [B, 256] → [B, 128].
    pub fn forward(&self, f: Tensor<2>) -> Tensor<2> {
        self.out
            .forward(batch_norm(&self.norm, self.hidden.forward(f), true))
    }
}
