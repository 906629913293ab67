//! Scaling to unit L2 norm, shared by the networks' heads (NetVLAD, LoGG3D-Net's unit
//! descriptor) and the contrastive objectives. A plain composition, not a fused operation: one
//! definition keeps their zero-row behaviour the same.

use burn::tensor::Tensor;

/// `x` scaled to unit L2 norm along `dim`. The squared norm is clamped at 1e-24 before the
/// root, so an all-zero slice stays zero and its gradient stays finite (a root of zero would
/// give an infinite derivative).
pub fn l2_normalize<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    let norm = x
        .clone()
        .powi_scalar(2)
        .sum_dim(dim)
        .clamp_min(1e-24)
        .sqrt();
    x / norm
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::flex_op::test_tensors::vector;
    use burn::tensor::{Device, TensorData};

    #[test]
    fn rows_become_unit_and_zero_rows_stay_zero_with_finite_gradients() {
        let device = Device::flex().autodiff();
        let data = TensorData::new(vec![3.0f32, 4.0, 0.0, 0.0], [2, 2]);
        let x = Tensor::<2>::from_data(data, &device).require_grad();
        let y = l2_normalize(x.clone(), 1);
        assert_eq!(vector(y.clone().inner()), vec![0.6, 0.8, 0.0, 0.0]);
        let weights = Tensor::<2>::from_data(
            TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0], [2, 2]),
            &device,
        );
        let grads = (y * weights).sum().backward();
        let g = vector(x.grad(&grads).unwrap());
        // d/dx of w·x/|x| at (3, 4) with w = (1, 2): (w − (w·u)u)/|x| = (−0.064, 0.048).
        let expected = [-0.064, 0.048];
        for (got, want) in g[..2].iter().zip(expected) {
            assert!((got - want).abs() < 1e-6, "{g:?}");
        }
        // At the zero row the clamped norm is a constant, 1e-12: the gradient is w / 1e-12.
        assert!(g[2..].iter().all(|v| v.is_finite()), "{g:?}");
    }

    #[test]
    fn columns_normalise_along_dim_zero() {
        let device = Device::flex();
        let x = Tensor::<2>::from_data(
            TensorData::new(vec![3.0f32, 0.0, 4.0, 2.0], [2, 2]),
            &device,
        );
        assert_eq!(vector(l2_normalize(x, 0)), vec![0.6, 0.0, 0.8, 1.0]);
    }
}
