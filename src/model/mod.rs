//! Backbones (a batch of clouds in, a 256-d descriptor out), the projection head, and the
//! registry that finds a backbone by name.
//!
//! Adding a backbone is one file with a `#[derive(Module)]` struct that has
//! `forward(&self, clouds: Tensor<3>) -> Tensor<2>`, one variant in [`backbones!`] and one row
//! in [`REGISTRY`]. Everything else (training, experiments, bench, summary) finds it by name.

pub mod checkpoint;
pub mod encoder;
pub mod head;
pub mod netvlad;
pub mod pointnet;
pub mod pointnetvlad;
pub mod summary;

use crate::error::{Error, Result};
use burn::module::Module;
use burn::tensor::{Device, Tensor};

/// Declares the [`Backbone`] enum and its dispatch from `Variant(Type)` pairs.
macro_rules! backbones {
    ($($variant:ident($ty:ty)),* $(,)?) => {
        /// Any registered backbone.
        #[derive(Module, Debug)]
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
        }
    };
}

backbones! {
    PointNetVlad(pointnetvlad::PointNetVlad),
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
