//! What a continual learner trains: a backbone and, when the variant asks for it, the
//! projection head on top and a prompt at the backbone's input seam. Evaluation uses the
//! descriptor: the backbone's, behind the prompt when there is one.

use super::head::ProjectionHead;
use super::prompt::Prompt;
use super::Network;
use super::{Backbone, Descriptor, DESCRIPTOR_DIM};
use burn::module::Module;
use burn::tensor::{Device, Tensor};

/// Width of the projection z.
pub const PROJECTION_DIM: usize = 128;

#[derive(Module, Debug)]
pub struct Encoder {
    pub backbone: Backbone,
    pub head: Option<ProjectionHead>,
    /// LifelongPR's prompt, from the second step on when the variant has one.
    pub prompt: Option<Prompt>,
}

impl Encoder {
    pub fn new(backbone: Backbone, projector: bool, device: &Device) -> Encoder {
        Encoder {
            backbone,
            head: projector.then(|| ProjectionHead::new(DESCRIPTOR_DIM, PROJECTION_DIM, device)),
            prompt: None,
        }
    }

    /// Clouds [B, N, 3] → descriptors f [B, 256], through the prompt when there is one.
    pub fn descriptor(&self, clouds: Tensor<3>) -> Tensor<2> {
        let prompt = self.prompt.as_ref().map(|p| p.forward(clouds.clone()));
        self.backbone.forward_with_prompt(clouds, prompt)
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
        let f = self.descriptor(clouds);
        let z = self.project(f.clone());
        (f, z)
    }
}

impl Descriptor for Encoder {
    fn describe(&self, clouds: Tensor<3>) -> Tensor<2> {
        self.descriptor(clouds)
    }
}
