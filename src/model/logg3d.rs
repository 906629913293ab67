//! LoGG3D-Net (Vidanapathirana et al., ICRA 2022) as CCL uses it (REFERENCE §7): the sparse
//! convolutional U-Net of SPVCNN with width factor 0.64, a per-point head to 256, and a global
//! max pool over each cloud. Left out, as CCL leaves them out: SPVCNN's point branches (the
//! per-point MLPs fused back into the voxel stages), second-order pooling and the local
//! consistency loss.
//!
//! stem (two 3³ convs) → four down stages [2³ stride-2 conv → two residual blocks] →
//! four up stages [2³ transposed conv → concat skip → two residual blocks] → Linear → max.
//!
//! Two variants pool as published LoGG3D-Net does, in part or whole: `logg3d-small-l2` scales
//! the max-pooled descriptor to unit length (without it a triplet loss can shrink every
//! descriptor at once), `logg3d-small-sop` uses the published head and second-order pooling.

use super::{BackboneEntry, Network};
use super::basic_block::{norm, ResidualBlock};
use crate::ops::l2_normalize::l2_normalize;
use crate::ops::sparse::{
    linear_rows, max_per_cloud, voxelize_prompted, SparseConv3d, SparseConvTranspose3d,
    SparseTensor,
};
use burn::module::Module;
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

/// Convolution (or transposed convolution) → BatchNorm → ReLU.
#[derive(Module, Debug)]
pub struct ConvBlock {
    conv: Option<SparseConv3d>,
    deconv: Option<SparseConvTranspose3d>,
    bn: BatchNorm,
}

impl ConvBlock {
    fn conv(input: usize, output: usize, kernel: usize, stride: usize, device: &Device) -> Self {
        ConvBlock {
            conv: Some(SparseConv3d::new(input, output, kernel, stride, device)),
            deconv: None,
            bn: BatchNormConfig::new(output).init(device),
        }
    }

    fn deconv(input: usize, output: usize, device: &Device) -> Self {
        ConvBlock {
            conv: None,
            deconv: Some(SparseConvTranspose3d::new(input, output, 2, device)),
            bn: BatchNormConfig::new(output).init(device),
        }
    }

    fn forward(&self, x: &SparseTensor) -> SparseTensor {
        let y = match (&self.conv, &self.deconv) {
            (Some(c), _) => c.forward(x),
            (None, Some(d)) => d.forward(x),
            (None, None) => unreachable!("a block has a convolution"),
        };
        norm(&self.bn, y, true)
    }
}

/// A stage: one convolution block, then two residual blocks.
#[derive(Module, Debug)]
pub struct Stage {
    entry: ConvBlock,
    blocks: Vec<ResidualBlock>,
}

impl Stage {
    fn run(&self, x: SparseTensor) -> SparseTensor {
        self.blocks.iter().fold(x, |x, b| b.forward(&x))
    }
}

#[derive(Module, Debug)]
pub struct LoGG3d {
    stem: Vec<ConvBlock>,
    down: Vec<Stage>,
    up: Vec<Stage>,
    head: Linear,
    /// Voxel size in normalised units.
    pub voxel: f32,
    /// How the per-point features become the descriptor (set by the registry, not saved).
    #[module(skip)]
    pub pooling: Pooling,
}

/// How the per-point features become one descriptor per cloud.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pooling {
    /// Each feature's maximum over the cloud's points (CCL's configuration).
    Max,
    /// The maximum, scaled to unit L2 norm.
    UnitMax,
    /// Second-order max pooling, as published LoGG3D-Net pools its 16 features per point
    /// into 256: see [`second_order_max`].
    SecondOrder,
}

/// Widths of a LoGG3D-Net.
#[derive(Clone, Debug)]
pub struct LoGG3dConfig {
    /// Stem, four down stages, four up stages.
    pub channels: [usize; 9],
    pub input: usize,
    /// The per-point head's width.
    pub features: usize,
    pub voxel: f32,
    pub pooling: Pooling,
}

impl LoGG3dConfig {
    /// SPVCNN's widths (32, 32, 64, 128, 256, 256, 128, 96, 96) × 0.64, as CCL configures it.
    pub fn ccl() -> LoGG3dConfig {
        LoGG3dConfig {
            channels: [20, 20, 40, 81, 163, 163, 81, 61, 61],
            input: 1,
            features: 256,
            voxel: 0.01,
            pooling: Pooling::Max,
        }
    }

    /// The demo-size configuration: the same network on clouds of 1024 points in voxels of
    /// 0.02, so a voxel holds about as many points as the published 4096 in voxels of 0.01.
    pub fn demo() -> LoGG3dConfig {
        LoGG3dConfig {
            voxel: 0.02,
            ..LoGG3dConfig::ccl()
        }
    }

    pub fn init(&self, device: &Device) -> LoGG3d {
        let c = self.channels;
        let stem = vec![
            ConvBlock::conv(self.input, c[0], 3, 1, device),
            ConvBlock::conv(c[0], c[0], 3, 1, device),
        ];
        let down = (1..5)
            .map(|i| Stage {
                entry: ConvBlock::conv(c[i - 1], c[i - 1], 2, 2, device),
                blocks: vec![
                    ResidualBlock::new(c[i - 1], c[i], device),
                    ResidualBlock::new(c[i], c[i], device),
                ],
            })
            .collect();
        // Up stage i maps c[4 + i - 1] → c[4 + i] and concatenates the skip of width c[4 - i].
        let up = (1..5)
            .map(|i| Stage {
                entry: ConvBlock::deconv(c[3 + i], c[4 + i], device),
                blocks: vec![
                    ResidualBlock::new(c[4 + i] + c[4 - i], c[4 + i], device),
                    ResidualBlock::new(c[4 + i], c[4 + i], device),
                ],
            })
            .collect();
        LoGG3d {
            stem,
            down,
            up,
            head: LinearConfig::new(c[8], self.features).init(device),
            voxel: self.voxel,
            pooling: self.pooling,
        }
    }
}

