//! BatchNorm, optionally followed by ReLU, as one operation.
//!
//! Burn composes a training-mode BatchNorm from about ten element-wise passes forward and a
//! dozen backward, and ReLU adds three more. On flex this module runs both as one
//! backend-extension operation: one pass for the batch statistics and one for the output, two
//! passes backward. Other backends and dtypes take Burn's composition; both paths give the same
//! numbers (tests below), and running statistics are updated exactly as `BatchNorm::forward`
//! does.

use crate::profile;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Flex};
use burn::nn::BatchNorm;
use burn::tensor::activation::relu;
use burn::tensor::{Shape, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;
use std::ops::{Add, Mul, Sub};
use wide::f32x8;

use super::flex_op::{self, owned};

/// The operation's name in `ccl bench --profile`.
const NAME: &str = "batch norm";

/// `relu(bn(x))` when `activate`, else `bn(x)`; x is [B, C, …] with C = `bn`'s features.
pub fn batch_norm<const D: usize>(bn: &BatchNorm, x: Tensor<D>, activate: bool) -> Tensor<D> {
    profile::operation(NAME, || {
        // A frozen layer on the training device still passes gradients, through the running
        // statistics, as Burn's composition records them.
        let frozen = x.device().is_autodiff() && !bn.training.is_enabled();
        if fusable(&x) && !frozen {
            fused_norm(bn, x, activate)
        } else {
            composed(bn, x, activate)
        }
    })
}

/// Burn's BatchNorm, then ReLU.
fn composed<const D: usize>(bn: &BatchNorm, x: Tensor<D>, activate: bool) -> Tensor<D> {
    let y = bn.forward(x);
    if activate {
        relu(y)
    } else {
        y
    }
}

/// The fused operation: batch statistics (and the running-statistics update) on the autodiff
/// device, running statistics off it.
fn fused_norm<const D: usize>(bn: &BatchNorm, x: Tensor<D>, activate: bool) -> Tensor<D> {
    let [channels] = bn.gamma.shape().dims();
    assert_eq!(
        x.dims()[1],
        channels,
        "batch norm over {channels} features got {:?}",
        x.dims()
    );
    if x.device().is_autodiff() {
        let (out, mean, variance) = <burn::backend::Dispatch as NormOps>::norm_train(
            x.into_dispatch(),
            bn.gamma.val().into_dispatch(),
            bn.beta.val().into_dispatch(),
            bn.epsilon,
            activate,
        );
        update_running(
            bn,
            Tensor::from_dispatch(mean),
            Tensor::from_dispatch(variance),
        );
        Tensor::from_dispatch(out)
    } else {
        let device = x.device();
        let out = <burn::backend::Dispatch as NormOps>::norm_eval(
            x.into_dispatch(),
            bn.gamma.val().into_dispatch(),
            bn.beta.val().into_dispatch(),
            bn.running_mean.value().to_device(&device).into_dispatch(),
            bn.running_var.value().to_device(&device).into_dispatch(),
            bn.epsilon,
            activate,
        );
        Tensor::from_dispatch(out)
    }
}

/// Moves `bn`'s running statistics toward a batch's `mean` and biased `variance`, as
/// `BatchNorm::forward` does.
pub(super) fn update_running(bn: &BatchNorm, mean: Tensor<1>, variance: Tensor<1>) {
    let device = bn.gamma.device();
    let m = bn.momentum;
    let running_mean = bn.running_mean.value_sync().to_device(&device);
    let running_var = bn.running_var.value_sync().to_device(&device);
    bn.running_mean
        .update((running_mean.mul_scalar(1.0 - m) + mean.detach().mul_scalar(m)).detach());
    bn.running_var
        .update((running_var.mul_scalar(1.0 - m) + variance.detach().mul_scalar(m)).detach());
}

/// Whether the fused operation serves `x`: a non-empty f32 tensor on the flex backend.
fn fusable<const D: usize>(x: &Tensor<D>) -> bool {
    D >= 2 && flex_op::serves(x)
}

/// The fused operations. Only flex implements them (and autodiff over flex); [`batch_norm`]
/// sends every other backend through Burn's composition.
#[backend_extension(Flex, Autodiff)]
pub trait NormOps: Backend {
    /// Training mode: the output and the batch's per-channel mean and biased variance.
    fn norm_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        activate: bool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);

    /// Gradients of [`NormOps::norm_train`] for x, gamma and beta.
    #[allow(clippy::too_many_arguments)]
    fn norm_train_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        activate: bool,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);

    /// Inference mode: normalised by the running statistics.
    fn norm_eval(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        activate: bool,
    ) -> FloatTensor<Self>;
}

