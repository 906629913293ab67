//! The asymmetric contrastive loss of CCL (REFERENCE §4): InfoNCE of each query against its
//! one positive key and negatives drawn from the feature pool.
//!
//! Negatives are given as a mask over the pool rather than gathered, so the same function
//! serves K sampled negatives, "every valid row", and the reference vectors' explicit lists.

use burn::tensor::activation::log_softmax;
use burn::tensor::{Bool, Tensor};

/// Mean over queries of −log( e^{q·k⁺/τ} / (e^{q·k⁺/τ} + Σ_{n drawn} e^{q·n/τ}) ).
///
/// `q`, `k_pos`: [B, D] unit rows; `pool`: [P, D] unit rows (constants); `drawn`: [B, P], true
/// where pool row p is one of query b's negatives.
pub fn info_nce(
    q: Tensor<2>,
    k_pos: Tensor<2>,
    pool: Tensor<2>,
    drawn: Tensor<2, Bool>,
    temperature: f32,
) -> Tensor<1> {
    let positive = (q.clone() * k_pos).sum_dim(1); // [B, 1]
    let negative = q
        .matmul(pool.transpose()) // [B, P]
        .mask_fill(drawn.bool_not(), -1e9 * temperature);
    let logits = Tensor::cat(vec![positive, negative], 1) / temperature; // [B, 1 + P]
    let b = logits.dims()[0];
    let log_p = log_softmax(logits, 1).slice([0..b, 0..1]); // [B, 1]
    log_p.sum().neg().reshape([1]) / b as f32
}
