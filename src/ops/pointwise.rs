//! The 1×1 convolution of PointNet-style backbones, [B, C_in, N] → [B, C_out, N], as one flex
//! operation, forward and backward.
//!
//! Composed from Burn's ops it is a broadcast matmul into a freshly zeroed output and one more
//! pass for the bias. Here each cloud's output starts as its bias and takes the product in
//! place, through [`super::flex_op::gemm`]; the backward runs the
//! transposed products per cloud and sums the weight and bias gradients in cloud order, so the
//! result does not depend on how threads split the work. Other backends and dtypes take the
//! composition; both give the same numbers (tests below). Inference takes two variants without
//! a backward, through [`super::conv_norm`]: one that also applies ReLU, one that max-pools
//! each cloud's output over its points, each finishing a cloud's output while it is in cache.

use super::flex_op::{
    self, clouds, constant_rows, contiguous, dims, fresh_values, gemm, owned, products_per_cloud,
    values, Matrix,
};
use super::point_max::row_max;
use crate::profile;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Flex, TensorMetadata};
use burn::tensor::{Shape, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// The operation's name in `ccl bench --profile`.
const NAME: &str = "1×1 convolution";

/// weight · x + bias for every point of every cloud: x [B, C_in, N], weight [C_out, C_in],
/// bias [C_out] → [B, C_out, N].
pub fn pointwise(x: Tensor<3>, weight: Tensor<2>, bias: Tensor<1>) -> Tensor<3> {
    profile::operation(NAME, || {
        count_products(x.dims(), weight.dims());
        if flex_op::serves(&x) {
            Tensor::from_dispatch(<burn::backend::Dispatch as PointwiseOps>::pointwise(
                x.into_dispatch(),
                weight.into_dispatch(),
                bias.into_dispatch(),
            ))
        } else {
            composed(x, weight, bias)
        }
    })
}

/// Counts the work of weight [C_out, C_in] · x [B, C_in, N] for `ccl bench`.
pub(crate) fn count_products([b, cin, n]: [usize; 3], [cout, _]: [usize; 2]) {
    profile::product(b * n, cin, cout);
}

/// [`pointwise`] from Burn's tensor ops, on any backend.
fn composed(x: Tensor<3>, weight: Tensor<2>, bias: Tensor<1>) -> Tensor<3> {
    let [o, _] = weight.dims();
    weight.unsqueeze_dim::<3>(0).matmul(x) + bias.reshape([1, o, 1])
}

/// The fused operation. Only flex implements it (and autodiff over flex); [`pointwise`] sends
/// every other backend through the composition.
#[backend_extension(Flex, Autodiff)]
pub trait PointwiseOps: Backend {
    /// The output [B, C_out, N].
    fn pointwise(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self>;

    /// `relu(weight · x + bias)` when `activate`, else the plain output, for inference: it has
    /// no backward ([`super::conv_norm`] calls it off the autodiff device only).
    fn pointwise_inference(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        activate: bool,
    ) -> FloatTensor<Self>;

    /// Each channel's maximum over the points of `relu(weight · x + bias)`, [B, C_out], for
    /// inference: the output is never written out whole.
    fn pointwise_max_inference(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self>;

    /// The gradient of x, [B, C_in, N], from the output's `grad`.
    fn pointwise_input_grad(
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self>;

    /// The gradients of the weight, [C_out, C_in], and the bias, [C_out].
    fn pointwise_params_grad(
        x: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);
}

impl PointwiseOps for Flex {
    fn pointwise(x: FlexTensor, weight: FlexTensor, bias: FlexTensor) -> FlexTensor {
        affine_per_cloud(x, weight, bias, false)
    }

    fn pointwise_inference(
        x: FlexTensor,
        weight: FlexTensor,
        bias: FlexTensor,
        activate: bool,
    ) -> FlexTensor {
        affine_per_cloud(x, weight, bias, activate)
    }

    fn pointwise_max_inference(x: FlexTensor, weight: FlexTensor, bias: FlexTensor) -> FlexTensor {
        let (x, weight, bias) = (contiguous(x), contiguous(weight), contiguous(bias));
        let ([b, i, n], o) = (clouds(&x), dims(&weight)[0]);
        let (xs, w, bias) = (values(&x), values(&weight), values(&bias));
        let mut maxima = vec![0.0f32; b * o];
        maxima
            .par_chunks_mut(o)
            .enumerate()
            .for_each(|(c, maxima)| {
                // One cloud's output at a time, read back while it is in cache.
                let y = cloud_output((xs, w, bias), (c, o, i, n));
                for (m, row) in maxima.iter_mut().zip(y.chunks_exact(n)) {
                    // The maximum of the rectified row: ReLU keeps the order of its values.
                    *m = row_max(row).max(0.0);
                }
            });
        owned(maxima, Shape::new([b, o]))
    }

    fn pointwise_input_grad(weight: FlexTensor, grad: FlexTensor) -> FlexTensor {
        let (weight, grad) = (contiguous(weight), contiguous(grad));
        let ([b, o, n], i) = (clouds(&grad), dims(&weight)[1]);
        let (w, gs) = (values(&weight), values(&grad));
        let x_grad = products_per_cloud(b, (i, o, n), |c| {
            let g = &gs[c * o * n..(c + 1) * o * n];
            (Matrix::row_major(w, i).t(), Matrix::row_major(g, n))
        });
        owned(x_grad, Shape::new([b, i, n]))
    }

    fn pointwise_params_grad(x: FlexTensor, grad: FlexTensor) -> (FlexTensor, FlexTensor) {
        let (x, grad) = (contiguous(x), contiguous(grad));
        let ([b, i, n], o) = (clouds(&x), dims(&grad)[1]);
        let (xs, gs) = (values(&x), values(&grad));
        // One weight gradient and one bias gradient per cloud, summed in cloud order below.
        let mut per_cloud = vec![0.0; b * o * i];
        let bias_sums: Vec<Vec<f64>> = per_cloud
            .par_chunks_mut(o * i)
            .zip(xs.par_chunks(i * n).zip(gs.par_chunks(o * n)))
            .map(|(dw, (x, g))| {
                let (g_rows, xt) = (Matrix::row_major(g, n), Matrix::row_major(x, n).t());
                gemm(g_rows, xt, dw, (o, n, i), false);
                row_totals(g, n)
            })
            .collect();
        let mut weight_grad = vec![0.0f32; o * i];
        for dw in per_cloud.chunks_exact(o * i) {
            weight_grad.iter_mut().zip(dw).for_each(|(a, &v)| *a += v);
        }
        let bias_grad = (0..o)
            .map(|k| bias_sums.iter().map(|s| s[k]).sum::<f64>() as f32)
            .collect();
        (
            owned(weight_grad, Shape::new([o, i])),
            owned(bias_grad, Shape::new([o])),
        )
    }
}

/// Cloud `c`'s weight · x + bias, [C_out, N], into `y`, which need not be initialised: its
/// rows start as their channel's bias (one pass, not a zeroing pass and a fill) and take the
/// product in place.
fn cloud_affine<'y>(
    (xs, w, bias): (&[f32], &[f32], &[f32]),
    (c, o, i, n): (usize, usize, usize, usize),
    y: &'y mut [MaybeUninit<f32>],
) -> &'y mut [f32] {
    let y = constant_rows(y, bias);
    let x = Matrix::row_major(&xs[c * i * n..(c + 1) * i * n], n);
    gemm(Matrix::row_major(w, i), x, y, (o, i, n), true);
    y
}

/// Cloud `c`'s weight · x + bias, [C_out, N], in a buffer of its own (for operations that
/// reduce it while it is in cache and never write it out).
pub(super) fn cloud_output(
    xs_w_bias: (&[f32], &[f32], &[f32]),
    (c, o, i, n): (usize, usize, usize, usize),
) -> Vec<f32> {
    let mut y = Vec::with_capacity(o * n);
    cloud_affine(
        xs_w_bias,
        (c, o, i, n),
        &mut y.spare_capacity_mut()[..o * n],
    );
    // SAFETY: `cloud_affine` wrote all o · n values.
    unsafe { y.set_len(o * n) };
    y
}

/// weight · x + bias for every cloud, then ReLU when `activate`, clouds in parallel: each
/// task writes its cloud's output and, while it is still in cache, cuts it at zero.
fn affine_per_cloud(
    x: FlexTensor,
    weight: FlexTensor,
    bias: FlexTensor,
    activate: bool,
) -> FlexTensor {
    let (x, weight, bias) = (contiguous(x), contiguous(weight), contiguous(bias));
    let ([b, i, n], o) = (clouds(&x), dims(&weight)[0]);
    let (xs, w, bias) = (values(&x), values(&weight), values(&bias));
    let fill = |c: usize, y: &mut [MaybeUninit<f32>]| {
        let y = cloud_affine((xs, w, bias), (c, o, i, n), y);
        if activate {
            y.iter_mut().for_each(|v| *v = v.max(0.0));
        }
    };
    // SAFETY: `cloud_affine` writes each cloud's whole chunk.
    let out = unsafe { fresh_values(b * o * n, o * n, fill) };
    owned(out, Shape::new([b, o, n]))
}

/// Rows whose totals [`row_totals`] runs side by side.
const SIDE_BY_SIDE: usize = 8;

/// The f64 total of every row of `n` values, each added up in order along its row, as
/// `Iterator::sum` does (from −0). Rows go [`SIDE_BY_SIDE`] at a time: one row's sum is a
/// chain of dependent additions, each waiting for the last; eight independent chains keep the
/// adder busy and give the same sums.
fn row_totals(rows: &[f32], n: usize) -> Vec<f64> {
    let mut totals = vec![-0.0f64; rows.len() / n];
    for (block, sums) in rows
        .chunks(SIDE_BY_SIDE * n)
        .zip(totals.chunks_mut(SIDE_BY_SIDE))
    {
        if let Ok(sums) = <&mut [f64; SIDE_BY_SIDE]>::try_from(&mut *sums) {
            let block = &block[..SIDE_BY_SIDE * n];
            for j in 0..n {
                for (r, sum) in sums.iter_mut().enumerate() {
                    *sum += block[r * n + j] as f64;
                }
            }
        } else {
            for (row, sum) in block.chunks_exact(n).zip(sums) {
                *sum = row.iter().map(|&v| v as f64).sum();
            }
        }
    }
    totals
}

#[derive(Debug)]
struct PointwiseBackward;

impl<B: PointwiseOps> Backward<B, 3> for PointwiseBackward {
    /// x, weight.
    type State = (FloatTensor<B>, FloatTensor<B>);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        profile::operation(NAME, || {
            let [node_x, node_weight, node_bias] = ops.parents;
            let grad = grads.consume::<B>(&ops.node);
            let (x, weight) = ops.state;
            let ([b, cin, n], [cout, _]) = (x.shape().dims(), weight.shape().dims());
            if node_weight.is_some() || node_bias.is_some() {
                profile::product(cout, b * n, cin);
                let (weight_grad, bias_grad) = B::pointwise_params_grad(x, grad.clone());
                for (node, value) in [(node_weight, weight_grad), (node_bias, bias_grad)] {
                    if let Some(node) = node {
                        grads.register::<B>(node.id, value);
                    }
                }
            }
            if let Some(node) = node_x {
                profile::product(b * n, cout, cin);
                grads.register::<B>(node.id, B::pointwise_input_grad(weight, grad));
            }
        })
    }
}

impl<B: PointwiseOps, C: CheckpointStrategy> PointwiseOps for Autodiff<B, C> {
    fn pointwise(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let (px, pw) = (x.primitive().clone(), weight.primitive().clone());
        let out = B::pointwise(px.clone(), pw.clone(), bias.primitive().clone());
        match PointwiseBackward
            .prepare::<C>([x.node(), weight.node(), bias.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish((px, pw), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn pointwise_inference(
        _x: FloatTensor<Self>,
        _weight: FloatTensor<Self>,
        _bias: FloatTensor<Self>,
        _activate: bool,
    ) -> FloatTensor<Self> {
        unreachable!("the 1×1 convolution with a folded BatchNorm serves inference only")
    }

    fn pointwise_max_inference(
        _x: FloatTensor<Self>,
        _weight: FloatTensor<Self>,
        _bias: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        unreachable!("the 1×1 convolution with a folded BatchNorm serves inference only")
    }

    fn pointwise_input_grad(
        _weight: FloatTensor<Self>,
        _grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        unreachable!("the backward of the fused 1×1 convolution is not differentiated again")
    }

    fn pointwise_params_grad(
        _x: FloatTensor<Self>,
        _grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        unreachable!("the backward of the fused 1×1 convolution is not differentiated again")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::flex_op::test_tensors::{assert_all_fused_equal, random, vector};
    use burn::tensor::Device;

    #[test]
    fn row_totals_are_the_plain_sums_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for (rows, n) in [(19, 37), (8, 1), (3, 1024), (16, 5)] {
            // Values over many magnitudes, so that the order of the additions shows.
            let mut values: Vec<f32> = (0..rows * n)
                .map(|_| r.gen_range(-1.0f32..1.0) * 10f32.powi(r.gen_range(-8..8)))
                .collect();
            values[..n].fill(-0.0);
            let plain: Vec<f64> = values
                .chunks_exact(n)
                .map(|row| row.iter().map(|&v| v as f64).sum())
                .collect();
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&row_totals(&values, n)), bits(&plain), "{rows} × {n}");
        }
    }

    /// Output and the gradients of x, weight and bias of Σ conv(x) · r.
    fn run([b, i, o, n]: [usize; 4], fuse: bool) -> [Vec<f32>; 4] {
        let device = Device::flex().autodiff();
        let x = random([b, i, n], 1, &device).require_grad();
        let w = random([o, i], 2, &device).require_grad();
        let bias = random([o], 3, &device).require_grad();
        let out = if fuse {
            pointwise(x.clone(), w.clone(), bias.clone())
        } else {
            composed(x.clone(), w.clone(), bias.clone())
        };
        let grads = (out.clone() * random([b, o, n], 4, &device))
            .sum()
            .backward();
        [
            vector(out.inner()),
            vector(x.grad(&grads).unwrap()),
            vector(w.grad(&grads).unwrap()),
            vector(bias.grad(&grads).unwrap()),
        ]
    }

    #[test]
    fn fused_pointwise_convolution_equals_the_composition_forward_and_backward() {
        for shape in [[3, 5, 7, 37], [1, 3, 16, 1000], [4, 64, 32, 129]] {
            let (fused, composed) = (run(shape, true), run(shape, false));
            let names = ["output", "x grad", "weight grad", "bias grad"];
            assert_all_fused_equal(&names, &fused, &composed, &format!("{shape:?}"));
        }
    }

    #[test]
    fn a_frozen_weight_still_passes_the_input_gradient() {
        let device = Device::flex().autodiff();
        let x = random([2, 3, 11], 1, &device).require_grad();
        let (w, bias) = (random([4, 3], 2, &device), random([4], 3, &device));
        let fused = pointwise(x.clone(), w.clone(), bias.clone())
            .sum()
            .backward();
        let plain = composed(x.clone(), w, bias).sum().backward();
        let (a, b) = (
            vector(x.grad(&fused).unwrap()),
            vector(x.grad(&plain).unwrap()),
        );
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5));
    }
}