/// A contiguous f32 tensor viewed as [outer, channels, inner].
struct Planes {
    data: FlexTensor,
    shape: Shape,
    outer: usize,
    channels: usize,
    inner: usize,
}

impl Planes {
    fn new(tensor: FlexTensor) -> Planes {
        let data = flex_op::contiguous(tensor);
        let shape = data.layout().shape().clone();
        Planes {
            outer: shape[0],
            channels: shape[1],
            inner: shape.iter().skip(2).product(),
            data,
            shape,
        }
    }

    fn values(&self) -> &[f32] {
        flex_op::values(&self.data)
    }

    /// Samples per channel.
    fn count(&self) -> f64 {
        (self.outer * self.inner) as f64
    }

    fn parts(&self) -> Vec<std::ops::Range<usize>> {
        outer_parts(self.outer)
    }
}

/// Ranges of `outer` indices, a few per thread: the parts whose sums [`channel_sums`] adds
/// up in order.
pub(super) fn outer_parts(outer: usize) -> Vec<std::ops::Range<usize>> {
    let chunk = outer.div_ceil(rayon::current_num_threads() * 4).max(1);
    (0..outer)
        .step_by(chunk)
        .map(|o| o..(o + chunk).min(outer))
        .collect()
}

pub(super) fn vector(t: &FlexTensor) -> Vec<f32> {
    t.to_contiguous().storage::<f32>().to_vec()
}

pub(super) fn flex_vector(values: Vec<f32>) -> FlexTensor {
    let n = values.len();
    owned(values, Shape::new([n]))
}

/// A number, or a vector of [`VECTOR`] numbers: the arithmetic of the terms that
/// [`channel_sums`] adds up, written once for both.
pub(super) trait Lanes:
    Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self>
{
    fn splat(v: f32) -> Self;
    /// `g` where `y > 0`, else 0 (also where `y` is NaN).
    fn where_positive(y: Self, g: Self) -> Self;
}

impl Lanes for f32 {
    #[inline(always)]
    fn splat(v: f32) -> f32 {
        v
    }

    #[inline(always)]
    fn where_positive(y: f32, g: f32) -> f32 {
        if y > 0.0 {
            g
        } else {
            0.0
        }
    }
}

impl Lanes for f32x8 {
    #[inline(always)]
    fn splat(v: f32) -> f32x8 {
        f32x8::splat(v)
    }

    #[inline(always)]
    fn where_positive(y: f32x8, g: f32x8) -> f32x8 {
        y.simd_gt(f32x8::ZERO).select(g, f32x8::ZERO)
    }
}

/// The two terms of every sample that a [`channel_sums`] pass adds up, per channel.
pub(super) trait Terms: Sync {
    fn of<L: Lanes>(&self, x: L, g: L, channel: &Channel) -> (L, L);
}

/// Values per vector of [`row_sums`].
const VECTOR: usize = 8;

/// Sums per row in [`row_sums`], each over every LANES-th value.
const LANES: usize = 2 * VECTOR;

