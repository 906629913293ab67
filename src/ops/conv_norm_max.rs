//! A T-Net's last layer in training: 1×1 convolution → BatchNorm on the batch's statistics →
//! ReLU → max-pool over the points, as one flex operation, forward and backward, without its
//! [B, C_out, N] activations ever in memory.
//!
//! Composed, the layer writes its widest activations five times and reads them seven (the
//! convolution's output, BatchNorm's statistics and output, the max-pool; backward the
//! max-pool's scattered gradient, BatchNorm's two passes and the convolution's two products
//! with it). Two identities make all of it unnecessary:
//!
//! - Forward, the normalisation is a monotone map per channel, so the pooled maximum is the
//!   map of the raw channel's maximum (of its minimum where γ < 0). Each cloud's output is
//!   reduced in cache to its statistics' sums and its extremes.
//! - Backward, the gradient BatchNorm sends to the raw output is the pooled entries' share
//!   `S` plus a per-channel affine map `p + q · (y − μ)` of it, and `y − μ = W (x − x̄)`. What
//!   reaches the convolution's parameters and input then needs only x's centred Gram matrix
//!   `G = Σ (x − x̄)(x − x̄)ᵀ`, [C_in, C_in]:
//!   `∂W = S (x − x̄)ᵀ + diag(q) W G` and `∂x = Q (x − x̄) + Wᵀ p + Wᵀ S` with
//!   `Q = Wᵀ diag(q) W`.
//!
//! The forward is the composition's bit for bit: the same products, the same sums in the same
//! order, the same map, and each maximum's winner is the first point that holds it, as
//! [`super::point_max`] picks it. The backward agrees within rounding (tests below). The
//! bias's gradient is exactly zero: a bias before BatchNorm changes nothing the layer outputs
//! (the composition's is rounding noise). Inference folds the layer instead
//! ([`super::conv_norm`]); other backends, frozen layers and `--unfused` take the
//! composition.

