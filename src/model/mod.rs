//! Backbones (a batch of clouds in, a 256-d descriptor out), the projection head, and the
//! registry that finds a backbone by name.
//!
//! Adding a backbone is one file with a `#[derive(Module)]` struct that has
//! `forward(&self, clouds: Tensor<3>) -> Tensor<2>`, one variant in [`backbones!`] and one row
//! in [`REGISTRY`]. Everything else (training, experiments, bench, summary) finds it by name.

pub mod basic_block;
pub mod checkpoint;
pub mod encoder;
pub mod head;
pub mod input;
pub mod logg3d;
pub mod minkloc3d;
pub mod netvlad;
pub mod pointnet;
pub mod pointnetvlad;
pub mod prompt;
pub mod summary;

use crate::error::{Error, Result};
use burn::module::Module;
use burn::tensor::{Device, Tensor};

/// Declares the [`Backbone`] enum and its dispatch from `Variant(Type)` pairs.
macro_rules! backbones {
    ($($variant:ident($ty:ty)),* $(,)?) => {
        /// Any registered backbone. One is held per model, so the size of the largest
        /// variant does not matter.
        #[derive(Module, Debug)]
        #[allow(clippy::large_enum_variant)]
        pub enum Backbone {
            $($variant($ty)),*
        }

        impl Backbone {
            /// Clouds [B, N, 3] → descriptors [B, 256].
            pub fn forward(&self, clouds: Tensor<3>) -> Tensor<2> {
                match self {
                    $(Backbone::$variant(m) => m.forward(clouds)),*
                }
            }

            /// [`Backbone::forward`] with a prompt [B, N, `prompt_width`] added at the
            /// backbone's input seam.
            pub fn forward_with_prompt(&self, clouds: Tensor<3>, prompt: Option<Tensor<3>>) -> Tensor<2> {
                match self {
                    $(Backbone::$variant(m) => m.forward_with_prompt(clouds, prompt)),*
                }
            }
        }
    };
}

backbones! {
    PointNetVlad(pointnetvlad::PointNetVlad),
    MinkLoc3d(minkloc3d::MinkLoc3d),
    LoGG3d(logg3d::LoGG3d),
}

impl Backbone {
    /// The values per point a prompt adds at the backbone's input seam; None for a backbone
    /// that has registered no seam (a prompt on it is refused). A new backbone with a seam
    /// implements `forward_with_prompt` and says its width here.
    pub fn prompt_width(&self) -> Option<usize> {
        match self {
            Backbone::PointNetVlad(_) => Some(3),
            Backbone::MinkLoc3d(_) | Backbone::LoGG3d(_) => Some(1),
        }
    }

    /// The voxel size of a sparse-convolution backbone (normalised units), None for point
    /// backbones.
    pub fn voxel(&self) -> Option<f32> {
        match self {
            Backbone::PointNetVlad(_) => None,
            Backbone::MinkLoc3d(m) => Some(m.voxel),
            Backbone::LoGG3d(m) => Some(m.voxel),
        }
    }
}

/// What evaluation describes clouds with: a backbone, or an [`encoder::Encoder`] whose prompt
/// enters its backbone's seam.
pub trait Descriptor {
    /// Clouds [B, N, 3] → descriptors [B, 256].
    fn describe(&self, clouds: Tensor<3>) -> Tensor<2>;
}

impl Descriptor for Backbone {
    fn describe(&self, clouds: Tensor<3>) -> Tensor<2> {
        self.forward(clouds)
    }
}

/// Width of every backbone's descriptor.
pub const DESCRIPTOR_DIM: usize = 256;

/// A named backbone configuration.
pub struct BackboneEntry {
    pub name: &'static str,
    pub description: &'static str,
    /// Points per cloud the backbone is fed.
    pub points: usize,
    pub build: fn(&Device) -> Backbone,
}

pub const REGISTRY: &[BackboneEntry] = &[
    BackboneEntry {
        name: "pointnetvlad",
        description: "PointNetVLAD as published: 4096 points, 64-64-64-128-1024, 64 clusters",
        points: 4096,
        build: |d| Backbone::PointNetVlad(pointnetvlad::PointNetVladConfig::paper().init(d)),
    },
    BackboneEntry {
        name: "pointnetvlad-small",
        description: "demo-size PointNetVLAD: 1024 points, 16-16-16-32-256, 16 clusters",
        points: 1024,
        build: |d| Backbone::PointNetVlad(pointnetvlad::PointNetVladConfig::small().init(d)),
    },
    BackboneEntry {
        name: "minkloc3d",
        description: "MinkLoc3D as published: voxels of 0.01, conv0 5³, widths 32-64-64, one top-down step, GeM",
        points: 4096,
        build: |d| Backbone::MinkLoc3d(minkloc3d::MinkLoc3dConfig::paper().init(d)),
    },
    BackboneEntry {
        name: "minkloc3d-small",
        description: "demo-size MinkLoc3D: 1024 points in voxels of 0.02 (the published density per voxel), the same network",
        points: 1024,
        build: |d| Backbone::MinkLoc3d(minkloc3d::MinkLoc3dConfig::demo().init(d)),
    },
    BackboneEntry {
        name: "logg3d",
        description: "LoGG3D-Net as CCL uses it: sparse U-Net, widths ×0.64, per-point head, global max pool",
        points: 4096,
        build: |d| Backbone::LoGG3d(logg3d::LoGG3dConfig::ccl().init(d)),
    },
    BackboneEntry {
        name: "logg3d-small",
        description: "demo-size LoGG3D-Net: 1024 points in voxels of 0.02, the same network",
        points: 1024,
        build: |d| Backbone::LoGG3d(logg3d::LoGG3dConfig::demo().init(d)),
    },
];

/// Looks a backbone up by name; the error lists what exists.
pub fn backbone(name: &str) -> Result<&'static BackboneEntry> {
    REGISTRY.iter().find(|e| e.name == name).ok_or_else(|| {
        Error::Invalid(format!(
            "unknown backbone `{name}` (registered: {})",
            REGISTRY
                .iter()
                .map(|e| e.name)
                .collect::<Vec<_>>()
                .join(", ")
        ))
    })
}
