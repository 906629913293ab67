//! PointNetVLAD (Uy & Lee, CVPR 2018): PointNet local features aggregated by NetVLAD.
//!
//! REFERENCE §7: input T-Net (3→64→128→1024, max-pool, FC 512→256→9), point convs 3→64→64,
//! feature T-Net (64×64), 64→64→128→1024, NetVLAD with 64 clusters, FC to 256, BatchNorm,
//! context gating. ≈19.8 M parameters, ≈2.3 G multiply-adds per 4096-point cloud.

use super::{BackboneEntry, Network};
use super::netvlad::NetVlad;
use super::pointnet::{SharedMlp, TNet};
use burn::module::Module;
use burn::tensor::{Device, Tensor};

/// Sizes of a PointNetVLAD.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct PointNetVladConfig {
    /// Points per cloud the network is fed.
    pub points: usize,
    pub tnet_points: [usize; 3],
    pub tnet_fc: [usize; 2],
    /// First per-point MLP (after 3 inputs), before the feature transform.
    pub mlp1: [usize; 2],
    /// Second per-point MLP, after the feature transform.
    pub mlp2: [usize; 3],
    pub clusters: usize,
    pub output: usize,
    /// The input and feature T-Nets; without them both transforms are the identity.
    pub transforms: bool,
}

impl PointNetVladConfig {
    /// The paper's network.
    pub fn paper() -> PointNetVladConfig {
        PointNetVladConfig {
            points: 4096,
            tnet_points: [64, 128, 1024],
            tnet_fc: [512, 256],
            mlp1: [64, 64],
            mlp2: [64, 128, 1024],
            clusters: 64,
            output: 256,
            transforms: true,
        }
    }

    /// The demo-size network: 1024 points, a quarter of the widths, 16 clusters, same 256-d
    /// output. About 1.3 M parameters (most in the VLAD projection) and ~40× fewer multiply-adds
    /// per cloud than the paper's.
    pub fn small() -> PointNetVladConfig {
        PointNetVladConfig {
            points: 1024,
            tnet_points: [16, 32, 256],
            tnet_fc: [128, 64],
            mlp1: [16, 16],
            mlp2: [16, 32, 256],
            clusters: 16,
            output: 256,
            transforms: true,
        }
    }

    /// The demo-size network without its T-Nets: the points and their features enter the
    /// shared MLPs untransformed. An architecture probe: does the rest of the network learn
    /// where the whole one does not?
    pub fn small_without_transforms() -> PointNetVladConfig {
        PointNetVladConfig {
            transforms: false,
            ..PointNetVladConfig::small()
        }
    }

    pub fn init(&self, device: &Device) -> PointNetVlad {
        let f = self.mlp1[1];
        PointNetVlad {
            input_transform: self
                .transforms
                .then(|| TNet::new(3, &self.tnet_points, &self.tnet_fc, device)),
            mlp1: SharedMlp::new(&[3, self.mlp1[0], self.mlp1[1]], device),
            feature_transform: self
                .transforms
                .then(|| TNet::new(f, &self.tnet_points, &self.tnet_fc, device)),
            mlp2: SharedMlp::new(&[f, self.mlp2[0], self.mlp2[1], self.mlp2[2]], device),
            vlad: NetVlad::new(self.mlp2[2], self.clusters, self.output, device),
        }
    }
}

#[derive(Module, Debug)]
pub struct PointNetVlad {
    input_transform: Option<TNet>,
    mlp1: SharedMlp,
    feature_transform: Option<TNet>,
    mlp2: SharedMlp,
    vlad: NetVlad,
}

/// The configurations this network registers.
pub const CONFIGS: &[BackboneEntry] = &[
    BackboneEntry {
        name: "pointnetvlad",
        description: "PointNetVLAD as published: 4096 points, 64-64-64-128-1024, 64 clusters",
        points: 4096,
        build: |d| PointNetVladConfig::paper().init(d).into(),
    },
    BackboneEntry {
        name: "pointnetvlad-small",
        description: "demo-size PointNetVLAD: 1024 points, 16-16-16-32-256, 16 clusters",
        points: 1024,
        build: |d| PointNetVladConfig::small().init(d).into(),
    },
];

impl Network for PointNetVlad {
    /// The input seam: a prompt [B, N, 3] is added to the transformed points before the first
    /// point convolution.
    fn forward_with_prompt(&self, clouds: Tensor<3>, prompt: Option<Tensor<3>>) -> Tensor<2> {
        let x = transform(&self.input_transform, clouds.swap_dims(1, 2)); // [B, 3, N]
        let x = match prompt {
            Some(p) => x + p.swap_dims(1, 2),
            None => x,
        };
        let x = self.mlp1.forward(x); // [B, 64, N]
        let x = transform(&self.feature_transform, x); // [B, 64, N]
        let x = self.mlp2.forward(x); // [B, 1024, N]
        self.vlad.forward(x) // [B, 256]
    }

    fn prompt_width(&self) -> Option<usize> {
        Some(3)
    }
}

/// `Tᵀ · x` with the transform the T-Net predicts from x, or x itself without a T-Net.
fn transform(tnet: &Option<TNet>, x: Tensor<3>) -> Tensor<3> {
    match tnet {
        Some(tnet) => tnet.forward(x.clone()).swap_dims(1, 2).matmul(x),
        None => x,
    }
}
