//! What a continual learner trains: a backbone and, when the variant asks for it, the
//! projection head on top. Evaluation uses the backbone's descriptor alone.

use super::head::ProjectionHead;
use super::{Backbone, DESCRIPTOR_DIM};
use burn::module::Module;
use burn::tensor::{Device, Tensor};

/// Width of the projection z.
pub const PROJECTION_DIM: usize = 128;

#[derive(Module, Debug)]
pub struct Encoder {
    pub backbone: Backbone,
    pub head: Option<ProjectionHead>,
}

impl Encoder {
    pub fn new(backbone: Backbone, projector: bool, device: &Device) -> Encoder {
        Encoder {
            backbone,
            head: projector.then(|| ProjectionHead::new(DESCRIPTOR_DIM, PROJECTION_DIM, device)),
        }
    }

    /// Width of what [`Encoder::project`] returns.
    pub fn projection_dim(&self) -> usize {
        if self.head.is_some() {
            PROJECTION_DIM
        } else {
            DESCRIPTOR_DIM
        }
    }

    /// Descriptors f [B, 256] → the features the contrastive and KD losses compare: the head's
    /// projection z [B, 128], or f itself without a head (unnormalised either way).
    pub fn project(&self, f: Tensor<2>) -> Tensor<2> {
        match &self.head {
            Some(head) => head.forward(f),
            None => f,
        }
    }

    /// Clouds [B, N, 3] → (descriptors f [B, 256], projections [B, D]).
    pub fn forward(&self, clouds: Tensor<3>) -> (Tensor<2>, Tensor<2>) {
        let f = self.backbone.forward(clouds);
        let z = self.project(f.clone());
        (f, z)
    }
}