/// Σ terms(x, g) over two equally long rows of one channel, in [`LANES`] f32 sums (two
/// vectors), then added in f64. Written with explicit vectors: from scalar code the compiler
/// paired each lane's two terms in one vector and went through the lanes one by one.
#[inline(always)]
pub(super) fn row_sums(
    xs: &[f32],
    gs: &[f32],
    terms: &impl Terms,
    channel: &Channel,
) -> (f64, f64) {
    let (mut a, mut b) = ([f32x8::ZERO; 2], [f32x8::ZERO; 2]);
    let (xc, gc) = (xs.chunks_exact(LANES), gs.chunks_exact(LANES));
    let (xr, gr) = (xc.remainder(), gc.remainder());
    let vector = |v: &[f32]| f32x8::new(v.try_into().expect("a vector's values"));
    for (x, g) in xc.zip(gc) {
        for h in 0..2 {
            let lanes = h * VECTOR..(h + 1) * VECTOR;
            let (u, v) = terms.of(vector(&x[lanes.clone()]), vector(&g[lanes]), channel);
            a[h] += u;
            b[h] += v;
        }
    }
    let total = |s: [f32x8; 2]| -> f64 { s.iter().flat_map(|v| v.to_array()).map(f64::from).sum() };
    let (mut sa, mut sb) = (total(a), total(b));
    for (&x, &g) in xr.iter().zip(gr) {
        let (u, v) = terms.of(x, g, channel);
        sa += u as f64;
        sb += v as f64;
    }
    (sa, sb)
}

/// The batch's moments about each channel's shift (its `mean` field): (x − shift, its square).
pub(super) struct Moments;

impl Terms for Moments {
    #[inline(always)]
    fn of<L: Lanes>(&self, x: L, _: L, k: &Channel) -> (L, L) {
        let d = x - L::splat(k.mean);
        (d, d * d)
    }
}

/// The backward's sums: the gradient that passed ReLU (when `ACTIVATE`), and it times x̂.
struct GradientSums<const ACTIVATE: bool>;

impl<const ACTIVATE: bool> Terms for GradientSums<ACTIVATE> {
    #[inline(always)]
    fn of<L: Lanes>(&self, x: L, g: L, k: &Channel) -> (L, L) {
        let d = k.passed(x, g, ACTIVATE);
        (d, d * k.hat(x))
    }
}

/// The per-channel constants of one normalisation: x̂ = (x − mean)·inv_std, the output
/// y = x̂·gamma + beta = x·scale + offset (then ReLU when `activate`), and in the backward
/// pass the channel's mean gradient and mean gradient·x̂.
#[derive(Clone, Copy, Default)]
pub(super) struct Channel {
    pub(super) mean: f32,
    pub(super) inv_std: f32,
    pub(super) gamma: f32,
    pub(super) scale: f32,
    pub(super) offset: f32,
    pub(super) mean_grad: f32,
    pub(super) mean_grad_hat: f32,
}

impl Channel {
    /// Every channel's constants; `inv_std` as Burn's BatchNorm computes it (f32).
    pub(super) fn all(
        mean: &[f32],
        variance: &[f32],
        gamma: &FlexTensor,
        beta: &FlexTensor,
        epsilon: f64,
    ) -> Vec<Channel> {
        let (gamma, beta) = (vector(gamma), vector(beta));
        (0..mean.len())
            .map(|ch| {
                let inv_std = 1.0 / (variance[ch] + epsilon as f32).sqrt();
                let scale = inv_std * gamma[ch];
                Channel {
                    mean: mean[ch],
                    inv_std,
                    gamma: gamma[ch],
                    scale,
                    offset: beta[ch] - mean[ch] * scale,
                    ..Channel::default()
                }
            })
            .collect()
    }

    #[inline(always)]
    pub(super) fn output(&self, x: f32, activate: bool) -> f32 {
        let y = x * self.scale + self.offset;
        if activate {
            y.max(0.0)
        } else {
            y
        }
    }

    #[inline(always)]
    pub(super) fn hat<L: Lanes>(&self, x: L) -> L {
        (x - L::splat(self.mean)) * L::splat(self.inv_std)
    }

