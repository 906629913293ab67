//! MinkLoc3D (Komorowski, WACV 2021) as REFERENCE §7 gives it: a sparse-voxel feature pyramid
//! with one top-down step and GeM pooling.
//!
//! clouds → quantise (0.01, feature 1) → conv0 5³ → three stages of [2³ stride-2 conv →
//! BasicBlock] (widths 32, 64, 64; strides 2, 4, 8) → 1×1 conv to 256 at stride 8 →
//! 2³ transposed conv to stride 4 + 1×1 conv of the stride-4 features → GeM → 256-d.

use super::{BackboneEntry, Network};
use super::basic_block::{norm, ResidualBlock};
use crate::ops::sparse::{
    sparse_conv_transpose, voxelize_prompted, Gem, SparseConv3d, SparseConvTranspose3d,
    SparseTensor,
};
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

impl MinkLoc3d {
    /// `up(top(x))`: the 1×1 convolution to 256 features at stride 8, then the transposed
    /// convolution to stride 4. Nothing non-linear lies between them, so the transpose runs
    /// once with their product per kernel offset, [8, C, 256]: every stride-4 row costs C · 256
    /// multiply-adds instead of 256 · 256, and the stride-8 rows' 256 features are never made.
    /// The same function and parameters; only the order of the products changes.
    fn top_then_up(&self, x: &SparseTensor) -> SparseTensor {
        let [_, c, f] = self.top.weight.dims();
        let [volume, ..] = self.up.weight.dims();
        let top = self.top.weight.val().reshape([1, c, f]).repeat_dim(0, volume);
        sparse_conv_transpose(x, top.matmul(self.up.weight.val()), self.up.kernel)
    }
}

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
        let up = self.top_then_up(&x); // stride 4, 256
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::flex_op::test_tensors::{random, vector};
    use crate::ops::sparse::from_coords;

    /// The reassociated `up(top(x))` against the two layers run one after the other: output
    /// and the gradients of the input and of both weights.
    #[test]
    fn top_then_up_equals_the_two_layers_forward_and_backward() {
        let train = Device::flex().autodiff();
        let net = MinkLoc3dConfig::demo().init(&train);
        // Two clouds of voxels at stride 8 (and their stride-4 children), 64 features.
        let mut coords = vec![];
        for b in 0..2 {
            for i in 0..40 {
                coords.push([b, (i % 5) * 4, (i / 5 % 4) * 4, (i / 20) * 4 + 4 * b]);
            }
        }
        let x = random([coords.len(), 1], 1, &train);
        let fine = from_coords(coords, 2, x);
        let coarse = [2, 4, 8].map(|s| fine.context.level(s).coords.len())[2];
        let run = |reassociated: bool| {
            let features = random([coarse, 64], 2, &train).require_grad();
            let at8 = SparseTensor {
                features: features.clone(),
                stride: 8,
                context: fine.context.clone(),
            };
            let up = if reassociated {
                net.top_then_up(&at8)
            } else {
                net.up.forward(&net.top.forward(&at8))
            };
            let r = random(up.features.dims(), 3, &train);
            let grads = (up.features.clone() * r).sum().backward();
            [
                vector(up.features.inner()),
                vector(features.grad(&grads).unwrap()),
                vector(net.top.weight.val().grad(&grads).unwrap()),
                vector(net.up.weight.val().grad(&grads).unwrap()),
            ]
        };
        let (ours, theirs) = (run(true), run(false));
        for (name, (a, b)) in ["output", "input grad", "top grad", "up grad"]
            .iter()
            .zip(ours.iter().zip(&theirs))
        {
            assert_eq!(a.len(), b.len(), "{name}");
            let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            for (u, v) in a.iter().zip(b) {
                assert!((u - v).abs() <= 1e-5 * scale.max(1.0), "{name}: {u} vs {v}");
            }
        }
    }
}
