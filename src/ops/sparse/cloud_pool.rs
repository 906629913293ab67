//! Per-cloud pooling of a sparse tensor's rows as flex operations, forward and backward:
//! generalised-mean pooling (MinkLoc3D) and the maximum (LoGG3D-Net).
//!
//! GeM is (mean of max(x, ε)^p)^(1/p) per cloud with a learnable p; Burn composes it from
//! eight element-wise passes and an index-add. Here its forward is one pass that sums each
//! cloud's powers (clouds in parallel), its backward two (each cloud's sums again, then every
//! row's gradient), the powers by vectorised logarithms and exponentials ([`row_powers`]).
//! The maximum, composed by padding every cloud's rows into a dense block, is one pass over
//! each cloud's rows here, and its backward one pass that finds each maximum's row and one
//! that writes the gradients. Other backends and dtypes take the compositions
//! ([`super::pool`]); both give the same numbers (tests there).

use crate::ops::flex_op::{contiguous, dims, owned, values};
use crate::profile;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Flex};
use burn::tensor::{Shape, Tensor};
use rayon::prelude::*;
use std::sync::Arc;
use wide::f32x8;

/// The profile's name for per-cloud pooling, composed or fused.
pub(super) const POOLING: &str = "per-cloud pooling";

/// Which cloud each row belongs to, and each cloud's rows.
#[derive(Debug)]
pub struct CloudRows {
    cloud_of_row: Vec<usize>,
    rows: Vec<Vec<usize>>,
}

impl CloudRows {
    /// From the cloud of every row, for `clouds` clouds.
    pub fn new(cloud_of_row: Vec<usize>, clouds: usize) -> CloudRows {
        let mut rows = vec![vec![]; clouds];
        for (r, &b) in cloud_of_row.iter().enumerate() {
            rows[b].push(r);
        }
        CloudRows { cloud_of_row, rows }
    }

    /// Each cloud's rows, in order.
    pub fn rows(&self) -> &[Vec<usize>] {
        &self.rows
    }
}

/// The maximum of each cloud's rows: x [M, C] → [B, C].
pub fn cloud_max(x: Tensor<2>, clouds: Arc<CloudRows>) -> Tensor<2> {
    Tensor::from_dispatch(<burn::backend::Dispatch as CloudPoolOps>::cloud_max(
        x.into_dispatch(),
        clouds,
    ))
}

/// GeM of each cloud's rows: x [M, C] → [B, C], `p` [1].
pub fn gem(x: Tensor<2>, p: Tensor<1>, eps: f64, clouds: Arc<CloudRows>) -> Tensor<2> {
    let (out, _sums) = <burn::backend::Dispatch as CloudPoolOps>::gem(
        x.into_dispatch(),
        p.into_dispatch(),
        eps,
        clouds,
    );
    Tensor::from_dispatch(out)
}

/// The fused operations. Only flex implements them (and autodiff over flex).
#[backend_extension(Flex, Autodiff)]
pub trait CloudPoolOps: Backend {
    /// Each cloud's (mean of max(x, eps)^p)^(1/p), [B, C], and the sums the backward takes
    /// from it, [2, B, C]: Σ v and Σ v·ln x' over each cloud's rows (x' = max(x, eps),
    /// v = x'^p), so that the backward computes the powers once, not twice.
    fn gem(
        x: FloatTensor<Self>,
        p: FloatTensor<Self>,
        eps: f64,
        clouds: Arc<CloudRows>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);

    /// Each cloud's maximum of every channel, [B, C] (−∞ for a cloud without rows).
    fn cloud_max(x: FloatTensor<Self>, clouds: Arc<CloudRows>) -> FloatTensor<Self>;