    /// The upstream gradient `g` where the output was not cut by ReLU, else 0.
    #[inline(always)]
    pub(super) fn passed<L: Lanes>(&self, x: L, g: L, activate: bool) -> L {
        if activate {
            L::where_positive(x * L::splat(self.scale) + L::splat(self.offset), g)
        } else {
            g
        }
    }
}

/// The channels' constants as columns, for rows whose channels are the contiguous axis
/// ([M, C]). A loop over a row's channels then reads each constant from consecutive memory
/// and vectorises across channels, where it would read an array of [`Channel`]s with a stride.
struct Columns {
    mean: Vec<f32>,
    inv_std: Vec<f32>,
    gamma: Vec<f32>,
    scale: Vec<f32>,
    offset: Vec<f32>,
    mean_grad: Vec<f32>,
    mean_grad_hat: Vec<f32>,
}

/// [`Columns`] cut to one row's channels, so that indexing by a channel below that length
/// needs no bounds check.
struct ColumnView<'a> {
    mean: &'a [f32],
    inv_std: &'a [f32],
    gamma: &'a [f32],
    scale: &'a [f32],
    offset: &'a [f32],
    mean_grad: &'a [f32],
    mean_grad_hat: &'a [f32],
}

impl Columns {
    fn of(channels: &[Channel]) -> Columns {
        let column = |field: fn(&Channel) -> f32| channels.iter().map(field).collect();
        Columns {
            mean: column(|k| k.mean),
            inv_std: column(|k| k.inv_std),
            gamma: column(|k| k.gamma),
            scale: column(|k| k.scale),
            offset: column(|k| k.offset),
            mean_grad: column(|k| k.mean_grad),
            mean_grad_hat: column(|k| k.mean_grad_hat),
        }
    }

    fn view(&self, c: usize) -> ColumnView<'_> {
        ColumnView {
            mean: &self.mean[..c],
            inv_std: &self.inv_std[..c],
            gamma: &self.gamma[..c],
            scale: &self.scale[..c],
            offset: &self.offset[..c],
            mean_grad: &self.mean_grad[..c],
            mean_grad_hat: &self.mean_grad_hat[..c],
        }
    }
}

impl ColumnView<'_> {
    #[inline(always)]
    fn at(&self, ch: usize) -> Channel {
        Channel {
            mean: self.mean[ch],
            inv_std: self.inv_std[ch],
            gamma: self.gamma[ch],
            scale: self.scale[ch],
            offset: self.offset[ch],
            mean_grad: self.mean_grad[ch],
            mean_grad_hat: self.mean_grad_hat[ch],
        }
    }
}

/// Per-channel Σ f(x, g, channel) over every sample of `x` and the same sample of `g`,
/// accumulated in f64 across rows and parts (a few per thread).
fn channel_sums(
    x: &Planes,
    g: &Planes,
    channels: &[Channel],
    terms: impl Terms,
) -> (Vec<f64>, Vec<f64>) {
    let (c, inner) = (x.channels, x.inner);
    let (xv, gv) = (x.values(), g.values());
    let columns = Columns::of(channels);
    x.parts()
        .into_par_iter()
        .map(|part| {
            let (mut a, mut b) = (vec![0.0f64; c], vec![0.0f64; c]);
            let rows = part.start * c * inner..part.end * c * inner;
            let (xs, gs) = (&xv[rows.clone()], &gv[rows]);
            if inner == 1 {
                // [M, C]: the channels are the contiguous axis. Rows are summed in f32 in
                // groups of `ROWS`, each group's sums then added in f64.
                const ROWS: usize = 32;
                let k = columns.view(c);
                let (a, b) = (&mut a[..c], &mut b[..c]);
                let (mut ga, mut gb) = (vec![0.0f32; c], vec![0.0f32; c]);
                let (ga, gb) = (&mut ga[..c], &mut gb[..c]);
                for (xg, gg) in xs.chunks(ROWS * c).zip(gs.chunks(ROWS * c)) {
                    ga.fill(0.0);
                    gb.fill(0.0);
                    for (xr, gr) in xg.chunks_exact(c).zip(gg.chunks_exact(c)) {
                        let (xr, gr) = (&xr[..c], &gr[..c]);
                        for ch in 0..c {
                            let (u, v) = terms.of(xr[ch], gr[ch], &k.at(ch));
                            ga[ch] += u;
                            gb[ch] += v;
                        }
                    }
                    for ch in 0..c {
                        a[ch] += ga[ch] as f64;
                        b[ch] += gb[ch] as f64;
                    }
                }
            } else {
                for (k, (xr, gr)) in xs
                    .chunks_exact(inner)
                    .zip(gs.chunks_exact(inner))
                    .enumerate()
                {
                    let ch = k % c;
                    let (u, v) = row_sums(xr, gr, &terms, &channels[ch]);
                    a[ch] += u;
                    b[ch] += v;
                }
            }
            (a, b)
        })
        .collect::<Vec<_>>()
        .into_iter()
        // Summed in part order, so the result does not depend on how threads split the work.
        .fold((vec![0.0; c], vec![0.0; c]), |(mut a, mut b), (x, y)| {
            a.iter_mut().zip(x).for_each(|(a, x)| *a += x);
            b.iter_mut().zip(y).for_each(|(b, y)| *b += y);
            (a, b)
        })
}

