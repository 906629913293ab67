//! Batch-hard triplet loss (REFERENCE §5), the objective of fine-tuning and InCloud.
//!
//! Euclidean distances between unnormalised descriptors; per anchor the farthest positive and
//! the nearest negative in the batch; anchors lacking either are skipped; with `swap` the
//! negative distance is min(d(a, n), d(p, n)); the loss is the mean over the triplets whose
//! hinge is non-zero (0 when none is).

use burn::tensor::{Bool, Device, Int, Tensor, TensorData};

/// Pairwise Euclidean distances [B, B].
pub fn pairwise_distances(x: Tensor<2>) -> Tensor<2> {
    let sq = x.clone().powi_scalar(2).sum_dim(1); // [B, 1]
    let gram = x.clone().matmul(x.transpose()); // [B, B]
    (sq.clone() + sq.transpose() - gram * 2.0)
        .clamp_min(1e-12)
        .sqrt()
}

/// What the loss saw, for logging and tests.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TripletStats {
    pub anchors_used: usize,
    pub non_zero: usize,
}

/// A row-major boolean mask of `shape` as a tensor.
pub fn mask_tensor(mask: &[bool], shape: [usize; 2], device: &Device) -> Tensor<2, Bool> {
    Tensor::<2, Int>::from_data(
        TensorData::new(mask.iter().map(|&m| m as i32).collect::<Vec<_>>(), shape),
        device,
    )
    .equal_elem(1)
}

/// The loss over embeddings [B, D] with row-major [B, B] positive / negative masks.
pub fn batch_hard_triplet(
    embeddings: Tensor<2>,
    positive: &[bool],
    negative: &[bool],
    margin: f32,
    swap: bool,
) -> (Tensor<1>, TripletStats) {
    let device = embeddings.device();
    let n = embeddings.dims()[0];
    let dist = pairwise_distances(embeddings); // [B, B]
    let pos = mask_tensor(positive, [n, n], &device);
    let neg = mask_tensor(negative, [n, n], &device);
    // Hardest positive: largest distance among positives (others pushed below zero).
    let (d_ap, idx_p) = dist
        .clone()
        .mask_fill(pos.bool_not(), -1.0)
        .max_dim_with_indices(1); // [B, 1]
                                  // Hardest negative: smallest distance among negatives (others pushed far away).
    let (d_an, idx_n) = dist
        .clone()
        .mask_fill(neg.bool_not(), 1e9)
        .min_dim_with_indices(1); // [B, 1]
    let d_an = if swap {
        // d(p, n) for each anchor's hardest positive p and hardest negative n.
        let d_pn = dist.select(0, idx_p.reshape([n])).gather(1, idx_n); // [B, 1]
        d_an.clone().min_pair(d_pn)
    } else {
        d_an
    };
    let has_pos: Vec<bool> = (0..n)
        .map(|i| positive[i * n..(i + 1) * n].iter().any(|&b| b))
        .collect();
    let has_neg: Vec<bool> = (0..n)
        .map(|i| negative[i * n..(i + 1) * n].iter().any(|&b| b))
        .collect();
    let used: Vec<f32> = (0..n)
        .map(|i| (has_pos[i] && has_neg[i]) as u8 as f32)
        .collect();
    let anchors_used = used.iter().filter(|&&u| u > 0.0).count();
    let used = Tensor::<2>::from_data(TensorData::new(used, [n, 1]), &device);
    let hinge = (d_ap - d_an + margin).clamp_min(0.0) * used; // [B, 1]
    let non_zero = hinge
        .clone()
        .greater_elem(0.0)
        .int()
        .sum()
        .into_scalar::<i64>() as usize;
    let loss = hinge.sum() / (non_zero.max(1) as f32);
    (
        loss.reshape([1]),
        TripletStats {
            anchors_used,
            non_zero,
        },
    )
}
