//! PointNet building blocks: the shared per-point MLP and the spatial transformer (T-Net).
//!
//! Per-point features are kept channel-major, [B, C, N] (the layout of PyTorch's Conv1d), so a
//! per-point layer is one broadcast matmul, BatchNorm runs on its native [B, C, …] layout, and
//! max-pooling over the points reduces the contiguous last axis — over the middle axis it was
//! an order of magnitude slower on the CPU backends.

use crate::ops::conv_norm::{pointwise_norm, pointwise_norm_max};
use crate::ops::norm::batch_norm;
use burn::module::{Module, Param};
use burn::nn::{BatchNorm, BatchNormConfig, Initializer, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

/// A 1×1 convolution: the same affine map applied to every point, [B, C_in, N] → [B, C_out, N].
#[derive(Module, Debug)]
pub struct PointwiseConv {
    weight: Param<Tensor<2>>,
    bias: Param<Tensor<1>>,
}

impl PointwiseConv {
    pub fn new(input: usize, output: usize, device: &Device) -> PointwiseConv {
        // PyTorch's Conv1d / Linear default: U(−1/√fan_in, 1/√fan_in).
        let bound = 1.0 / (input as f64).sqrt();
        let init = Initializer::Uniform {
            min: -bound,
            max: bound,
        };
        PointwiseConv {
            weight: init.init([output, input], device),
            bias: init.init([output], device),
        }
    }

    /// `relu(bn(W · x + b))` when `activate`, else `bn(W · x + b)`; in inference one
    /// convolution with `bn` folded in.
    pub fn forward_normalised(&self, x: Tensor<3>, bn: &BatchNorm, activate: bool) -> Tensor<3> {
        pointwise_norm(x, (self.weight.val(), self.bias.val()), bn, activate)
    }

    /// Each channel's maximum over the points of `relu(bn(W · x + b))`, [B, C_out].
    pub fn forward_normalised_max(&self, x: Tensor<3>, bn: &BatchNorm) -> Tensor<2> {
        pointwise_norm_max(x, (self.weight.val(), self.bias.val()), bn)
    }
}

/// 1×1 conv → BatchNorm → ReLU for each consecutive pair of `widths`.
#[derive(Module, Debug)]
pub struct SharedMlp {
    layers: Vec<PointwiseConv>,
    norms: Vec<BatchNorm>,
}

impl SharedMlp {
    pub fn new(widths: &[usize], device: &Device) -> SharedMlp {
        let layers = widths
            .windows(2)
            .map(|w| PointwiseConv::new(w[0], w[1], device))
            .collect();
        let norms = widths[1..]
            .iter()
            .map(|&c| BatchNormConfig::new(c).init(device))
            .collect();
        SharedMlp { layers, norms }
    }

    /// [B, C_in, N] → [B, C_out, N].
    pub fn forward(&self, mut x: Tensor<3>) -> Tensor<3> {
        for (layer, norm) in self.layers.iter().zip(&self.norms) {
            x = layer.forward_normalised(x, norm, true);
        }
        x
    }

    /// Each channel's maximum over the points of [`SharedMlp::forward`], [B, C_out].
    pub fn forward_max(&self, mut x: Tensor<3>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        for (layer, norm) in self.layers[..last].iter().zip(&self.norms) {
            x = layer.forward_normalised(x, norm, true);
        }
        self.layers[last].forward_normalised_max(x, &self.norms[last])
    }
}

/// Linear → BatchNorm → ReLU on row vectors.
#[derive(Module, Debug)]
pub struct DenseStack {
    layers: Vec<Linear>,
    norms: Vec<BatchNorm>,
}

impl DenseStack {
    pub fn new(widths: &[usize], device: &Device) -> DenseStack {
        DenseStack {
            layers: widths
                .windows(2)
                .map(|w| LinearConfig::new(w[0], w[1]).init(device))
                .collect(),
            norms: widths[1..]
                .iter()
                .map(|&c| BatchNormConfig::new(c).init(device))
                .collect(),
        }
    }

    /// [B, C_in] → [B, C_out].
    pub fn forward(&self, mut x: Tensor<2>) -> Tensor<2> {
        for (layer, norm) in self.layers.iter().zip(&self.norms) {
            x = batch_norm(norm, layer.forward(x), true);
        }
        x
    }
}

/// Predicts a k×k transform of a cloud (or of its per-point features) from the cloud itself:
/// per-point MLP, max-pool, two fully connected layers, and a last layer initialised to zero
/// whose output is added to the identity, so training starts from "no transform".
#[derive(Module, Debug)]
pub struct TNet {
    points: SharedMlp,
    global: DenseStack,
    out: Linear,
    k: usize,
}

impl TNet {
    /// `point_widths` e.g. [64, 128, 1024], `fc_widths` e.g. [512, 256].
    pub fn new(k: usize, point_widths: &[usize], fc_widths: &[usize], device: &Device) -> TNet {
        let mut pw = vec![k];
        pw.extend_from_slice(point_widths);
        let mut fw = vec![*point_widths.last().unwrap()];
        fw.extend_from_slice(fc_widths);
        TNet {
            points: SharedMlp::new(&pw, device),
            global: DenseStack::new(&fw, device),
            out: LinearConfig::new(*fc_widths.last().unwrap(), k * k)
                .with_initializer(Initializer::Zeros)
                .init(device),
            k,
        }
    }

    /// [B, k, N] → the transform [B, k, k] to apply as `Tᵀ · x`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, _, _] = x.dims();
        let device = x.device();
        let pooled = self.points.forward_max(x); // [B, C]
        let t = self.out.forward(self.global.forward(pooled)); // [B, k·k]
        let eye = Tensor::<2>::eye(self.k, &device).reshape([1, self.k * self.k]);
        (t + eye).reshape([b, self.k, self.k])
    }
}