/// Values per task of the per-sample passes: whole [C, inner] groups, at least 16 k values.
fn task_len(c: usize, inner: usize) -> usize {
    let group = c * inner;
    group * (16384 / group).max(1)
}

/// Sets every value t of `target` ([outer, c, inner]) to f(x, t, channel), x being the same
/// sample of `source`, or t itself without a source.
fn map_samples(
    target: &mut FlexTensor,
    source: Option<&Planes>,
    (c, inner): (usize, usize),
    channels: &[Channel],
    f: impl Fn(f32, f32, &Channel) -> f32 + Sync,
) {
    let rows = task_len(c, inner);
    let values = target.storage_mut::<f32>();
    let sources = source.map(Planes::values);
    let columns = Columns::of(channels);
    values
        .par_chunks_mut(rows)
        .enumerate()
        .for_each(|(part, ts)| {
            let start = part * rows;
            let xs = sources.map(|s| &s[start..start + ts.len()]);
            if inner == 1 {
                let k = columns.view(c);
                match xs {
                    Some(xs) => {
                        for (tr, xr) in ts.chunks_exact_mut(c).zip(xs.chunks_exact(c)) {
                            let (tr, xr) = (&mut tr[..c], &xr[..c]);
                            for ch in 0..c {
                                tr[ch] = f(xr[ch], tr[ch], &k.at(ch));
                            }
                        }
                    }
                    None => {
                        for tr in ts.chunks_exact_mut(c) {
                            for (ch, t) in tr[..c].iter_mut().enumerate() {
                                *t = f(*t, *t, &k.at(ch));
                            }
                        }
                    }
                }
            } else {
                for (k, tr) in ts.chunks_exact_mut(inner).enumerate() {
                    let channel = channels[(start / inner + k) % c];
                    match xs {
                        Some(xs) => {
                            let xr = &xs[k * inner..(k + 1) * inner];
                            tr.iter_mut()
                                .zip(xr)
                                .for_each(|(t, &x)| *t = f(x, *t, &channel));
                        }
                        None => tr.iter_mut().for_each(|t| *t = f(*t, *t, &channel)),
                    }
                }
            }
        });
}

