//! NetVLAD's aggregation product, [B, D, N] × [B, K, N] → [B, D, K]: for every cloud and
//! cluster, the sum of the cloud's local features weighted by their soft assignment to the
//! cluster, as one flex operation, forward and backward.
//!
//! Composed from Burn's ops it is `x.matmul(assign.swap_dims(1, 2))`, whose backward copies
//! the transposed views into fresh tensors first. Here all three products read the transposes
//! in place through [`super::flex_op::gemm`], one cloud per task. Other backends and dtypes take the
//! composition; both give the same numbers (tests below).

use super::flex_op::{self, clouds, contiguous, owned, products_per_cloud, values, Matrix};
use crate::profile;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Flex, TensorMetadata};
use burn::tensor::{Shape, Tensor};

/// The operation's name in `ccl bench --profile`.
const NAME: &str = "NetVLAD weighted sums";

/// Σ_n x[b, :, n] · weights[b, k, n] for every cloud b and cluster k: x [B, D, N],
/// weights [B, K, N] → [B, D, K].
pub fn weighted_sums(x: Tensor<3>, weights: Tensor<3>) -> Tensor<3> {
    profile::operation(NAME, || {
        let ([b, d, n], [_, k, _]) = (x.dims(), weights.dims());
        profile::product(b * d, n, k);
        if flex_op::serves(&x) {
            Tensor::from_dispatch(<burn::backend::Dispatch as WeightedSumOps>::weighted_sums(
                x.into_dispatch(),
                weights.into_dispatch(),
            ))
        } else {
            composed(x, weights)
        }
    })
}

/// [`weighted_sums`] from Burn's tensor ops, on any backend.
fn composed(x: Tensor<3>, weights: Tensor<3>) -> Tensor<3> {
    x.matmul(weights.swap_dims(1, 2))
}

/// The fused operation. Only flex implements it (and autodiff over flex); [`weighted_sums`]
/// sends every other backend through the composition.
#[backend_extension(Flex, Autodiff)]
pub trait WeightedSumOps: Backend {
    /// The sums [B, D, K].
    fn weighted_sums(x: FloatTensor<Self>, weights: FloatTensor<Self>) -> FloatTensor<Self>;

