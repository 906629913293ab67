//! Softmax over the channel axis of [B, C, N] (NetVLAD's soft assignment of every point to the
//! clusters), as one flex operation, forward and backward.
//!
//! Burn's softmax reduces over the middle, strided axis. Here each cloud is C contiguous rows
//! of N: the maxima, sums and the backward's dot products run along the rows, one cloud per
//! task. Other backends and dtypes take Burn's softmax; both give the same numbers (tests
//! below).

use super::flex_op::{self, clouds, contiguous, dims, owned, values};
use crate::profile;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Flex};
use burn::tensor::activation::softmax;
use burn::tensor::{Shape, Tensor};
use rayon::prelude::*;

/// The operation's name in `ccl bench --profile`.
const NAME: &str = "NetVLAD soft-assignment";

/// Softmax of x [B, C, N] over C.
pub fn channel_softmax(x: Tensor<3>) -> Tensor<3> {
    profile::operation(NAME, || {
        if flex_op::serves(&x) {
            Tensor::from_dispatch(
                <burn::backend::Dispatch as ChannelSoftmaxOps>::channel_softmax(x.into_dispatch()),
            )
        } else {
            softmax(x, 1)
        }
    })
}

/// The fused operation. Only flex implements it (and autodiff over flex); [`channel_softmax`]
/// sends every other backend to Burn's softmax.
#[backend_extension(Flex, Autodiff)]
pub trait ChannelSoftmaxOps: Backend {
    /// The softmax [B, C, N].
    fn channel_softmax(x: FloatTensor<Self>) -> FloatTensor<Self>;

    /// The gradient of x from the softmax `output` and its `grad`.
    fn channel_softmax_grad(
        output: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
}

impl ChannelSoftmaxOps for Flex {
    fn channel_softmax(x: FlexTensor) -> FlexTensor {
        let x = contiguous(x);
        let [_, c, n] = clouds(&x);
        let mut out = values(&x).to_vec();
        out.par_chunks_mut(c * n).for_each(|cloud| {
            let mut peak = vec![f32::NEG_INFINITY; n];
            for row in cloud.chunks_exact(n) {
                peak.iter_mut().zip(row).for_each(|(p, &v)| *p = p.max(v));
            }
            let mut total = vec![0.0f32; n];
            for row in cloud.chunks_exact_mut(n) {
                for ((v, &p), t) in row.iter_mut().zip(&peak).zip(&mut total) {
                    *v = (*v - p).exp();
                    *t += *v;
                }
            }
            for row in cloud.chunks_exact_mut(n) {
                row.iter_mut().zip(&total).for_each(|(v, &t)| *v /= t);
            }
        });
        owned(out, Shape::from(dims(&x)))
    }

    fn channel_softmax_grad(output: FlexTensor, grad: FlexTensor) -> FlexTensor {
        let (y, g) = (contiguous(output), contiguous(grad));
        let [_, c, n] = clouds(&y);
        let mut dx = values(&g).to_vec();
        dx.par_chunks_mut(c * n)
            .zip(values(&y).par_chunks(c * n))
            .for_each(|(dx, y)| {
                // dx = y ⊙ (g − Σ_c g ⊙ y), with dx holding g on entry.
                let mut dot = vec![0.0f32; n];
                for (g, y) in dx.chunks_exact(n).zip(y.chunks_exact(n)) {
                    for ((d, &g), &y) in dot.iter_mut().zip(g).zip(y) {
                        *d += g * y;
                    }
                }
                for (g, y) in dx.chunks_exact_mut(n).zip(y.chunks_exact(n)) {
                    for ((g, &y), &d) in g.iter_mut().zip(y).zip(&dot) {
                        *g = y * (*g - d);
                    }
                }
            });
        owned(dx, Shape::from(dims(&g)))
    }
}

#[derive(Debug)]
struct ChannelSoftmaxBackward;

impl<B: ChannelSoftmaxOps> Backward<B, 1> for ChannelSoftmaxBackward {
    /// The softmax's output.
    type State = FloatTensor<B>;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        profile::operation(NAME, || {
            let [node_x] = ops.parents;
            let grad = grads.consume::<B>(&ops.node);
            if let Some(node) = node_x {
                grads.register::<B>(node.id, B::channel_softmax_grad(ops.state, grad));
            }
        })
    }
}

impl<B: ChannelSoftmaxOps, C: CheckpointStrategy> ChannelSoftmaxOps for Autodiff<B, C> {
    fn channel_softmax(x: FloatTensor<Self>) -> FloatTensor<Self> {
        let out = B::channel_softmax(x.primitive().clone());
        match ChannelSoftmaxBackward
            .prepare::<C>([x.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish(out.clone(), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn channel_softmax_grad(
        _output: FloatTensor<Self>,
        _grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        unreachable!("the backward of the fused channel softmax is not differentiated again")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::flex_op::test_tensors::{assert_all_fused_equal, random, vector};
    use burn::tensor::Device;

    /// Output and the gradient of x of Σ softmax(s · x) · r.
    fn run([b, c, n]: [usize; 3], scale: f32, fuse: bool) -> [Vec<f32>; 2] {
        let device = Device::flex().autodiff();
        let x = (random([b, c, n], 1, &device) * scale)
            .detach()
            .require_grad();
        let out = if fuse {
            channel_softmax(x.clone())
        } else {
            softmax(x.clone(), 1)
        };
        let grads = (out.clone() * random([b, c, n], 2, &device))
            .sum()
            .backward();
        [vector(out.inner()), vector(x.grad(&grads).unwrap())]
    }

    #[test]
    fn fused_channel_softmax_equals_burns_forward_and_backward() {
        // Scale 60: logits far apart, where the maximum's shift keeps exp() finite.
        for (shape, scale) in [
            ([3, 5, 37], 1.0),
            ([2, 16, 1000], 4.0),
            ([1, 64, 129], 60.0),
        ] {
            let (fused, composed) = (run(shape, scale, true), run(shape, scale, false));
            let what = format!("{shape:?} × {scale}");
            assert_all_fused_equal(&["output", "x grad"], &fused, &composed, &what);
        }
    }

    #[test]
    fn every_points_assignment_sums_to_one() {
        let device = Device::flex();
        let y = vector(channel_softmax(random([2, 7, 33], 3, &device) * 30.0));
        for cloud in y.chunks_exact(7 * 33) {
            for p in 0..33 {
                let total: f32 = (0..7).map(|c| cloud[c * 33 + p]).sum();
                assert!((total - 1.0).abs() < 1e-5, "point {p}: {total}");
            }
        }
    }
}