/// f(x, channel) for every sample x of `source`, into a fresh tensor of its shape that is
/// not zeroed first (a pass over 32 MB for one of pointnetvlad-small's activations).
fn fresh_samples(
    source: &Planes,
    channels: &[Channel],
    f: impl Fn(f32, &Channel) -> f32 + Sync,
) -> FlexTensor {
    let (c, inner) = (source.channels, source.inner);
    let chunk = task_len(c, inner);
    let xs = source.values();
    let columns = Columns::of(channels);
    let fill = |part: usize, ts: &mut [MaybeUninit<f32>]| {
        let start = part * chunk;
        let xs = &xs[start..start + ts.len()];
        if inner == 1 {
            let k = columns.view(c);
            for (tr, xr) in ts.chunks_exact_mut(c).zip(xs.chunks_exact(c)) {
                let (tr, xr) = (&mut tr[..c], &xr[..c]);
                for ch in 0..c {
                    tr[ch].write(f(xr[ch], &k.at(ch)));
                }
            }
        } else {
            for (r, (tr, xr)) in ts
                .chunks_exact_mut(inner)
                .zip(xs.chunks_exact(inner))
                .enumerate()
            {
                let channel = channels[(start / inner + r) % c];
                for (t, &x) in tr.iter_mut().zip(xr) {
                    t.write(f(x, &channel));
                }
            }
        }
    };
    // SAFETY: each chunk is whole [C, inner] groups of `source`'s values, the same length as
    // the chunk, so the loops above write every value of it.
    let values = unsafe { flex_op::fresh_values(xs.len(), chunk, fill) };
    owned(values, source.shape.clone())
}

impl NormOps for Flex {
    fn norm_train(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        epsilon: f64,
        activate: bool,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let planes = Planes::new(x);
        let (c, inner) = (planes.channels, planes.inner);
        // Sums shifted by each channel's first value: one pass, and no cancellation.
        let shifts: Vec<Channel> = (0..c)
            .map(|ch| Channel {
                mean: planes.values()[ch * inner],
                ..Channel::default()
            })
            .collect();
        let (shifted, squares) = channel_sums(&planes, &planes, &shifts, Moments);
        let (mean, variance) = mean_and_variance(&shifts, (&shifted, &squares), planes.count());
        let channels = Channel::all(&mean, &variance, &gamma, &beta, epsilon);
        let out = if activate {
            fresh_samples(&planes, &channels, |x, k| k.output(x, true))
        } else {
            fresh_samples(&planes, &channels, |x, k| k.output(x, false))
        };
        (out, flex_vector(mean), flex_vector(variance))
    }

    fn norm_train_backward(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        mean: FlexTensor,
        variance: FlexTensor,
        epsilon: f64,
        activate: bool,
        grad: FlexTensor,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let constants = (gamma, beta, mean, variance, epsilon);
        if activate {
            train_backward::<true>(x, constants, grad)
        } else {
            train_backward::<false>(x, constants, grad)
        }
    }

    fn norm_eval(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        mean: FlexTensor,
        variance: FlexTensor,
        epsilon: f64,
        activate: bool,
    ) -> FlexTensor {
        let planes = Planes::new(x);
        let (c, inner) = (planes.channels, planes.inner);
        let channels = Channel::all(&vector(&mean), &vector(&variance), &gamma, &beta, epsilon);
        let mut out = flex_op::writable(planes.data);
        if activate {
            map_samples(&mut out, None, (c, inner), &channels, |_, t, k| {
                k.output(t, true)
            });
        } else {
            map_samples(&mut out, None, (c, inner), &channels, |_, t, k| {
                k.output(t, false)
            });
        }
        out
    }
}

/// The batch's per-channel mean and biased variance, from the sums of (x − shift) and its
/// square over `m` samples about each channel's shift (its `mean` field).
pub(super) fn mean_and_variance(
    shifts: &[Channel],
    (shifted, squares): (&[f64], &[f64]),
    m: f64,
) -> (Vec<f32>, Vec<f32>) {
    let mean = (0..shifts.len())
        .map(|ch| (shifts[ch].mean as f64 + shifted[ch] / m) as f32)
        .collect();
    let variance = (0..shifts.len())
        .map(|ch| {
            let d = shifted[ch] / m;
            (squares[ch] / m - d * d).max(0.0) as f32
        })
        .collect();
    (mean, variance)
}

