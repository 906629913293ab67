//! The maximum of every channel over a cloud's points, [B, C, N] → [B, C] (the T-Nets'
//! max-pool), as one flex operation, forward and backward.
//!
//! Burn's `max_dim` backward scatters the gradient into a zeroed tensor and copies it once
//! more. Here the forward keeps each maximum's index (the first point that holds it) and the
//! backward writes the gradient in one pass over a fresh buffer. Other backends and dtypes take
//! Burn's `max_dim`; both give the same numbers (tests below).

use super::flex_op::{self, clouds, constant_rows, contiguous, dims, fresh_values, owned, values};
use crate::profile;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, AutodiffBackend, Backend, Flex, TensorMetadata};
use burn::tensor::{Shape, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// The operation's name in `ccl bench --profile`.
const NAME: &str = "max over points";

/// Each channel's maximum over the points: x [B, C, N] → [B, C].
pub fn max_over_points(x: Tensor<3>) -> Tensor<2> {
    profile::operation(NAME, || {
        if flex_op::serves(&x) {
            let (out, _winners) =
                <burn::backend::Dispatch as PointMaxOps>::point_max(x.into_dispatch());
            Tensor::from_dispatch(out)
        } else {
            composed(x)
        }
    })
}

/// [`max_over_points`] from Burn's tensor ops, on any backend.
fn composed(x: Tensor<3>) -> Tensor<2> {
    let [b, c, _] = x.dims();
    x.max_dim(2).reshape([b, c])
}

/// The fused operation. Only flex implements it (and autodiff over flex).
#[backend_extension(Flex, Autodiff)]
pub trait PointMaxOps: Backend {
    /// The maxima [B, C] of a non-empty x [B, C, N] ([`max_over_points`] sends only those),
    /// and the point that holds each, [B, C] (an f32 index, exact for clouds of up to 2²⁴
    /// points).
    fn point_max(x: FloatTensor<Self>) -> (FloatTensor<Self>, FloatTensor<Self>);

    /// The gradient of x, [B, C, `points`], from the maxima's `winners` and `grad`.
    fn point_max_backward(
        winners: FloatTensor<Self>,
        points: usize,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
}

/// The largest value of a row (NaN never wins), in 16 lanes so that the loop vectorises.
pub fn row_max(row: &[f32]) -> f32 {
    const LANES: usize = 16;
    let mut lanes = [f32::NEG_INFINITY; LANES];
    let chunks = row.chunks_exact(LANES);
    let tail = chunks.remainder();
    for chunk in chunks {
        for (m, &v) in lanes.iter_mut().zip(chunk) {
            if v > *m {
                *m = v;
            }
        }
    }
    lanes
        .iter()
        .chain(tail)
        .fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m })
}

impl PointMaxOps for Flex {
    fn point_max(x: FlexTensor) -> (FlexTensor, FlexTensor) {
        let x = contiguous(x);
        let [b, c, n] = clouds(&x);
        let (maxima, winners): (Vec<f32>, Vec<f32>) = values(&x)
            .par_chunks(n)
            .map(|row| {
                let max = row_max(row);
                let winner = row.iter().position(|&v| v == max).unwrap_or(0);
                (max, winner as f32)
            })
            .unzip();
        let shape = || Shape::new([b, c]);
        (owned(maxima, shape()), owned(winners, shape()))
    }

    fn point_max_backward(winners: FlexTensor, points: usize, grad: FlexTensor) -> FlexTensor {
        let (winners, grad) = (contiguous(winners), contiguous(grad));
        let (ws, gs) = (values(&winners), values(&grad));
        let [b, c] = dims(&grad)[..] else {
            unreachable!("the maxima over points are [B, C]")
        };
        // Zeros but at each row's winner, one cloud per task (not a serial zeroing pass first).
        let zeros = vec![0.0f32; c];
        let fill = |cloud: usize, rows: &mut [MaybeUninit<f32>]| {
            let rows = constant_rows(rows, &zeros);
            for (r, row) in (cloud * c..).zip(rows.chunks_exact_mut(points)) {
                row[ws[r] as usize] = gs[r];
            }
        };
        // SAFETY: `constant_rows` writes each cloud's whole chunk.
        let x_grad = unsafe { fresh_values(b * c * points, c * points, fill) };
        owned(x_grad, Shape::new([b, c, points]))
    }
}

#[derive(Debug)]
struct PointMaxBackward;

impl<B: PointMaxOps> Backward<B, 1> for PointMaxBackward {
    /// The winners and the number of points.
    type State = (FloatTensor<B>, usize);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        profile::operation(NAME, || {
            let [node_x] = ops.parents;
            let grad = grads.consume::<B>(&ops.node);
            let (winners, points) = ops.state;
            if let Some(node) = node_x {
                grads.register::<B>(node.id, B::point_max_backward(winners, points, grad));
            }
        })
    }
}

impl<B: PointMaxOps, C: CheckpointStrategy> PointMaxOps for Autodiff<B, C> {
    fn point_max(x: FloatTensor<Self>) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let points = x.primitive().shape()[2];
        let (out, winners) = B::point_max(x.primitive().clone());
        let out = match PointMaxBackward
            .prepare::<C>([x.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish((winners.clone(), points), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        };
        (out, <Self as AutodiffBackend>::from_inner(winners))
    }

    fn point_max_backward(
        _winners: FloatTensor<Self>,
        _points: usize,
        _grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        unreachable!("the backward of the fused maximum over points is not differentiated again")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::flex_op::test_tensors::{assert_all_fused_equal, random, vector};
    use burn::tensor::Device;

    fn run([b, c, n]: [usize; 3], fuse: bool) -> Vec<Vec<f32>> {
        let device = Device::flex().autodiff();
        assert!(flex_op::serves(&random([b, c, n], 1, &device)));
        let x = random([b, c, n], 1, &device).require_grad();
        let out = if fuse {
            max_over_points(x.clone())
        } else {
            composed(x.clone())
        };
        let grads = (out.clone() * random([b, c], 2, &device)).sum().backward();
        vec![vector(out.inner()), vector(x.grad(&grads).unwrap())]
    }

    #[test]
    fn fused_maximum_over_points_equals_the_composition_forward_and_backward() {
        for shape in [[3, 5, 37], [2, 16, 1000], [1, 1, 1]] {
            let (fused, composed) = (run(shape, true), run(shape, false));
            let names = ["output", "x grad"];
            assert_all_fused_equal(&names, &fused, &composed, &format!("{shape:?}"));
        }
    }
}
