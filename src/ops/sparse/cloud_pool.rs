//! Per-cloud pooling of a sparse tensor's rows as flex operations, forward and backward:
//! generalised-mean pooling (MinkLoc3D) and the maximum (LoGG3D-Net).
//!
//! GeM is (mean of max(x, ε)^p)^(1/p) per cloud with a learnable p; Burn composes it from
//! eight element-wise passes and an index-add. Here its forward is one pass that sums each
//! cloud's powers (clouds in parallel), by vectorised logarithms and exponentials
//! ([`cloud_sums`]); when a gradient is wanted it also keeps every value's slope x^(p−1)
//! (in place of x, which the backward then does not need), so the backward is one product
//! per value and no logarithm or exponential.
//! The maximum, composed by padding every cloud's rows into a dense block, is one pass over
//! each cloud's rows here, and its backward one pass that finds each maximum's row and one
//! that writes the gradients. Other backends and dtypes take the compositions
//! ([`super::pool`]); both give the same numbers (tests there).

use crate::ops::flex_op::{contiguous, dims, owned, values};
use crate::ops::log2_exp2::{exp2, log2};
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
use simdeez::prelude::*;
use simdeez::simd_runtime_generate;
use std::sync::Arc;

/// The profile's name for per-cloud pooling, composed or fused.
pub(super) const POOLING: &str = "per-cloud pooling";

/// Which cloud each row belongs to, and each cloud's rows.
#[derive(Debug)]
pub struct CloudRows {
    cloud_of_row: Vec<usize>,
    rows: Vec<Vec<usize>>,
    /// Each row's place when the rows are listed cloud by cloud (the order of GeM's slopes).
    slot_of_row: Vec<usize>,
}

impl CloudRows {
    /// From the cloud of every row, for `clouds` clouds.
    pub fn new(cloud_of_row: Vec<usize>, clouds: usize) -> CloudRows {
        let mut rows = vec![vec![]; clouds];
        for (r, &b) in cloud_of_row.iter().enumerate() {
            rows[b].push(r);
        }
        let mut slot_of_row = vec![0; cloud_of_row.len()];
        for (slot, &r) in rows.iter().flatten().enumerate() {
            slot_of_row[r] = slot;
        }
        CloudRows {
            cloud_of_row,
            rows,
            slot_of_row,
        }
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
    Tensor::from_dispatch(<burn::backend::Dispatch as CloudPoolOps>::gem(
        x.into_dispatch(),
        p.into_dispatch(),
        eps,
        clouds,
    ))
}

/// The fused operations. Only flex implements them (and autodiff over flex).
#[backend_extension(Flex, Autodiff)]
pub trait CloudPoolOps: Backend {
    /// Each cloud's (mean of max(x, eps)^p)^(1/p), [B, C].
    fn gem(
        x: FloatTensor<Self>,
        p: FloatTensor<Self>,
        eps: f64,
        clouds: Arc<CloudRows>,
    ) -> FloatTensor<Self>;

    /// [`CloudPoolOps::gem`] and what its backward takes from it, so that the backward
    /// computes no power again: the output; Σ v and Σ v·ln x' over each cloud's rows
    /// (x' = max(x, eps), v = x'^p), [2, B, C]; and the slopes, x'^(p−1) where x ≥ eps and 0
    /// elsewhere, [M, C], the rows listed cloud by cloud (in [`CloudRows`]' slots).
    fn gem_for_backward(
        x: FloatTensor<Self>,
        p: FloatTensor<Self>,
        eps: f64,
        clouds: Arc<CloudRows>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);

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

