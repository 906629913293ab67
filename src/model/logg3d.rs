//! LoGG3D-Net (Vidanapathirana et al., ICRA 2022) as CCL uses it (REFERENCE §7): the sparse
//! convolutional U-Net of SPVCNN with width factor 0.64, a per-point head to 256, and a global
//! max pool over each cloud. Left out, as CCL leaves them out: SPVCNN's point branches (the
//! per-point MLPs fused back into the voxel stages), second-order pooling and the local
//! consistency loss.
//!
//! stem (two 3³ convs) → four down stages [2³ stride-2 conv → two residual blocks] →
//! four up stages [2³ transposed conv → concat skip → two residual blocks] → Linear → max.
//!
//! `logg3d-small-l2` scales the descriptor to unit length, as published LoGG3D-Net scales its
//! second-order-pooled one: without it a triplet loss can shrink every descriptor at once.

use super::{BackboneEntry, Network};
use super::basic_block::{norm, ResidualBlock};
use super::netvlad::l2_normalize;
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
    /// Whether the descriptor is scaled to unit L2 norm.
    pub unit_descriptor: bool,
}

/// Widths of a LoGG3D-Net.
#[derive(Clone, Debug)]
pub struct LoGG3dConfig {
    /// Stem, four down stages, four up stages.
    pub channels: [usize; 9],
    pub input: usize,
    pub features: usize,
    pub voxel: f32,
    pub unit_descriptor: bool,
}

impl LoGG3dConfig {
    /// SPVCNN's widths (32, 32, 64, 128, 256, 256, 128, 96, 96) × 0.64, as CCL configures it.
    pub fn ccl() -> LoGG3dConfig {
        LoGG3dConfig {
            channels: [20, 20, 40, 81, 163, 163, 81, 61, 61],
            input: 1,
            features: 256,
            voxel: 0.01,
            unit_descriptor: false,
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
            unit_descriptor: self.unit_descriptor,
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
                unit_descriptor: true,
                ..LoGG3dConfig::demo()
            };
            config.init(d).into()
        },
    },
];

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
        let per_point = x.map_features(|f| linear_rows(&self.head, f)); // [M, 256]
        let descriptor = max_per_cloud(&per_point); // [B, 256]
        match self.unit_descriptor {
            true => l2_normalize(descriptor, 1),
            false => descriptor,
        }
    }

    fn prompt_width(&self) -> Option<usize> {
        Some(1)
    }

    fn voxel(&self) -> Option<f32> {
        Some(self.voxel)
    }
}