    /// The gradient of x from the maxima `output` and their `grad`: each maximum's gradient
    /// goes to the first of its cloud's rows that holds it.
    fn cloud_max_backward(
        x: FloatTensor<Self>,
        clouds: Arc<CloudRows>,
        output: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self>;

    /// The gradients of x and p from the forward's `output`, its `sums` and the output's
    /// `grad`.
    fn gem_backward(
        x: FloatTensor<Self>,
        p: FloatTensor<Self>,
        pooling: (f64, Arc<CloudRows>),
        output: FloatTensor<Self>,
        sums: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);
}

/// Values per vector of [`row_powers`].
const LANES: usize = 8;

/// Rows whose sums [`cloud_sums`] adds in f32 before it adds them to its f64 totals.
const GROUP: usize = 32;

/// For every x of a row, x' = max(x, eps), its logarithm l and v = x'^p, computed as
/// exp(p·ln x') (as the composition does), into `v` and `l`. `wide`'s vectorised logarithm
/// and exponential: libm's scalar `expf` and `logf` were most of the fused GeM's time.
fn row_powers(row: &[f32], (p, eps): (f32, f32), v: &mut [f32], l: &mut [f32]) {
    let power = |x: [f32; LANES]| {
        let ln = f32x8::new(x).max(f32x8::splat(eps)).ln();
        ((ln * f32x8::splat(p)).exp().to_array(), ln.to_array())
    };
    let chunks = row.chunks_exact(LANES);
    let tail = chunks.remainder();
    for ((x, v), l) in chunks
        .zip(v.chunks_exact_mut(LANES))
        .zip(l.chunks_exact_mut(LANES))
    {
        let (pv, pl) = power(x.try_into().expect("a chunk of LANES values"));
        v.copy_from_slice(&pv);
        l.copy_from_slice(&pl);
    }
    if !tail.is_empty() {
        // The last values, padded with ones, so that they take the same arithmetic.
        let mut x = [1.0; LANES];
        x[..tail.len()].copy_from_slice(tail);
        let (pv, pl) = power(x);
        let start = row.len() - tail.len();
        v[start..].copy_from_slice(&pv[..tail.len()]);
        l[start..].copy_from_slice(&pl[..tail.len()]);
    }
}

/// GeM's gradient of one row, `scale` · x^(p−1) where x ≥ eps and 0 elsewhere, into `dx`:
/// the power as exp((p − 1)·ln x), vectorised as [`row_powers`], mask and product included.
fn row_gradient(row: &[f32], scale: &[f32], (p, eps): (f32, f32), dx: &mut [f32]) {
    let gradient = |x: [f32; LANES], k: [f32; LANES]| {
        let (x, eps) = (f32x8::new(x), f32x8::splat(eps));
        let slope = (x.max(eps).ln() * f32x8::splat(p - 1.0)).exp() * f32x8::new(k);
        x.simd_ge(eps).bitselect(slope, f32x8::ZERO).to_array()
    };
    let chunks = row.chunks_exact(LANES);
    let tail = chunks.remainder();
    for ((x, k), d) in chunks
        .zip(scale.chunks_exact(LANES))
        .zip(dx.chunks_exact_mut(LANES))
    {
        let lanes = |v: &[f32]| v.try_into().expect("a chunk of LANES values");
        d.copy_from_slice(&gradient(lanes(x), lanes(k)));
    }
    if !tail.is_empty() {
        let start = row.len() - tail.len();
        let (mut x, mut k) = ([1.0; LANES], [0.0; LANES]);
        x[..tail.len()].copy_from_slice(tail);
        k[..tail.len()].copy_from_slice(&scale[start..]);
        dx[start..].copy_from_slice(&gradient(x, k)[..tail.len()]);
    }
}

/// Per channel of one cloud, Σ v and Σ v·ln x' over its rows ([`row_powers`]), in f32 over
/// groups of [`GROUP`] rows, the groups added in f64.
fn cloud_sums(xs: &[f32], c: usize, rows: &[usize], power: (f32, f32)) -> (Vec<f64>, Vec<f64>) {
    let (mut powers, mut log_sums) = (vec![0.0f64; c], vec![0.0f64; c]);
    let (mut v, mut l) = (vec![0.0f32; c], vec![0.0f32; c]);
    let (mut group_powers, mut group_logs) = (vec![0.0f32; c], vec![0.0f32; c]);
    for group in rows.chunks(GROUP) {
        group_powers.fill(0.0);
        group_logs.fill(0.0);
        for &r in group {
            row_powers(&xs[r * c..(r + 1) * c], power, &mut v, &mut l);
            for (((s, t), &v), &l) in group_powers.iter_mut().zip(&mut group_logs).zip(&v).zip(&l) {
                *s += v;
                *t += v * l;
            }
        }
        powers
            .iter_mut()
            .zip(&group_powers)
            .for_each(|(s, &g)| *s += g as f64);
        log_sums
            .iter_mut()
            .zip(&group_logs)
            .for_each(|(s, &g)| *s += g as f64);
    }
    (powers, log_sums)
}

fn scalar(t: &FlexTensor) -> f32 {
    values(&contiguous(t.clone()))[0]
}

impl CloudPoolOps for Flex {
    fn cloud_max(x: FlexTensor, clouds: Arc<CloudRows>) -> FlexTensor {
        let x = contiguous(x);
        let c = dims(&x)[1];
        let xs = values(&x);
        let mut out = vec![f32::NEG_INFINITY; clouds.rows.len() * c];
        out.par_chunks_mut(c)
            .zip(&clouds.rows)
            .for_each(|(out, rows)| {
                for &r in rows {
                    for (o, &x) in out.iter_mut().zip(&xs[r * c..(r + 1) * c]) {
                        *o = o.max(x);
                    }
                }
            });
        owned(out, Shape::new([clouds.rows.len(), c]))
    }

