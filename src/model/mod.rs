//! Backbones (a batch of clouds in, a 256-d descriptor out), the projection head, and the
//! registry that finds a backbone by name.
//!
//! Adding a backbone is one file, with a `#[derive(Module)]` struct implementing [`Network`]
//! and its `CONFIGS` (the names it registers), and one line in [`backbones!`]. Everything else
//! (training, experiments, bench, summary) finds it by name.

pub mod basic_block;
pub mod checkpoint;
pub mod encoder;
pub mod head;
pub mod input;
pub mod kernel_order;
pub mod netvlad;
pub mod pointnet;
pub mod prompt;
pub mod summary;
pub mod weights;

use crate::error::{Error, Result};
use burn::module::Module;
use burn::tensor::{Device, Tensor};

/// What a network file implements to be a backbone: clouds [B, N, 3] in, 256-d descriptors
/// out, and whether a prompt has a seam to enter (LifelongPR's), and whether it is sparse.
pub trait Network {
    /// Clouds [B, N, 3] → descriptors [B, 256].
    fn forward(&self, clouds: Tensor<3>) -> Tensor<2> {
        self.forward_with_prompt(clouds, None)
    }

    /// [`Network::forward`] with a prompt [B, N, `prompt_width`] added at the input seam.
    fn forward_with_prompt(&self, clouds: Tensor<3>, prompt: Option<Tensor<3>>) -> Tensor<2>;

    /// Values per point a prompt adds at the seam; `None` registers no seam (a prompted
    /// variant on the backbone is then refused).
    fn prompt_width(&self) -> Option<usize>;

    /// The voxel size of a sparse-convolution backbone (normalised units).
    fn voxel(&self) -> Option<f32> {
        None
    }
}

/// Declares the backbones: each `module::Type` line is a network file whose `Type`
/// implements [`Network`] and whose `CONFIGS` are its registered configurations. The enum
/// [`Backbone`], its dispatch and [`REGISTRY`] follow from the list.
macro_rules! backbones {
    ($($module:ident :: $ty:ident),* $(,)?) => {
        $(pub mod $module;)*

        /// Any registered backbone. One is held per model, so the size of the largest
        /// variant does not matter.
        #[derive(Module, Debug)]
        #[allow(clippy::large_enum_variant)]
        pub enum Backbone {
            $($ty($module::$ty)),*
        }

        $(impl From<$module::$ty> for Backbone {
            fn from(m: $module::$ty) -> Backbone {
                Backbone::$ty(m)
            }
        })*

        impl Network for Backbone {
            fn forward(&self, clouds: Tensor<3>) -> Tensor<2> {
                match self {
                    $(Backbone::$ty(m) => m.forward(clouds)),*
                }
            }

            fn forward_with_prompt(&self, clouds: Tensor<3>, prompt: Option<Tensor<3>>) -> Tensor<2> {
                match self {
                    $(Backbone::$ty(m) => m.forward_with_prompt(clouds, prompt)),*
                }
            }

            fn prompt_width(&self) -> Option<usize> {
                match self {
                    $(Backbone::$ty(m) => m.prompt_width()),*
                }
            }

            fn voxel(&self) -> Option<f32> {
                match self {
                    $(Backbone::$ty(m) => m.voxel()),*
                }
            }
        }

        /// Every registered configuration, by name: each network file's `CONFIGS`, in the
        /// order of [`backbones!`].
        pub static REGISTRY: std::sync::LazyLock<Vec<&'static BackboneEntry>> =
            std::sync::LazyLock::new(|| {
                let mut all = vec![];
                $(all.extend($module::CONFIGS.iter());)*
                all
            });
    };
}

backbones! {
    pointnetvlad::PointNetVlad,
    minkloc3d::MinkLoc3d,
    logg3d::LoGG3d,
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

/// Looks a backbone up by name; the error lists what exists.
pub fn backbone(name: &str) -> Result<&'static BackboneEntry> {
    REGISTRY
        .iter()
        .copied()
        .find(|e| e.name == name)
        .ok_or_else(|| {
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