use super::flex_op::{self, clouds, constant_rows, contiguous, dims, fresh_values, gemm, owned};
use super::flex_op::{values, Matrix};
use super::norm::{
    flex_vector, mean_and_variance, outer_parts, row_sums, update_running, vector, Channel, Moments,
};
use super::pointwise::cloud_output;
use crate::profile;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, AutodiffBackend, Backend, Flex, TensorMetadata};
use burn::nn::BatchNorm;
use burn::tensor::{Shape, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;
use wide::f32x8;

/// The operation's name in `ccl bench --profile`.
const NAME: &str = "1×1 conv, batch norm, max-pool (trained)";

/// Whether `x` and `bn` take the fused training operation: the autodiff device over flex,
/// and a layer that normalises by the batch's statistics (not a frozen one).
pub fn trains(x: &Tensor<3>, bn: &BatchNorm) -> bool {
    x.device().is_autodiff() && bn.training.is_enabled() && flex_op::serves(x)
}

/// Each channel's maximum over the points of `relu(bn(weight · x + bias))` with `bn` on the
/// batch's statistics, [B, C_out], updating its running statistics as `batch_norm` does.
/// Only for what [`trains`] accepts.
pub fn conv_norm_max(
    x: Tensor<3>,
    (weight, bias): (Tensor<2>, Tensor<1>),
    bn: &BatchNorm,
) -> Tensor<2> {
    profile::operation(NAME, || {
        super::pointwise::count_products(x.dims(), weight.dims());
        let (out, mean, variance, _, _) =
            <burn::backend::Dispatch as ConvNormMaxOps>::conv_norm_max_train(
                x.into_dispatch(),
                weight.into_dispatch(),
                bias.into_dispatch(),
                bn.gamma.val().into_dispatch(),
                bn.beta.val().into_dispatch(),
                bn.epsilon,
            );
        update_running(
            bn,
            Tensor::from_dispatch(mean),
            Tensor::from_dispatch(variance),
        );
        Tensor::from_dispatch(out)
    })
}

/// Five tensors: the forward's results, or the backward's gradients (the trait spells the
/// tuple out, as `backend_extension` reads it).
type Five<T> = (T, T, T, T, T);

/// The fused operation. Only flex implements it (and autodiff over flex).
#[backend_extension(Flex, Autodiff)]
pub trait ConvNormMaxOps: Backend {
    /// The pooled output [B, C_out]; the batch's mean and biased variance [C_out]; and for
    /// the backward each pooled entry's winning point (an f32 index, exact for clouds of up
    /// to 2²⁴ points) and the raw output there, [B, C_out] each.
    #[allow(clippy::type_complexity)]
    fn conv_norm_max_train(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> (
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
    );

    /// The gradients of x, weight, bias, gamma and beta from the pooled output's `grad`.
    #[allow(clippy::too_many_arguments, clippy::type_complexity)]
    fn conv_norm_max_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        winners: FloatTensor<Self>,
        extremes: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
    );
}

/// One channel of one cloud's raw output, as the forward reduces it.
#[derive(Clone, Copy)]
struct RowSummary {
    /// Σ (y − shift) and Σ (y − shift)², as BatchNorm's statistics sum them.
    shifted: f64,
    squares: f64,
    /// The largest value of σ · y (σ = ±1, the sign of γ), the largest one below it, and
    /// the first point that holds the largest.
    top: f32,
    below: f32,
    winner: usize,
    /// y at the first point: the winner where every point maps to the same output.
    first: f32,
}

impl RowSummary {
    fn of(row: &[f32], shift: &Channel, sign: f32) -> RowSummary {
        let (shifted, squares) = row_sums(row, row, &Moments, shift);
        let (top, below) = top_two(row, sign);
        RowSummary {
            shifted,
            squares,
            top,
            below,
            winner: row.iter().position(|&v| v * sign == top).unwrap_or(0),
            first: row[0],
        }
    }
}

/// The largest value of `sign · row` and the largest one strictly below it (−∞ where there
/// is none), in vectors; NaN never wins.
fn top_two(row: &[f32], sign: f32) -> (f32, f32) {
    let lowest = f32x8::splat(f32::NEG_INFINITY);
    let (mut top, mut below) = (lowest, lowest);
    let chunks = row.chunks_exact(8);
    let tail = chunks.remainder();
    let s = f32x8::splat(sign);
    for chunk in chunks {
        let v = f32x8::new(chunk.try_into().expect("eight values")) * s;
        let (above, under) = (v.simd_gt(top), v.simd_lt(top));
        below = above.select(top, under.select(below.max(v), below));
        top = above.select(v, top);
    }
    let candidates = || tail.iter().map(|&v| v * sign).chain(top.to_array());
    let best = candidates().fold(f32::NEG_INFINITY, |m, v| if v > m { v } else { m });
    let second = candidates()
        .chain(below.to_array())
        .filter(|&v| v < best)
        .fold(f32::NEG_INFINITY, |m, v| if v > m { v } else { m });
    (best, second)
}

impl ConvNormMaxOps for Flex {
    fn conv_norm_max_train(
        x: FlexTensor,
        weight: FlexTensor,
        bias: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        epsilon: f64,
    ) -> Five<FlexTensor> {
        let (x, weight, bias) = (contiguous(x), contiguous(weight), contiguous(bias));
        let ([b, i, n], o) = (clouds(&x), dims(&weight)[0]);
        let (xs, w, bs) = (values(&x), values(&weight), values(&bias));
        let signs: Vec<f32> = vector(&gamma)
            .iter()
            .map(|&g| if g < 0.0 { -1.0 } else { 1.0 })
            .collect();
        let output = |c: usize| cloud_output((xs, w, bs), (c, o, i, n));
        // BatchNorm shifts each channel's sums by its first value.
        let first = output(0);
        let shifts: Vec<Channel> = (0..o)
            .map(|ch| Channel {
                mean: first[ch * n],
                ..Channel::default()
            })
            .collect();
        let rows: Vec<RowSummary> = (0..b)
            .into_par_iter()
            .flat_map_iter(|c| {
                let summaries = |y: &[f32]| {
                    (0..o)
                        .map(|ch| RowSummary::of(&y[ch * n..(ch + 1) * n], &shifts[ch], signs[ch]))
                        .collect::<Vec<_>>()
                };
                // The first cloud's output is at hand already.
                if c == 0 {
                    summaries(&first)
                } else {
                    summaries(&output(c))
                }
            })
            .collect();
        // The sums in BatchNorm's order: clouds in order within each part, then the parts.
        let (mut shifted, mut squares) = (vec![0.0f64; o], vec![0.0f64; o]);
        for part in outer_parts(b) {
            let (mut a, mut q) = (vec![0.0f64; o], vec![0.0f64; o]);
            for cloud in rows[part.start * o..part.end * o].chunks_exact(o) {
                for (ch, r) in cloud.iter().enumerate() {
                    a[ch] += r.shifted;
                    q[ch] += r.squares;
                }
            }
            shifted.iter_mut().zip(a).for_each(|(s, v)| *s += v);
            squares.iter_mut().zip(q).for_each(|(s, v)| *s += v);
        }
        let (mean, variance) = mean_and_variance(&shifts, (&shifted, &squares), (b * n) as f64);
        let channels = Channel::all(&mean, &variance, &gamma, &beta, epsilon);
        // Each entry's winner, and the raw output there.
        let (mut winners, mut extremes) = (vec![0usize; b * o], vec![0.0f32; b * o]);
        let mut ties = vec![];
        for (e, r) in rows.iter().enumerate() {
            let (k, sign) = (channels[e % o], signs[e % o]);
            let extreme = r.top * sign;
            let z = extreme * k.scale + k.offset;
            if k.scale == 0.0 || z.is_nan() || z <= 0.0 {
                // Every point maps to the same output, or ReLU cuts them all to zero: the
                // first point wins. No gradient passes where ReLU cuts; where γ is 0 only
                // γ's and β's do.
                extremes[e] = r.first;
            } else if (r.below * sign) * k.scale + k.offset == z {
                // Another raw value rounds to the same output: the first of them wins.
                ties.push(e);
            } else {
                winners[e] = r.winner;
                extremes[e] = extreme;
            }
        }
        let mut tied_clouds: Vec<usize> = ties.iter().map(|e| e / o).collect();
        tied_clouds.dedup();
        for c in tied_clouds {
            let y = output(c);
            for &e in ties.iter().filter(|&&e| e / o == c) {
                let (k, ch) = (channels[e % o], e % o);
                let row = &y[ch * n..(ch + 1) * n];
                let z = (rows[e].top * signs[ch]) * k.scale + k.offset;
                winners[e] = row
                    .iter()
                    .position(|&v| v * k.scale + k.offset == z)
                    .unwrap_or(0);
                extremes[e] = row[winners[e]];
            }
        }
        let out: Vec<f32> = extremes
            .iter()
            .enumerate()
            .map(|(e, &y)| channels[e % o].output(y, true))
            .collect();
        let entries = || Shape::new([b, o]);
        (
            owned(out, entries()),
            flex_vector(mean),
            flex_vector(variance),
            owned(winners.iter().map(|&w| w as f32).collect(), entries()),
            owned(extremes, entries()),
        )
    }

    fn conv_norm_max_backward(
        x: FlexTensor,
        weight: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        mean: FlexTensor,
        variance: FlexTensor,
        epsilon: f64,
        winners: FlexTensor,
        extremes: FlexTensor,
        grad: FlexTensor,
    ) -> Five<FlexTensor> {
        let (x, weight) = (contiguous(x), contiguous(weight));
        let ([b, i, n], o) = (clouds(&x), dims(&weight)[0]);
        let (xs, w) = (values(&x), values(&weight));
        let (winners, extremes, grad) = (vector(&winners), vector(&extremes), vector(&grad));
        let mut channels = Channel::all(&vector(&mean), &vector(&variance), &gamma, &beta, epsilon);
        let m = (b * n) as f64;
        // The pooled entries' gradient where ReLU passed it, and its sums as BatchNorm's
        // backward takes them.
        let passed: Vec<f32> = (0..b * o)
            .map(|e| channels[e % o].passed(extremes[e], grad[e], true))
            .collect();
        let (mut sum, mut sum_hat) = (vec![0.0f64; o], vec![0.0f64; o]);
        for e in 0..b * o {
            let ch = e % o;
            sum[ch] += passed[e] as f64;
            sum_hat[ch] += (passed[e] * channels[ch].hat(extremes[e])) as f64;
        }
        for (k, (s, sh)) in channels.iter_mut().zip(sum.iter().zip(&sum_hat)) {
            k.mean_grad = (s / m) as f32;
            k.mean_grad_hat = (sh / m) as f32;
        }
        // BatchNorm's input gradient is α · passed at the winners, plus p + q · (y − μ).
        let alpha: Vec<f64> = channels
            .iter()
            .map(|k| k.gamma as f64 * k.inv_std as f64)
            .collect();
        let p: Vec<f64> = (0..o)
            .map(|ch| -alpha[ch] * channels[ch].mean_grad as f64)
            .collect();
        let q: Vec<f64> = (0..o)
            .map(|ch| -alpha[ch] * channels[ch].mean_grad_hat as f64 * channels[ch].inv_std as f64)
            .collect();
        // x − x̄, and its Gram matrix summed over the clouds in order.
        let mut x_mean = vec![0.0f64; i];
        for (k, row) in xs.chunks_exact(n).enumerate() {
            x_mean[k % i] += row.iter().map(|&v| v as f64).sum::<f64>();
        }
        x_mean.iter_mut().for_each(|v| *v /= m);
        let x_mean: Vec<f32> = x_mean.into_iter().map(|v| v as f32).collect();
        let mut centred = vec![0.0f32; xs.len()];
        centred
            .par_chunks_mut(n)
            .zip(xs.par_chunks(n))
            .enumerate()
            .for_each(|(k, (c, x))| {
                let shift = x_mean[k % i];
                c.iter_mut().zip(x).for_each(|(c, &v)| *c = v - shift);
            });
        let grams: Vec<Vec<f32>> = centred
            .par_chunks(i * n)
            .map(|xc| {
                let mut g = vec![0.0f32; i * i];
                let xc_rows = Matrix::row_major(xc, n);
                gemm(
                    xc_rows,
                    Matrix::row_major(xc, n).t(),
                    &mut g,
                    (i, n, i),
                    false,
                );
                g
            })
            .collect();
        let mut gram = vec![0.0f64; i * i];
        for g in &grams {
            gram.iter_mut().zip(g).for_each(|(a, &v)| *a += v as f64);
        }
        // ∂W = Σ α · passed · (x* − x̄)ᵀ + diag(q) W G.
        let mut weight_grad = vec![0.0f64; o * i];
        weight_grad
            .par_chunks_mut(i)
            .enumerate()
            .for_each(|(ch, dw)| {
                let wr = &w[ch * i..(ch + 1) * i];
                for (j, d) in dw.iter_mut().enumerate() {
                    let wg: f64 = (0..i).map(|k| wr[k] as f64 * gram[k * i + j]).sum();
                    *d = q[ch] * wg;
                }
            });
        for e in (0..b * o).filter(|&e| passed[e] != 0.0) {
            let (c, ch) = (e / o, e % o);
            let s = alpha[ch] * passed[e] as f64;
            let column = &centred[c * i * n + winners[e] as usize..];
            for (j, d) in weight_grad[ch * i..(ch + 1) * i].iter_mut().enumerate() {
                *d += s * column[j * n] as f64;
            }
        }
        // ∂x = Q (x − x̄) + Wᵀ p + Wᵀ (α · passed at the winners), Q = Wᵀ diag(q) W.
        let mut qm = vec![0.0f32; i * i];
        qm.par_chunks_mut(i).enumerate().for_each(|(j, row)| {
            for (k, v) in row.iter_mut().enumerate() {
                *v = (0..o)
                    .map(|ch| w[ch * i + j] as f64 * q[ch] * w[ch * i + k] as f64)
                    .sum::<f64>() as f32;
            }
        });
        let wp: Vec<f32> = (0..i)
            .map(|j| (0..o).map(|ch| w[ch * i + j] as f64 * p[ch]).sum::<f64>() as f32)
            .collect();
        let fill = |c: usize, dx: &mut [MaybeUninit<f32>]| {
            let dx = constant_rows(dx, &wp);
            let xc = Matrix::row_major(&centred[c * i * n..(c + 1) * i * n], n);
            gemm(Matrix::row_major(&qm, i), xc, dx, (i, i, n), true);
            for ch in 0..o {
                let e = c * o + ch;
                if passed[e] != 0.0 {
                    let s = (alpha[ch] * passed[e] as f64) as f32;
                    let n_star = winners[e] as usize;
                    for j in 0..i {
                        dx[j * n + n_star] += s * w[ch * i + j];
                    }
                }
            }
        };
        // SAFETY: `constant_rows` writes each cloud's whole chunk.
        let x_grad = unsafe { fresh_values(b * i * n, i * n, fill) };
        let to_f32 = |v: Vec<f64>| v.into_iter().map(|s| s as f32).collect::<Vec<_>>();
        (
            owned(x_grad, Shape::new([b, i, n])),
            owned(to_f32(weight_grad), Shape::new([o, i])),
            owned(vec![0.0; o], Shape::new([o])),
            flex_vector(to_f32(sum_hat)),
            flex_vector(to_f32(sum)),
        )
    }
}

/// What the backward needs of the forward.
#[derive(Clone, Debug)]
struct Saved<T> {
    x: T,
    weight: T,
    gamma: T,
    beta: T,
    mean: T,
    variance: T,
    epsilon: f64,
    winners: T,
    extremes: T,
}

#[derive(Debug)]
struct ConvNormMaxBackward;

impl<B: ConvNormMaxOps> Backward<B, 5> for ConvNormMaxBackward {
    type State = Saved<FloatTensor<B>>;

    fn backward(self, ops: Ops<Self::State, 5>, grads: &mut Gradients, _: &mut Checkpointer) {
        profile::operation(NAME, || {
            let grad = grads.consume::<B>(&ops.node);
            let s = ops.state;
            let ([b, cin, n], [cout, _]) = (s.x.shape().dims(), s.weight.shape().dims());
            // The weight's gradient and the input's, each as large as the forward product.
            profile::product(cout, b * n, cin);
            profile::product(b * n, cout, cin);
            let (x, weight, bias, gamma, beta) = B::conv_norm_max_backward(
                s.x, s.weight, s.gamma, s.beta, s.mean, s.variance, s.epsilon, s.winners,
                s.extremes, grad,
            );
            for (node, value) in ops.parents.into_iter().zip([x, weight, bias, gamma, beta]) {
                if let Some(node) = node {
                    grads.register::<B>(node.id, value);
                }
            }
        })
    }
}

impl<B: ConvNormMaxOps, C: CheckpointStrategy> ConvNormMaxOps for Autodiff<B, C> {
    fn conv_norm_max_train(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> Five<FloatTensor<Self>> {
        let inner = |t: &FloatTensor<Self>| t.primitive().clone();
        let (px, pw, pg, pb) = (inner(&x), inner(&weight), inner(&gamma), inner(&beta));
        let (out, mean, variance, winners, extremes) = B::conv_norm_max_train(
            px.clone(),
            pw.clone(),
            inner(&bias),
            pg.clone(),
            pb.clone(),
            epsilon,
        );
        let saved = Saved {
            x: px,
            weight: pw,
            gamma: pg,
            beta: pb,
            mean: mean.clone(),
            variance: variance.clone(),
            epsilon,
            winners: winners.clone(),
            extremes: extremes.clone(),
        };
        let out = match ConvNormMaxBackward
            .prepare::<C>([
                x.node(),
                weight.node(),
                bias.node(),
                gamma.node(),
                beta.node(),
            ])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish(saved, out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        };
        let constant = |t| <Self as AutodiffBackend>::from_inner(t);
        (
            out,
            constant(mean),
            constant(variance),
            constant(winners),
            constant(extremes),
        )
    }

    fn conv_norm_max_backward(
        _x: FloatTensor<Self>,
        _weight: FloatTensor<Self>,
        _gamma: FloatTensor<Self>,
        _beta: FloatTensor<Self>,
        _mean: FloatTensor<Self>,
        _variance: FloatTensor<Self>,
        _epsilon: f64,
        _winners: FloatTensor<Self>,
        _extremes: FloatTensor<Self>,
        _grad: FloatTensor<Self>,
    ) -> Five<FloatTensor<Self>> {
        unreachable!("the backward of the fused T-Net layer is not differentiated again")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::flex_op::test_tensors::{assert_all_fused_equal, random, vector};
    use crate::ops::norm::batch_norm;
    use crate::ops::point_max::max_over_points;
    use crate::ops::pointwise::pointwise;
    use burn::module::Param;
    use burn::nn::BatchNormConfig;
    use burn::tensor::{Device, TensorData};

    /// Clouds [b, i, n] of values in [−0.7, 2.3) whose fourth point repeats the second (as
    /// resampled clouds repeat points), a convolution i → o, and a BatchNorm over o features
    /// with γ of both signs (one exactly 0) and β low enough that ReLU cuts some channels
    /// whole, unless `rounding` makes β large and γ small, so that many raw values round to
    /// one output.
    fn case(
        [b, i, o, n]: [usize; 4],
        rounding: bool,
        device: &Device,
    ) -> (Tensor<3>, Tensor<2>, Tensor<1>, BatchNorm) {
        let mut xs = vector(random([b, i, n], 1, &Device::flex()) * 1.5 + 0.8);
        for row in xs.chunks_exact_mut(n) {
            row[3] = row[1];
        }
        let x = Tensor::from_data(TensorData::new(xs, [b, i, n]), device).require_grad();
        let mut bn = BatchNormConfig::new(o).init(device);
        let mut gamma = vector(random([o], 41, &Device::flex()) * 1.5);
        gamma[0] = 0.0;
        let mut beta = random([o], 42, device) - random([o], 45, device).abs() * 2.0;
        if rounding {
            gamma.iter_mut().for_each(|g| *g *= 1e-3);
            beta = beta + 1000.0;
        }
        bn.gamma = Param::from_tensor(Tensor::from_data(TensorData::new(gamma, [o]), device));
        bn.beta = Param::from_tensor(beta);
        let w = random([o, i], 2, device).require_grad();
        let bias = random([o], 3, device).require_grad();
        (x, w, bias, bn)
    }

    /// Output, the gradients of x, weight, bias, γ and β of Σ out · r, and the running
    /// statistics after the step.
    fn run(shape: [usize; 4], rounding: bool, fuse: bool) -> Vec<Vec<f32>> {
        let device = Device::flex().autodiff();
        let (x, w, bias, bn) = case(shape, rounding, &device);
        assert!(trains(&x, &bn));
        let out = if fuse {
            conv_norm_max(x.clone(), (w.clone(), bias.clone()), &bn)
        } else {
            max_over_points(batch_norm(
                &bn,
                pointwise(x.clone(), w.clone(), bias.clone()),
                true,
            ))
        };
        let r = random([shape[0], shape[2]], 9, &device);
        let grads = (out.clone() * r).sum().backward();
        let grad = |t: Tensor<1>| vector(t.grad(&grads).unwrap());
        vec![
            vector(out.inner()),
            vector(x.grad(&grads).unwrap()),
            vector(w.grad(&grads).unwrap()),
            grad(bias),
            grad(bn.gamma.val()),
            grad(bn.beta.val()),
            vector(bn.running_mean.value()),
            vector(bn.running_var.value()),
        ]
    }

    #[test]
    fn the_fused_layer_equals_convolution_norm_and_max_pool_forward_and_backward() {
        for (shape, rounding) in [
            ([3, 5, 7, 37], false),
            ([2, 32, 256, 1024], false),
            ([4, 16, 32, 200], true),
        ] {
            let (fused, composed) = (run(shape, rounding, true), run(shape, rounding, false));
            let what = format!("{shape:?}, rounding {rounding}");
            // The forward is the composition's, bit for bit.
            assert_eq!(fused[0], composed[0], "{what}: output");
            assert_eq!(fused[6..], composed[6..], "{what}: running statistics");
            assert!(
                fused[0].contains(&0.0) != rounding && fused[0].iter().any(|&v| v > 0.0),
                "{what}: the case should hold channels cut by ReLU (unless rounding)"
            );
            let names = [
                "output",
                "x grad",
                "weight grad",
                "bias grad",
                "gamma grad",
                "beta grad",
            ];
            assert_all_fused_equal(&names, &fused[..6], &composed[..6], &what);
            assert!(fused[3].iter().all(|&g| g == 0.0), "{what}: bias grad");
        }
    }
}