    /// The gradients of x and p from [`CloudPoolOps::gem_for_backward`]'s `output`, `sums`
    /// and `slopes`, and the output's `grad`.
    fn gem_backward(
        p: FloatTensor<Self>,
        clouds: Arc<CloudRows>,
        output: FloatTensor<Self>,
        sums: FloatTensor<Self>,
        slopes: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);
}

/// Rows whose sums [`cloud_sums`] adds in f32 before it adds them to its f64 totals.
const GROUP: usize = 32;

simd_runtime_generate!(
    /// Per channel of one cloud, Σ v and Σ v·ln x' over its rows (x' = max(x, eps),
    /// v = x'^p = 2^(p·log2 x')), in f32 over groups of [`GROUP`] rows, the groups added in
    /// f64; when `slopes` is given (the cloud's rows in order, [rows, C]), each value's slope
    /// x'^(p−1) = v / x' where x ≥ eps (0 elsewhere) into it. Row by row, a vector of
    /// channels at a time, at the widest vectors the CPU has (chosen at run time; a portable
    /// build of `wide` has SSE2's four lanes only): the logarithms and exponentials
    /// ([`crate::ops::log2_exp2`]) are most of the fused GeM's time.
    fn cloud_sums(
        xs: &[f32],
        c: usize,
        rows: &[usize],
        p: f32,
        eps: f32,
        slopes: Option<&mut [f32]>,
    ) -> (Vec<f64>, Vec<f64>) {
        let mut slopes = slopes;
        let (mut powers, mut log_sums) = (vec![0.0f64; c], vec![0.0f64; c]);
        let (mut group_powers, mut group_logs) = (vec![0.0f32; c], vec![0.0f32; c]);
        let lanes = S::Vf32::WIDTH;
        let whole = c - c % lanes;
        let (pv, epsv) = (S::Vf32::set1(p), S::Vf32::set1(eps));
        for (g, group) in rows.chunks(GROUP).enumerate() {
            group_powers.fill(0.0);
            group_logs.fill(0.0);
            for (j, &r) in group.iter().enumerate() {
                let row = &xs[r * c..(r + 1) * c];
                let mut slope = slopes
                    .as_deref_mut()
                    .map(|s| &mut s[(g * GROUP + j) * c..][..c]);
                for at in (0..whole).step_by(lanes) {
                    let x = S::Vf32::load_from_slice(&row[at..]);
                    let log2 = log2::<S>(x.max(epsv));
                    let v = exp2::<S>(log2 * pv);
                    let s = S::Vf32::load_from_slice(&group_powers[at..]) + v;
                    let t = S::Vf32::load_from_slice(&group_logs[at..]) + v * log2;
                    s.copy_to_slice(&mut group_powers[at..]);
                    t.copy_to_slice(&mut group_logs[at..]);
                    if let Some(slope) = slope.as_deref_mut() {
                        let value = x.cmp_gte(epsv).blendv(S::Vf32::zeroes(), v / x);
                        value.copy_to_slice(&mut slope[at..]);
                    }
                }
                for ch in whole..c {
                    let x = row[ch];
                    let log2 = x.max(eps).log2();
                    let v = (log2 * p).exp2();
                    group_powers[ch] += v;
                    group_logs[ch] += v * log2;
                    if let Some(slope) = slope.as_deref_mut() {
                        slope[ch] = if x >= eps { v / x } else { 0.0 };
                    }
                }
            }
            for ch in 0..c {
                powers[ch] += group_powers[ch] as f64;
                log_sums[ch] += group_logs[ch] as f64 * std::f64::consts::LN_2;
            }
        }
        (powers, log_sums)
    }
);

/// Each cloud's GeM from its sums, [B, C], and the sums as [`CloudPoolOps::gem_for_backward`]
/// gives them.
fn pooled(
    clouds: &CloudRows,
    c: usize,
    p: f32,
    per_cloud: &[(Vec<f64>, Vec<f64>)],
) -> (FlexTensor, FlexTensor) {
    let b = clouds.rows.len();
    let mut out = Vec::with_capacity(b * c);
    let mut sums = vec![0.0f32; 2 * b * c];
    let (powers, logs) = sums.split_at_mut(b * c);
    for (k, (rows, (s, t))) in clouds.rows.iter().zip(per_cloud).enumerate() {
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

    fn gem(x: FlexTensor, p: FlexTensor, eps: f64, clouds: Arc<CloudRows>) -> FlexTensor {
        let x = contiguous(x);
        let c = dims(&x)[1];
        let (xs, p, eps) = (values(&x), scalar(&p), eps as f32);
        let per_cloud: Vec<_> = clouds
            .rows
            .par_iter()
            .map(|rows| cloud_sums(xs, c, rows, p, eps, None))
            .collect();
        pooled(&clouds, c, p, &per_cloud).0
    }

    fn gem_for_backward(
        x: FlexTensor,
        p: FlexTensor,
        eps: f64,
        clouds: Arc<CloudRows>,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let x = contiguous(x);
        let [m, c] = dims(&x)[..] else {
            unreachable!("GeM pools [M, C] rows")
        };
        let (xs, p, eps) = (values(&x), scalar(&p), eps as f32);
        let mut slopes = vec![0.0f32; m * c];
        let mut rest = &mut slopes[..];
        let mut cloud_slopes = Vec::with_capacity(clouds.rows.len());
        for rows in &clouds.rows {
            let (this, after) = rest.split_at_mut(rows.len() * c);
            cloud_slopes.push(this);
            rest = after;
        }
        let per_cloud: Vec<_> = clouds
            .rows
            .par_iter()
            .zip(cloud_slopes)
            .map(|(rows, slopes)| cloud_sums(xs, c, rows, p, eps, Some(slopes)))
            .collect();
        let (output, sums) = pooled(&clouds, c, p, &per_cloud);
        (output, sums, owned(slopes, Shape::new([m, c])))
    }

    fn gem_backward(
        p: FlexTensor,
        clouds: Arc<CloudRows>,
        output: FlexTensor,
        sums: FlexTensor,
        slopes: FlexTensor,
        grad: FlexTensor,
    ) -> (FlexTensor, FlexTensor) {
        let (output, sums) = (contiguous(output), contiguous(sums));
        let (slopes, grad) = (contiguous(slopes), contiguous(grad));
        let [m, c] = dims(&slopes)[..] else {
            unreachable!("GeM pools [M, C] rows")
        };
        let (ys, gs, slope) = (values(&output), values(&grad), values(&slopes));
        let (powers, logs) = values(&sums).split_at(ys.len());
        let p = scalar(&p) as f64;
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
                        p_grad += gy * (t / (p * s) - (s / n).ln() / p.powi(2));
                        (gy / s) as f32
                    })
                    .collect();
                (scale, p_grad)
            })
            .collect();
        let mut x_grad = vec![0.0f32; m * c];
        x_grad.par_chunks_mut(c).enumerate().for_each(|(r, dx)| {
            let scale = &per_cloud[clouds.cloud_of_row[r]].0;
            let slope = &slope[clouds.slot_of_row[r] * c..][..c];
            for ((d, &k), &w) in dx.iter_mut().zip(scale).zip(slope) {
                *d = k * w;
            }
        });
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
    /// p, the clouds' rows, what the forward left (its output, sums and slopes).
    type State = (
        FloatTensor<B>,
        Arc<CloudRows>,
        (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>),
    );

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        profile::operation(POOLING, || {
            let [node_x, node_p] = ops.parents;
            let grad = grads.consume::<B>(&ops.node);
            let (p, clouds, (output, sums, slopes)) = ops.state;
            let (x_grad, p_grad) = B::gem_backward(p, clouds, output, sums, slopes, grad);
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
    ) -> FloatTensor<Self> {
        let (px, pp) = (x.primitive().clone(), p.primitive().clone());
        match GemBackward
            .prepare::<C>([x.node(), p.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let parts = B::gem_for_backward(px, pp.clone(), eps, clouds.clone());
                let output = parts.0.clone();
                prep.finish((pp, clouds, parts), output)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::gem(px, pp, eps, clouds)),
        }
    }

    fn gem_for_backward(
        _x: FloatTensor<Self>,
        _p: FloatTensor<Self>,
        _eps: f64,
        _clouds: Arc<CloudRows>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        unreachable!("the autodiff GeM keeps its inner backend's parts itself")
    }

    fn gem_backward(
        _p: FloatTensor<Self>,
        _clouds: Arc<CloudRows>,
        _output: FloatTensor<Self>,
        _sums: FloatTensor<Self>,
        _slopes: FloatTensor<Self>,
        _grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        unreachable!("the backward of the fused GeM is not differentiated again")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The widest vectors this CPU has (chosen at run time) give the sums and slopes that
    /// one value at a time does, including the channels past the last whole vector.
    #[test]
    fn every_vector_width_gives_the_scalar_sums() {
        let (m, c) = (70, 37);
        let xs: Vec<f32> = (0..m * c)
            .map(|i| ((i * 7919) % 1000) as f32 / 400.0 - 0.5)
            .collect();
        let rows: Vec<usize> = (0..m).rev().step_by(2).collect();
        for p in [3.0, 1.7] {
            let (mut wide, mut narrow) = (vec![0.0; rows.len() * c], vec![0.0; rows.len() * c]);
            let fast = cloud_sums(&xs, c, &rows, p, 1e-6, Some(&mut wide));
            let scalar = cloud_sums_scalar(&xs, c, &rows, p, 1e-6, Some(&mut narrow));
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-5 * (1.0 + b.abs());
            for (a, b) in [(&fast.0, &scalar.0), (&fast.1, &scalar.1)] {
                assert!(a.iter().zip(b).all(|(&a, &b)| close(a, b)), "p {p}");
            }
            let slopes = wide.iter().zip(&narrow);
            assert!(
                slopes.into_iter().all(|(&a, &b)| close(a as f64, b as f64)),
                "p {p}"
            );
            assert!(narrow.contains(&0.0) && narrow.iter().any(|&s| s > 1.0));
        }
    }
}