/// The configurations this network registers.
pub const CONFIGS: &[BackboneEntry] = &[
    BackboneEntry {
        name: "logg3d",
        description: "LoGG3D-Net as CCL uses it: sparse U-Net, widths ×0.64, per-point head, global max pool",
        points: 4096,
        build: |d| LoGG3dConfig::ccl().init(d).into(),
    },
    BackboneEntry {
        name: "logg3d-small",
        description: "demo-size LoGG3D-Net: 1024 points in voxels of 0.02, the same network",
        points: 1024,
        build: |d| LoGG3dConfig::demo().init(d).into(),
    },
    BackboneEntry {
        name: "logg3d-small-l2",
        description: "logg3d-small with its descriptor scaled to unit length, as published LoGG3D-Net scales its own",
        points: 1024,
        build: |d| {
            let config = LoGG3dConfig {
                pooling: Pooling::UnitMax,
                ..LoGG3dConfig::demo()
            };
            config.init(d).into()
        },
    },
    BackboneEntry {
        name: "logg3d-small-sop",
        description: "logg3d-small with published LoGG3D-Net's head: 16 features per point, second-order max pooling to 256, unit length",
        points: 1024,
        build: |d| {
            let config = LoGG3dConfig {
                features: 16,
                pooling: Pooling::SecondOrder,
                ..LoGG3dConfig::demo()
            };
            config.init(d).into()
        },
    },
];

/// Second-order max pooling (published LoGG3D-Net's `SOP`): per cloud, each entry of the
/// outer products f fᵀ of its points' features, maximised over the points, power-normalised
/// and scaled to unit length. [B, C²] from C features per point. The power normalisation is
/// the element-wise signed square root, where the published network takes the matrix square
/// root through an SVD, which Burn does not provide.
pub fn second_order_max(x: SparseTensor) -> Tensor<2> {
    let outer = x.map_features(|f| {
        let [m, c] = f.dims();
        (f.clone().unsqueeze_dim::<3>(2) * f.unsqueeze_dim::<3>(1)).reshape([m, c * c])
    });
    let pooled = max_per_cloud(&outer);
    // ε keeps the root's derivative finite where an entry is zero; sign(0) = 0 keeps it out.
    let root = pooled.clone().abs().add_scalar(1e-12).sqrt() * pooled.sign();
    l2_normalize(root, 1)
}

impl Network for LoGG3d {
    /// The input seam: as MinkLoc3D's, a prompt [B, N, 1] enters each voxel's feature.
    fn forward_with_prompt(&self, clouds: Tensor<3>, prompt: Option<Tensor<3>>) -> Tensor<2> {
        let x = voxelize_prompted(clouds, self.voxel, prompt);
        let x = self.stem.iter().fold(x, |x, b| b.forward(&x)); // stride 1, 20
        let mut skips = vec![x.clone()];
        let mut x = x;
        for stage in &self.down {
            x = stage.run(stage.entry.forward(&x)); // strides 2, 4, 8, 16
            skips.push(x.clone());
        }
        for (i, stage) in self.up.iter().enumerate() {
            let up = stage.entry.forward(&x); // strides 8, 4, 2, 1
            let skip = &skips[3 - i];
            let joined = up.map_features(|f| Tensor::cat(vec![f, skip.features.clone()], 1));
            x = stage.run(joined);
        }
        let per_point = x.map_features(|f| linear_rows(&self.head, f)); // [M, features]
        match self.pooling {
            Pooling::Max => max_per_cloud(&per_point), // [B, 256]
            Pooling::UnitMax => l2_normalize(max_per_cloud(&per_point), 1),
            Pooling::SecondOrder => second_order_max(per_point), // [B, 16²]
        }
    }

    fn prompt_width(&self) -> Option<usize> {
        Some(1)
    }

    fn voxel(&self) -> Option<f32> {
        Some(self.voxel)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::flex_op::test_tensors::vector;
    use crate::ops::sparse::from_coords;
    use burn::tensor::TensorData;

    #[test]
    fn second_order_max_pooling_by_hand() {
        // Cloud 0: features (1, 2) and (−3, 1), outer products (1, 2, 2, 4) and (9, −3, −3, 1),
        // maximum (9, 2, 2, 4), signed roots (3, √2, √2, 2), norm √17. Cloud 1: (0, −2) gives
        // (0, 0, 0, 4), then (0, 0, 0, 1), with finite gradients at its zeros.
        let device = Device::flex().autodiff();
        let data = TensorData::new(vec![1.0f32, 2.0, 0.0, -2.0, -3.0, 1.0], [3, 2]);
        let f = Tensor::<2>::from_data(data, &device).require_grad();
        let x = from_coords(vec![[0, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0]], 2, f.clone());
        let y = second_order_max(x);
        let got = vector(y.clone().inner());
        let r = 17f32.sqrt();
        let s = 2f32.sqrt() / r;
        let want = [3.0 / r, s, s, 2.0 / r, 0.0, 0.0, 0.0, 1.0];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{got:?}");
        }
        let grads = y.sum().backward();
        let g = vector(f.grad(&grads).unwrap());
        assert!(g.iter().all(|v| v.is_finite()), "{g:?}");
    }
}
