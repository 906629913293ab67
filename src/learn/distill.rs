//! The teacher terms: CCL's distribution-based KD (REFERENCE §4) and InCloud's structure-aware
//! KD (REFERENCE §5). Both compare the student's features of a batch with those a frozen
//! teacher gives the same clouds; the teacher's side enters as constants.

use super::config::Diagonal;
use crate::ops::l2_normalize::l2_normalize;
use burn::tensor::activation::log_softmax;
use burn::tensor::{Bool, Device, Int, Tensor};

/// [n, n], true on the diagonal.
fn eye_mask(n: usize, device: &Device) -> Tensor<2, Bool> {
    let i = Tensor::<1, Int>::arange(0..n as i64, device);
    i.clone()
        .reshape([n, 1])
        .equal(i.reshape([1, n]).expand([n, n]))
}

/// Row-wise log-softmax of the similarity distribution Z Zᵀ / τ.
fn similarity_log_p(z: Tensor<2>, temperature: f32, diagonal: Diagonal) -> Tensor<2> {
    let n = z.dims()[0];
    let device = z.device();
    let logits = z.clone().matmul(z.transpose()) / temperature; // [n, n]
    let eye = eye_mask(n, &device);
    let logits = match diagonal {
        Diagonal::Exclude => logits.mask_fill(eye, -1e9),
        Diagonal::Zero => logits.mask_fill(eye, 0.0),
    };
    log_softmax(logits, 1)
}

/// KL(softmax(B_t) ‖ softmax(B_s)) summed over entries and divided by the rows ("batchmean"),
/// with B = Z Zᵀ / τ' of L2-normalised features `z_student`, `z_teacher`: [n, D].
pub fn distribution_kd(
    z_student: Tensor<2>,
    z_teacher: Tensor<2>,
    temperature: f32,
    diagonal: Diagonal,
) -> Tensor<1> {
    let n = z_student.dims()[0];
    let log_s = similarity_log_p(l2_normalize(z_student, 1), temperature, diagonal);
    let log_t = similarity_log_p(l2_normalize(z_teacher, 1), temperature, diagonal);
    // An excluded diagonal has p_t = 0 exactly (its log is finite), so it adds nothing.
    let kl = log_t.clone().exp() * (log_t - log_s); // [n, n]
    kl.sum().reshape([1]) / n as f32
}

/// Unit vectors e_j − e_i for every (i, j): [n, n, D], zero where e_j = e_i.
fn unit_differences(e: Tensor<2>) -> Tensor<3> {
    let [n, d] = e.dims();
    let diff =
        e.clone().reshape([1, n, d]).expand([n, n, d]) - e.reshape([n, 1, d]).expand([n, n, d]);
    let norm = diff
        .clone()
        .powi_scalar(2)
        .sum_dim(2)
        .clamp_min(1e-24)
        .sqrt(); // [n, n, 1]
    diff / norm
}

/// a_ijk = ⟨unit(e_j − e_i), unit(e_k − e_i)⟩ for all triples: [n, n, n].
fn angles(e: Tensor<2>) -> Tensor<3> {
    let u = unit_differences(e); // [n, n, D]
    u.clone().matmul(u.swap_dims(1, 2))
}

/// InCloud's structure-aware KD on 256-d descriptors [n, D]: mean of
/// max(smoothL1(a_new − a_old) − margin, 0) over the triples where it is positive (0 if none).
pub fn structure_aware_kd(e_new: Tensor<2>, e_old: Tensor<2>, margin: f32) -> Tensor<1> {
    let x = (angles(e_new) - angles(e_old)).abs(); // [n, n, n]
    let quadratic = x.clone().lower_elem(1.0).float();
    let smooth_l1 =
        quadratic.clone() * x.clone().powi_scalar(2) * 0.5 + (quadratic.neg() + 1.0) * (x - 0.5);
    let hinge = (smooth_l1 - margin).clamp_min(0.0);
    let count = hinge.clone().greater_elem(0.0).float().sum().clamp_min(1.0);
    (hinge.sum() / count).reshape([1])
}