    /// The gradient of x, [B, D, N], from the sums' `grad`.
    fn weighted_sums_x_grad(
        weights: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self>;

    /// The gradient of the weights, [B, K, N], from the sums' `grad`.
    fn weighted_sums_weights_grad(
        x: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
}

/// For every cloud, `out_b = lhs · rhs` ([m, k] · [k, n]) into a fresh [B, m, n] buffer, the two
/// matrices read by `product` from the cloud's slices of `a` and `c` (`a_len`, `c_len` values
/// each).
fn per_cloud(
    (a, a_len): (&[f32], usize),
    (c, c_len): (&[f32], usize),
    dims: (usize, usize, usize),
    product: impl for<'s> Fn(&'s [f32], &'s [f32]) -> (Matrix<'s>, Matrix<'s>) + Sync,
) -> Vec<f32> {
    products_per_cloud(a.len() / a_len, dims, |b| {
        product(
            &a[b * a_len..(b + 1) * a_len],
            &c[b * c_len..(b + 1) * c_len],
        )
    })
}

impl WeightedSumOps for Flex {
    fn weighted_sums(x: FlexTensor, weights: FlexTensor) -> FlexTensor {
        let (x, w) = (contiguous(x), contiguous(weights));
        let ([b, d, n], k) = (clouds(&x), clouds(&w)[1]);
        // sums_b [D, K] = x_b [D, N] · w_bᵀ [N, K].
        let sums = per_cloud(
            (values(&x), d * n),
            (values(&w), k * n),
            (d, n, k),
            |x, w| (Matrix::row_major(x, n), Matrix::row_major(w, n).t()),
        );
        owned(sums, Shape::new([b, d, k]))
    }

    fn weighted_sums_x_grad(weights: FlexTensor, grad: FlexTensor) -> FlexTensor {
        let (w, g) = (contiguous(weights), contiguous(grad));
        let ([b, k, n], d) = (clouds(&w), clouds(&g)[1]);
        // dx_b [D, N] = g_b [D, K] · w_b [K, N].
        let dx = per_cloud(
            (values(&g), d * k),
            (values(&w), k * n),
            (d, k, n),
            |g, w| (Matrix::row_major(g, k), Matrix::row_major(w, n)),
        );
        owned(dx, Shape::new([b, d, n]))
    }

    fn weighted_sums_weights_grad(x: FlexTensor, grad: FlexTensor) -> FlexTensor {
        let (x, g) = (contiguous(x), contiguous(grad));
        let ([b, d, n], k) = (clouds(&x), clouds(&g)[2]);
        // dw_b [K, N] = g_bᵀ [K, D] · x_b [D, N].
        let dw = per_cloud(
            (values(&g), d * k),
            (values(&x), d * n),
            (k, d, n),
            |g, x| (Matrix::row_major(g, k).t(), Matrix::row_major(x, n)),
        );
        owned(dw, Shape::new([b, k, n]))
    }
}

#[derive(Debug)]
struct WeightedSumBackward;

impl<B: WeightedSumOps> Backward<B, 2> for WeightedSumBackward {
    /// x, weights.
    type State = (FloatTensor<B>, FloatTensor<B>);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        profile::operation(NAME, || {
            let [node_x, node_weights] = ops.parents;
            let grad = grads.consume::<B>(&ops.node);
            let (x, weights) = ops.state;
            let ([b, d, n], [_, k, _]) = (x.shape().dims(), weights.shape().dims());
            if let Some(node) = node_weights {
                profile::product(b * k, d, n);
                grads.register::<B>(node.id, B::weighted_sums_weights_grad(x, grad.clone()));
            }
            if let Some(node) = node_x {
                profile::product(b * d, k, n);
                grads.register::<B>(node.id, B::weighted_sums_x_grad(weights, grad));
            }
        })
    }
}

impl<B: WeightedSumOps, C: CheckpointStrategy> WeightedSumOps for Autodiff<B, C> {
    fn weighted_sums(x: FloatTensor<Self>, weights: FloatTensor<Self>) -> FloatTensor<Self> {
        let (px, pw) = (x.primitive().clone(), weights.primitive().clone());
        let out = B::weighted_sums(px.clone(), pw.clone());
        match WeightedSumBackward
            .prepare::<C>([x.node(), weights.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish((px, pw), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn weighted_sums_x_grad(
        _weights: FloatTensor<Self>,
        _grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        unreachable!("the backward of the fused weighted sums is not differentiated again")
    }

    fn weighted_sums_weights_grad(
        _x: FloatTensor<Self>,
        _grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        unreachable!("the backward of the fused weighted sums is not differentiated again")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::flex_op::test_tensors::{
        assert_all_fused_equal, assert_fused_equals_composed, random, vector,
    };
    use burn::tensor::Device;

    /// Output and the gradients of x and the weights of Σ sums(x, w) · r.
    fn run([b, d, k, n]: [usize; 4], fuse: bool) -> [Vec<f32>; 3] {
        let device = Device::flex().autodiff();
        let x = random([b, d, n], 1, &device).require_grad();
        let w = random([b, k, n], 2, &device).require_grad();
        let out = if fuse {
            weighted_sums(x.clone(), w.clone())
        } else {
            composed(x.clone(), w.clone())
        };
        let grads = (out.clone() * random([b, d, k], 3, &device))
            .sum()
            .backward();
        [
            vector(out.inner()),
            vector(x.grad(&grads).unwrap()),
            vector(w.grad(&grads).unwrap()),
        ]
    }

    #[test]
    fn fused_weighted_sums_equal_the_composition_forward_and_backward() {
        for shape in [[3, 5, 7, 37], [1, 16, 3, 1000], [4, 64, 16, 129]] {
            let (fused, composed) = (run(shape, true), run(shape, false));
            let names = ["output", "x grad", "weights grad"];
            assert_all_fused_equal(&names, &fused, &composed, &format!("{shape:?}"));
        }
    }

    #[test]
    fn untracked_weights_still_pass_the_gradient_of_x() {
        let device = Device::flex().autodiff();
        let x = random([2, 3, 11], 1, &device).require_grad();
        let w = random([2, 4, 11], 2, &device);
        let fused = weighted_sums(x.clone(), w.clone()).sum().backward();
        let plain = composed(x.clone(), w).sum().backward();
        let (a, b) = (
            vector(x.grad(&fused).unwrap()),
            vector(x.grad(&plain).unwrap()),
        );
        assert_fused_equals_composed(&a, &b, "x grad");
    }
}