/// [`NormOps::norm_train_backward`], with ReLU known at compile time so that its passes hold
/// no branch on it and vectorise (3× faster on the sparse backbones' [M, C] rows).
fn train_backward<const ACTIVATE: bool>(
    x: FlexTensor,
    (gamma, beta, mean, variance, epsilon): (FlexTensor, FlexTensor, FlexTensor, FlexTensor, f64),
    grad: FlexTensor,
) -> (FlexTensor, FlexTensor, FlexTensor) {
    let planes = Planes::new(x);
    let (c, inner) = (planes.channels, planes.inner);
    let mut channels = Channel::all(&vector(&mean), &vector(&variance), &gamma, &beta, epsilon);
    let grads = Planes::new(grad);
    let (sum_grad, sum_grad_hat) =
        channel_sums(&planes, &grads, &channels, GradientSums::<ACTIVATE>);
    let m = planes.count();
    for (k, (s, sh)) in channels.iter_mut().zip(sum_grad.iter().zip(&sum_grad_hat)) {
        k.mean_grad = (s / m) as f32;
        k.mean_grad_hat = (sh / m) as f32;
    }
    let mut x_grad = flex_op::writable(grads.data);
    map_samples(
        &mut x_grad,
        Some(&planes),
        (c, inner),
        &channels,
        |x, g, k| {
            let d = k.passed(x, g, ACTIVATE);
            k.gamma * k.inv_std * (d - k.mean_grad - k.hat(x) * k.mean_grad_hat)
        },
    );
    let to_f32 = |v: Vec<f64>| v.into_iter().map(|s| s as f32).collect::<Vec<_>>();
    (
        x_grad,
        flex_vector(to_f32(sum_grad_hat)),
        flex_vector(to_f32(sum_grad)),
    )
}

#[derive(Debug)]
struct NormTrainBackward;

impl<B: NormOps> Backward<B, 3> for NormTrainBackward {
    /// x, gamma, beta, batch mean, batch variance, epsilon, activate.
    type State = (
        FloatTensor<B>,
        FloatTensor<B>,
        FloatTensor<B>,
        FloatTensor<B>,
        FloatTensor<B>,
        f64,
        bool,
    );

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        profile::operation(NAME, || {
            let [node_x, node_gamma, node_beta] = ops.parents;
            let grad = grads.consume::<B>(&ops.node);
            let (x, gamma, beta, mean, variance, epsilon, activate) = ops.state;
            let (x_grad, gamma_grad, beta_grad) =
                B::norm_train_backward(x, gamma, beta, mean, variance, epsilon, activate, grad);
            for (node, value) in [
                (node_x, x_grad),
                (node_gamma, gamma_grad),
                (node_beta, beta_grad),
            ] {
                if let Some(node) = node {
                    grads.register::<B>(node.id, value);
                }
            }
        })
    }
}

impl<B: NormOps, C: CheckpointStrategy> NormOps for Autodiff<B, C> {
    fn norm_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        activate: bool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (px, pg, pb) = (
            x.primitive().clone(),
            gamma.primitive().clone(),
            beta.primitive().clone(),
        );
        let (out, mean, variance) =
            B::norm_train(px.clone(), pg.clone(), pb.clone(), epsilon, activate);
        let constant = |t: FloatTensor<B>| <Self as burn::backend::AutodiffBackend>::from_inner(t);
        let out = match NormTrainBackward
            .prepare::<C>([x.node(), gamma.node(), beta.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish(
                (
                    px,
                    pg,
                    pb,
                    mean.clone(),
                    variance.clone(),
                    epsilon,
                    activate,
                ),
                out,
            ),
            OpsKind::UnTracked(prep) => prep.finish(out),
        };
        (out, constant(mean), constant(variance))
    }

    fn norm_train_backward(
        _x: FloatTensor<Self>,
        _gamma: FloatTensor<Self>,
        _beta: FloatTensor<Self>,
        _mean: FloatTensor<Self>,
        _variance: FloatTensor<Self>,
        _epsilon: f64,
        _activate: bool,
        _grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        unreachable!("the backward of the fused batch norm is not differentiated again")
    }

