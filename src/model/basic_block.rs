//! The residual block both sparse backbones are built from (MinkLoc3D's BasicBlock, the
//! residual block of LoGG3D-Net's U-Net), and BatchNorm over a sparse tensor's rows.

use crate::ops::norm::batch_norm;
use crate::ops::sparse::conv::SparseConv3d;
use crate::ops::sparse::tensor::SparseTensor;
use burn::module::Module;
use burn::nn::{BatchNorm, BatchNormConfig};
use burn::tensor::activation::relu;
use burn::tensor::Device;

/// BatchNorm over the rows of a sparse tensor, then optionally ReLU.
pub fn norm(bn: &BatchNorm, x: SparseTensor, activate: bool) -> SparseTensor {
    x.map_features(|f| batch_norm(bn, f, activate))
}

/// Two 3³ convolutions with BatchNorm and a residual connection (a 1×1 convolution with
/// BatchNorm when the width changes).
#[derive(Module, Debug)]
pub struct ResidualBlock {
    conv1: SparseConv3d,
    bn1: BatchNorm,
    conv2: SparseConv3d,
    bn2: BatchNorm,
    shortcut: Option<(SparseConv3d, BatchNorm)>,
}

impl ResidualBlock {
    pub fn new(input: usize, output: usize, device: &Device) -> ResidualBlock {
        ResidualBlock {
            conv1: SparseConv3d::new(input, output, 3, 1, device),
            bn1: BatchNormConfig::new(output).init(device),
            conv2: SparseConv3d::new(output, output, 3, 1, device),
            bn2: BatchNormConfig::new(output).init(device),
            shortcut: (input != output).then(|| {
                (
                    SparseConv3d::new(input, output, 1, 1, device),
                    BatchNormConfig::new(output).init(device),
                )
            }),
        }
    }

    pub fn forward(&self, x: &SparseTensor) -> SparseTensor {
        let h = norm(&self.bn1, self.conv1.forward(x), true);
        let h = norm(&self.bn2, self.conv2.forward(&h), false);
        let skip = match &self.shortcut {
            Some((conv, bn)) => norm(bn, conv.forward(x), false).features,
            None => x.features.clone(),
        };
        h.map_features(|f| relu(f + skip))
    }
}
