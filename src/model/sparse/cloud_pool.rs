//! Per-cloud pooling of a sparse tensor's rows as flex operations, forward and backward:
//! generalised-mean pooling (MinkLoc3D) and the maximum (LoGG3D-Net).
//!
//! GeM is (mean of max(x, ε)^p)^(1/p) per cloud with a learnable p. Burn composes it from a
//! clamp, a logarithm, a product, an exponential and an index-add into the clouds, then a
//! division, a logarithm and an exponential; on flex that was a quarter of minkloc3d-small's
//! inference (`ccl bench --profile`). Here its forward is one pass that sums each cloud's
//! powers (clouds in parallel), and its backward two: each cloud's sums again, then every
//! row's gradient (rows in parallel). The maximum was composed by padding every cloud's rows
//! into a dense block (a copy and a gather of all rows, then the reduction); here it is one
//! pass over each cloud's rows, and its backward one pass that finds each maximum's row again
//! and one that writes the rows' gradients. Other backends and dtypes take the compositions
//! ([`super::pool`]); both give the same numbers (tests there).

use crate::model::flex_op::{contiguous, dims, owned, values};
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

    /// The gradients of x and p from the forward's `output` and its `grad`.
    fn gem_backward(
        x: FloatTensor<Self>,
        p: FloatTensor<Self>,
        eps: f64,
        clouds: Arc<CloudRows>,
        output: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);
}

/// Per channel of one cloud, Σ v and Σ v·ln x' over its rows, x' = max(x, eps), v = x'^p
/// (computed as exp(p·ln x'), as the composition does).
fn cloud_sums(xs: &[f32], c: usize, rows: &[usize], p: f32, eps: f32) -> (Vec<f64>, Vec<f64>) {
    let (mut powers, mut logs) = (vec![0.0f64; c], vec![0.0f64; c]);
    for &r in rows {
        for ((s, t), &x) in powers
            .iter_mut()
            .zip(&mut logs)
            .zip(&xs[r * c..(r + 1) * c])
        {
            let l = x.max(eps).ln();
            let v = (l * p).exp();
            *s += v as f64;
            *t += (v * l) as f64;
        }
    }
    (powers, logs)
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
        let mut out = vec![0.0f32; clouds.rows.len() * c];
        out.par_chunks_mut(c)
            .zip(&clouds.rows)
            .for_each(|(out, rows)| {
                let (powers, _) = cloud_sums(xs, c, rows, p, eps);
                let n = rows.len().max(1) as f64;
                for (o, s) in out.iter_mut().zip(powers) {
                    *o = (((s / n) as f32).ln() / p).exp();
                }
            });
        owned(out, Shape::new([clouds.rows.len(), c]))
    }

    fn gem_backward(
        x: FlexTensor,
        p: FlexTensor,
        eps: f64,
        clouds: Arc<CloudRows>,
        output: FlexTensor,
        grad: FlexTensor,
    ) -> (FlexTensor, FlexTensor) {
        let (x, output, grad) = (contiguous(x), contiguous(output), contiguous(grad));
        let [m, c] = dims(&x)[..] else {
            unreachable!("GeM pools [M, C] rows")
        };
        let (xs, ys, gs) = (values(&x), values(&output), values(&grad));
        let (p, eps) = (scalar(&p), eps as f32);
        // y = mean^(1/p), mean = s / n, s = Σ v: ∂y/∂x = y · x'^(p−1) / s where x ≥ eps, and
        // ∂y/∂p = y · (Σ v·ln x' / (p·s) − ln(mean) / p²).
        let per_cloud: Vec<(Vec<f32>, f64)> = clouds
            .rows
            .par_iter()
            .enumerate()
            .map(|(b, rows)| {
                let (powers, logs) = cloud_sums(xs, c, rows, p, eps);
                let n = rows.len().max(1) as f64;
                let (y, g) = (&ys[b * c..(b + 1) * c], &gs[b * c..(b + 1) * c]);
                let mut p_grad = 0.0f64;
                let scale = (0..c)
                    .map(|ch| {
                        let gy = (g[ch] * y[ch]) as f64;
                        let (s, t) = (powers[ch], logs[ch]);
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
            .for_each(|((dx, xr), &b)| {
                let scale = &per_cloud[b].0;
                for ((d, &x), &k) in dx.iter_mut().zip(xr).zip(scale) {
                    if x >= eps {
                        let v = (x.ln() * p).exp();
                        *d = k * v / x;
                    }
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
        profile::operation(super::pool::POOLING, || {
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
    /// x, p, eps, the clouds' rows, the output.
    type State = (
        FloatTensor<B>,
        FloatTensor<B>,
        f64,
        Arc<CloudRows>,
        FloatTensor<B>,
    );

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        profile::operation(super::pool::POOLING, || {
            let [node_x, node_p] = ops.parents;
            let grad = grads.consume::<B>(&ops.node);
            let (x, p, eps, clouds, output) = ops.state;
            let (x_grad, p_grad) = B::gem_backward(x, p, eps, clouds, output, grad);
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
        let out = B::gem(px.clone(), pp.clone(), eps, clouds.clone());
        match GemBackward
            .prepare::<C>([x.node(), p.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish((px, pp, eps, clouds, out.clone()), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn gem_backward(
        _x: FloatTensor<Self>,
        _p: FloatTensor<Self>,
        _eps: f64,
        _clouds: Arc<CloudRows>,
        _output: FloatTensor<Self>,
        _grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        unreachable!("the backward of the fused GeM is not differentiated again")
    }
}
