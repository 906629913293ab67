//! The operations the networks are built from, where Burn's compositions cost too much: each
//! file is one operation, its forward and backward as a flex backend extension, and the test
//! that holds it to Burn's composition, which every other backend runs. `sparse/` is the sparse
//! voxel convolution (coordinates, kernel maps, convolutions, per-cloud pooling) the sparse
//! backbones use; `l2_normalize` is a plain composition that networks and objectives share, and
//! `log2_exp2` the vectorised logarithm and exponential that fused operations call.

pub mod attention;
pub mod channel_softmax;
pub mod conv_norm;
pub mod conv_norm_max;
pub mod flex_op;
pub mod l2_normalize;
pub mod log2_exp2;
pub mod norm;
pub mod point_max;
pub mod pointwise;
pub mod sparse;
pub mod weighted_sum;
