//! NetVLAD aggregation with context gating (Arandjelović et al.; as in PointNetVLAD's
//! "NetVLADLoupe"): soft-assign each local feature to K clusters, sum the residuals to the
//! cluster centres, normalise, project to the output size and gate.

use crate::ops::channel_softmax::channel_softmax;
use crate::ops::conv_norm::pointwise_norm;
use crate::ops::l2_normalize::l2_normalize;
use crate::ops::norm::batch_norm;
use crate::ops::weighted_sum::weighted_sums;
use burn::module::{Module, Param};
use burn::nn::{BatchNorm, BatchNormConfig, Initializer};
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor};

/// Context gating: y = x ⊙ σ(BN(x·W)).
#[derive(Module, Debug)]
pub struct ContextGating {
    weights: Param<Tensor<2>>,
    norm: BatchNorm,
}

impl ContextGating {
    pub fn new(dim: usize, device: &Device) -> ContextGating {
        ContextGating {
            weights: Initializer::Normal {
                mean: 0.0,
                std: 1.0 / (dim as f64).sqrt(),
            }
            .init([dim, dim], device),
            norm: BatchNormConfig::new(dim).init(device),
        }
    }

    /// [B, D] → [B, D].
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let gates = sigmoid(batch_norm(
            &self.norm,
            x.clone().matmul(self.weights.val()),
            false,
        ));
        x * gates
    }
}

#[derive(Module, Debug)]
pub struct NetVlad {
    /// Soft-assignment weights [D, K] (no bias: BatchNorm follows).
    assignment: Param<Tensor<2>>,
    assignment_norm: BatchNorm,
    /// Cluster centres [D, K].
    centres: Param<Tensor<2>>,
    /// Projection of the flattened VLAD [K·D, output] (no bias: BatchNorm follows).
    hidden: Param<Tensor<2>>,
    hidden_norm: BatchNorm,
    gating: ContextGating,
    clusters: usize,
}

impl NetVlad {
    pub fn new(dim: usize, clusters: usize, output: usize, device: &Device) -> NetVlad {
        let normal = |std: f64| Initializer::Normal { mean: 0.0, std };
        let s = 1.0 / (dim as f64).sqrt();
        NetVlad {
            assignment: normal(s).init([dim, clusters], device),
            assignment_norm: BatchNormConfig::new(clusters).init(device),
            centres: normal(s).init([dim, clusters], device),
            hidden: normal(s).init([clusters * dim, output], device),
            hidden_norm: BatchNormConfig::new(output).init(device),
            gating: ContextGating::new(output, device),
            clusters,
        }
    }

    /// Local features [B, D, N] → global descriptor [B, output].
    pub fn forward(&self, x: Tensor<3>) -> Tensor<2> {
        let [b, d, _] = x.dims();
        let k = self.clusters;
        // The soft assignment's logits are a 1×1 convolution with the weights [K, D], no bias.
        let no_bias = Tensor::zeros([k], &x.device());
        let weights = (self.assignment.val().transpose(), no_bias);
        let logits = pointwise_norm(x.clone(), weights, &self.assignment_norm, false); // [B, K, N]
        let assign = channel_softmax(logits); // [B, K, N]
        let mass = assign.clone().sum_dim(2).reshape([b, 1, k]); // [B, 1, K]
        let anchor = mass * self.centres.val().unsqueeze_dim::<3>(0); // [B, D, K]
        let vlad = weighted_sums(x, assign) - anchor; // [B, D, K]
        let vlad = l2_normalize(vlad, 1); // intra-normalisation over D
        let vlad = l2_normalize(vlad.reshape([b, d * k]), 1); // [B, D·K]
        let out = batch_norm(&self.hidden_norm, vlad.matmul(self.hidden.val()), false); // [B, output]
        self.gating.forward(out)
    }
}