    fn norm_eval(
        _x: FloatTensor<Self>,
        _gamma: FloatTensor<Self>,
        _beta: FloatTensor<Self>,
        _mean: FloatTensor<Self>,
        _variance: FloatTensor<Self>,
        _epsilon: f64,
        _activate: bool,
    ) -> FloatTensor<Self> {
        unreachable!("batch_norm normalises by running statistics off the autodiff device only")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::flex_op::test_tensors::{assert_fused_equals_composed, random, vector};
    use burn::module::{Module, Param};
    use burn::nn::BatchNormConfig;
    use burn::tensor::Device;

    /// Output, input gradient, gamma and beta gradients and running statistics after one
    /// training step, then the inference output, for the fused or the composed path. The
    /// inputs come from seeded local generators: the device's generator is one per process,
    /// and tests running beside this one would draw from it between the two paths' runs.
    fn run<const D: usize>(shape: [usize; D], activate: bool, fuse: bool) -> Vec<Tensor<1>> {
        let device = Device::flex();
        let train = device.clone().autodiff();
        let channels = shape[1];
        let mut bn = BatchNormConfig::new(channels).init(&train);
        bn.gamma = Param::from_tensor(random([channels], 31, &train) * 1.5);
        bn.beta = Param::from_tensor(random([channels], 32, &train) * 0.5);
        let x = random(shape, 33, &device) * 2.0 + 0.7;
        let weights = random(shape, 34, &device);
        let xt = Tensor::<D>::from_inner(x.clone()).require_grad();
        let norm = |bn: &BatchNorm, x| {
            if fuse {
                fused_norm(bn, x, activate)
            } else {
                composed(bn, x, activate)
            }
        };
        let y = norm(&bn, xt.clone());
        let grads = (y.clone() * Tensor::from_inner(weights)).sum().backward();
        let flat = |t: Tensor<D>| t.reshape([shape.iter().product::<usize>()]);
        let eval = bn.valid();
        let inference = norm(&eval, x);
        vec![
            flat(y.inner()),
            flat(xt.grad(&grads).unwrap()),
            bn.gamma.grad(&grads).unwrap(),
            bn.beta.grad(&grads).unwrap(),
            bn.running_mean.value().inner(),
            bn.running_var.value().inner(),
            flat(inference),
        ]
    }

    fn agree<const D: usize>(shape: [usize; D], activate: bool) {
        let names = [
            "output",
            "x grad",
            "gamma grad",
            "beta grad",
            "running mean",
            "running var",
            "inference",
        ];
        for ((fused, composed), name) in run(shape, activate, true)
            .into_iter()
            .zip(run(shape, activate, false))
            .zip(names)
        {
            assert_fused_equals_composed(
                &vector(fused),
                &vector(composed),
                &format!("{shape:?} relu={activate} {name}"),
            );
        }
    }

    #[test]
    fn fused_norm_equals_burns_composition_forward_and_backward() {
        agree([4, 6, 33], true);
        agree([4, 6, 33], false);
        agree([57, 5], true);
        agree([57, 5], false);
        agree([2, 3, 4, 5], true);
        // Several tasks per pass, and rows that do not fill the vector lanes.
        agree([3, 7, 2001], true);
        agree([5003, 3], true);
        // [M, C] rows wider than a vector and not a whole number of vectors.
        agree([300, 37], true);
        agree([300, 37], false);
        agree([1000, 64], true);
    }

    #[test]
    fn only_non_empty_f32_flex_tensors_are_fused() {
        let x = Tensor::<3>::zeros([2, 3, 4], &Device::flex());
        assert!(fusable(&x));
        assert!(fusable(&Tensor::<3>::zeros(
            [2, 3, 4],
            &Device::flex().autodiff()
        )));
        #[allow(deprecated)]
        let ndarray = Device::ndarray();
        assert!(!fusable(&Tensor::<3>::zeros([2, 3, 4], &ndarray)));
        assert!(!fusable(&Tensor::<3>::zeros([0, 3, 4], &Device::flex())));
    }
}
