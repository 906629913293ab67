//! Sparse voxel convolution written with Burn's tensor ops, so it runs (and differentiates) on
//! every backend: coordinates and kernel maps on the CPU, features on the device.

pub mod cloud_pool;
pub mod conv;
pub mod coords;
pub mod fused;
pub mod kernel_map;
pub mod pair_products;
pub mod pool;
pub mod row_parts;
pub mod tensor;

pub use conv::{
    linear_rows, rows_times, sparse_conv, sparse_conv_transpose, SparseConv3d,
    SparseConvTranspose3d,
};
pub use pool::{max_per_cloud, mean_per_cloud, Gem};
pub use tensor::{from_coords, quantize, voxelize, voxelize_prompted, Coord, SparseTensor};