    fn cloud_max_backward(
        x: FlexTensor,
        clouds: Arc<CloudRows>,
        output: FlexTensor,
        grad: FlexTensor,
    ) -> FlexTensor {
        let (x, output, grad) = (contiguous(x), contiguous(output), contiguous(grad));
        let [m, c] = dims(&x)[..] else {
            unreachable!("a per-cloud maximum pools [M, C] rows")
        };
        let (xs, ys, gs) = (values(&x), values(&output), values(&grad));
        // Each maximum's row: the first of its cloud's rows holding it.
        let winners: Vec<Vec<usize>> = clouds
            .rows
            .par_iter()
            .enumerate()
            .map(|(b, rows)| {
                let y = &ys[b * c..(b + 1) * c];
                let mut winner = vec![usize::MAX; c];
                for &r in rows.iter().rev() {
                    for ((w, &x), &y) in winner.iter_mut().zip(&xs[r * c..(r + 1) * c]).zip(y) {
                        if x == y {
                            *w = r;
                        }
                    }
                }
                winner
            })
            .collect();
        let mut x_grad = vec![0.0f32; m * c];
        x_grad
            .par_chunks_mut(c)
            .enumerate()
            .zip(&clouds.cloud_of_row)
            .for_each(|((r, dx), &b)| {
                let g = &gs[b * c..(b + 1) * c];
                for ((d, &w), &g) in dx.iter_mut().zip(&winners[b]).zip(g) {
                    if w == r {
                        *d = g;
                    }
                }
            });
        owned(x_grad, Shape::new([m, c]))
    }

    fn gem(
        x: FlexTensor,
        p: FlexTensor,
        eps: f64,
        clouds: Arc<CloudRows>,
    ) -> (FlexTensor, FlexTensor) {
        let x = contiguous(x);
        let (b, c) = (clouds.rows.len(), dims(&x)[1]);
        let (xs, p, eps) = (values(&x), scalar(&p), eps as f32);
        let per_cloud: Vec<(Vec<f64>, Vec<f64>)> = clouds
            .rows
            .par_iter()
            .map(|rows| cloud_sums(xs, c, rows, (p, eps)))
            .collect();
        let mut out = Vec::with_capacity(b * c);
        let mut sums = vec![0.0f32; 2 * b * c];
        let (powers, logs) = sums.split_at_mut(b * c);
        for (k, (rows, (s, t))) in clouds.rows.iter().zip(&per_cloud).enumerate() {
            let n = rows.len().max(1) as f64;
            out.extend(s.iter().map(|&s| (((s / n) as f32).ln() / p).exp()));
            let at = k * c..(k + 1) * c;
            powers[at.clone()]
                .iter_mut()
                .zip(s)
                .for_each(|(o, &s)| *o = s as f32);
            logs[at].iter_mut().zip(t).for_each(|(o, &t)| *o = t as f32);
        }
        (
            owned(out, Shape::new([b, c])),
            owned(sums, Shape::new([2, b, c])),
        )
    }

