//! MinkLoc3D (Komorowski, WACV 2021) as REFERENCE §7 gives it: a sparse-voxel feature pyramid
//! with one top-down step and GeM pooling.
//!
//! clouds → quantise (0.01, feature 1) → conv0 5³ → three stages of [2³ stride-2 conv →
//! BasicBlock] (widths 32, 64, 64; strides 2, 4, 8) → 1×1 conv to 256 at stride 8 →
//! 2³ transposed conv to stride 4 + 1×1 conv of the stride-4 features → GeM → 256-d.

use super::{BackboneEntry, Network};
use super::basic_block::{norm, ResidualBlock};
use crate::ops::sparse::{voxelize_prompted, Gem, SparseConv3d, SparseConvTranspose3d};
use burn::module::Module;
use burn::nn::{BatchNorm, BatchNormConfig};
use burn::tensor::{Device, Tensor};

#[derive(Module, Debug)]
pub struct MinkLoc3d {
    conv0: SparseConv3d,
    bn0: BatchNorm,
    down: Vec<SparseConv3d>,
    down_bn: Vec<BatchNorm>,
    blocks: Vec<ResidualBlock>,
    top: SparseConv3d,
    up: SparseConvTranspose3d,
    lateral: SparseConv3d,
    pool: Gem,
    /// Voxel size in normalised units.
    pub voxel: f32,
}

/// Widths and sizes of a MinkLoc3D.
#[derive(Clone, Debug)]
pub struct MinkLoc3dConfig {
    pub planes: Vec<usize>,
    pub conv0_kernel: usize,
    pub features: usize,
    pub voxel: f32,
}

impl MinkLoc3dConfig {
    /// The published configuration (≈1.06 M parameters).
    pub fn paper() -> MinkLoc3dConfig {
        MinkLoc3dConfig {
            planes: vec![32, 64, 64],
            conv0_kernel: 5,
            features: 256,
            voxel: 0.01,
        }
    }

    /// The demo-size configuration: clouds of 1024 points in voxels of 0.02, so a voxel holds
    /// about as many points as the published 4096 points in voxels of 0.01 (points lie on
    /// surfaces: a quarter of the points, four times the voxel face).
    pub fn demo() -> MinkLoc3dConfig {
        MinkLoc3dConfig {
            voxel: 0.02,
            ..MinkLoc3dConfig::paper()
        }
    }

    pub fn init(&self, device: &Device) -> MinkLoc3d {
        let p = &self.planes;
        let mut width = p[0];
        let (mut down, mut down_bn, mut blocks) = (vec![], vec![], vec![]);
        for &plane in p {
            down.push(SparseConv3d::new(width, width, 2, 2, device));
            down_bn.push(BatchNormConfig::new(width).init(device));
            blocks.push(ResidualBlock::new(width, plane, device));
            width = plane;
        }
        let f = self.features;
        MinkLoc3d {
            conv0: SparseConv3d::new(1, p[0], self.conv0_kernel, 1, device),
            bn0: BatchNormConfig::new(p[0]).init(device),
            down,
            down_bn,
            blocks,
            top: SparseConv3d::new(p[p.len() - 1], f, 1, 1, device),
            up: SparseConvTranspose3d::new(f, f, 2, device),
            lateral: SparseConv3d::new(p[p.len() - 2], f, 1, 1, device),
            pool: Gem::new(3.0, 1e-6, device),
            voxel: self.voxel,
        }
    }
}

/// The configurations this network registers.
pub const CONFIGS: &[BackboneEntry] = &[
    BackboneEntry {
        name: "minkloc3d",
        description: "MinkLoc3D as published: voxels of 0.01, conv0 5³, widths 32-64-64, one top-down step, GeM",
        points: 4096,
        build: |d| MinkLoc3dConfig::paper().init(d).into(),
    },
    BackboneEntry {
        name: "minkloc3d-small",
        description: "demo-size MinkLoc3D: 1024 points in voxels of 0.02 (the published density per voxel), the same network",
        points: 1024,
        build: |d| MinkLoc3dConfig::demo().init(d).into(),
    },
];

impl Network for MinkLoc3d {
    /// The input seam: a prompt [B, N, 1] enters each voxel's feature (1 + the prompt of its
    /// first point).
    fn forward_with_prompt(&self, clouds: Tensor<3>, prompt: Option<Tensor<3>>) -> Tensor<2> {
        let x = voxelize_prompted(clouds, self.voxel, prompt);
        let mut x = norm(&self.bn0, self.conv0.forward(&x), true); // stride 1, 32
        let mut pyramid = vec![];
        for ((conv, bn), block) in self.down.iter().zip(&self.down_bn).zip(&self.blocks) {
            x = block.forward(&norm(bn, conv.forward(&x), true)); // strides 2, 4, 8
            pyramid.push(x.clone());
        }
        let top = self.top.forward(&x); // stride 8, 256
        let up = self.up.forward(&top); // stride 4, 256
        let lateral = self.lateral.forward(&pyramid[pyramid.len() - 2]); // stride 4, 256
        let fused = up.map_features(|f| f + lateral.features);
        self.pool.forward(&fused) // [B, 256]
    }

    fn prompt_width(&self) -> Option<usize> {
        Some(1)
    }

    fn voxel(&self) -> Option<f32> {
        Some(self.voxel)
    }
}