    fn gem_backward(
        x: FlexTensor,
        p: FlexTensor,
        pooling: (f64, Arc<CloudRows>),
        output: FlexTensor,
        sums: FlexTensor,
        grad: FlexTensor,
    ) -> (FlexTensor, FlexTensor) {
        let (x, output, grad) = (contiguous(x), contiguous(output), contiguous(grad));
        let (sums, (eps, clouds)) = (contiguous(sums), pooling);
        let [m, c] = dims(&x)[..] else {
            unreachable!("GeM pools [M, C] rows")
        };
        let (xs, ys, gs) = (values(&x), values(&output), values(&grad));
        let (powers, logs) = values(&sums).split_at(ys.len());
        let (p, eps) = (scalar(&p), eps as f32);
        // y = mean^(1/p), mean = s / n, s = Σ v: ∂y/∂x = y · x^(p−1) / s where x ≥ eps, and
        // ∂y/∂p = y · (Σ v·ln x' / (p·s) − ln(mean) / p²).
        let per_cloud: Vec<(Vec<f32>, f64)> = clouds
            .rows
            .par_iter()
            .enumerate()
            .map(|(b, rows)| {
                let n = rows.len().max(1) as f64;
                let (y, g) = (&ys[b * c..(b + 1) * c], &gs[b * c..(b + 1) * c]);
                let mut p_grad = 0.0f64;
                let scale = (0..c)
                    .map(|ch| {
                        let gy = (g[ch] * y[ch]) as f64;
                        let (s, t) = (powers[b * c + ch] as f64, logs[b * c + ch] as f64);
                        p_grad += gy * (t / (p as f64 * s) - (s / n).ln() / (p as f64).powi(2));
                        (gy / s) as f32
                    })
                    .collect();
                (scale, p_grad)
            })
            .collect();
        let mut x_grad = vec![0.0f32; m * c];
        x_grad
            .par_chunks_mut(c)
            .zip(xs.par_chunks(c))
            .zip(&clouds.cloud_of_row)
            .for_each(|((dx, xr), &b)| row_gradient(xr, &per_cloud[b].0, (p, eps), dx));
        // Summed in cloud order, so the result does not depend on how threads split the work.
        let p_grad = per_cloud.iter().map(|(_, g)| g).sum::<f64>() as f32;
        (
            owned(x_grad, Shape::new([m, c])),
            owned(vec![p_grad], Shape::new([1])),
        )
    }
}

#[derive(Debug)]
struct CloudMaxBackward;

impl<B: CloudPoolOps> Backward<B, 1> for CloudMaxBackward {
    /// x, the clouds' rows, the output.
    type State = (FloatTensor<B>, Arc<CloudRows>, FloatTensor<B>);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        profile::operation(POOLING, || {
            let [node_x] = ops.parents;
            let grad = grads.consume::<B>(&ops.node);
            let (x, clouds, output) = ops.state;
            if let Some(node) = node_x {
                grads.register::<B>(node.id, B::cloud_max_backward(x, clouds, output, grad));
            }
        })
    }
}

#[derive(Debug)]
struct GemBackward;

impl<B: CloudPoolOps> Backward<B, 2> for GemBackward {
    /// x, p, (eps, the clouds' rows), the output, the forward's sums.
    type State = (
        FloatTensor<B>,
        FloatTensor<B>,
        (f64, Arc<CloudRows>),
        FloatTensor<B>,
        FloatTensor<B>,
    );

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        profile::operation(POOLING, || {
            let [node_x, node_p] = ops.parents;
            let grad = grads.consume::<B>(&ops.node);
            let (x, p, pooling, output, sums) = ops.state;
            let (x_grad, p_grad) = B::gem_backward(x, p, pooling, output, sums, grad);
            for (node, value) in [(node_x, x_grad), (node_p, p_grad)] {
                if let Some(node) = node {
                    grads.register::<B>(node.id, value);
                }
            }
        })
    }
}

impl<B: CloudPoolOps, C: CheckpointStrategy> CloudPoolOps for Autodiff<B, C> {
    fn cloud_max(x: FloatTensor<Self>, clouds: Arc<CloudRows>) -> FloatTensor<Self> {
        let px = x.primitive().clone();
        let out = B::cloud_max(px.clone(), clouds.clone());
        match CloudMaxBackward
            .prepare::<C>([x.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish((px, clouds, out.clone()), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn cloud_max_backward(
        _x: FloatTensor<Self>,
        _clouds: Arc<CloudRows>,
        _output: FloatTensor<Self>,
        _grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        unreachable!("the backward of the fused per-cloud maximum is not differentiated again")
    }

    fn gem(
        x: FloatTensor<Self>,
        p: FloatTensor<Self>,
        eps: f64,
        clouds: Arc<CloudRows>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (px, pp) = (x.primitive().clone(), p.primitive().clone());
        let (out, sums) = B::gem(px.clone(), pp.clone(), eps, clouds.clone());
        let out = match GemBackward
            .prepare::<C>([x.node(), p.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                prep.finish((px, pp, (eps, clouds), out.clone(), sums.clone()), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(out),
        };
        (
            out,
            <Self as burn::backend::AutodiffBackend>::from_inner(sums),
        )
    }

    fn gem_backward(
        _x: FloatTensor<Self>,
        _p: FloatTensor<Self>,
        _pooling: (f64, Arc<CloudRows>),
        _output: FloatTensor<Self>,
        _sums: FloatTensor<Self>,
        _grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        unreachable!("the backward of the fused GeM is not differentiated again")
    }
}
