//! Scaled dot-product attention, softmax(q kᵀ / √d) v per batch item and head, as one flex
//! operation, forward and backward: the core of LifelongPR's prompt module
//! ([`crate::model::prompt`]), where every point of a cloud attends to 64 query tokens in 4 heads
//! of 2 channels.
//!
//! Composed from Burn's ops it writes and reads the [B, heads, N, 64] scores four times per
//! block through matmuls whose inner dimension is 2. Here each row's scores, their softmax and
//! the weighted values are computed in registers, one batch item and head per task; the
//! weights are kept for the backward, which makes every gradient in one pass over them.
//! (Burn's own `module::attention` is fused on flex for inference only.) Other backends and
//! dtypes take the composition; both give the same numbers (tests below).

use super::flex_op::{self, contiguous, dims, owned, transposed, values};
use super::log2_exp2::exp2;
use crate::profile;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Flex, TensorMetadata};
use burn::tensor::activation::softmax;
use burn::tensor::{Shape, Tensor};
use rayon::prelude::*;
use simdeez::prelude::*;
use simdeez::simd_runtime_generate;
use wide::f32x8;

/// The operation's name in `ccl bench --profile`.
const NAME: &str = "attention";

/// softmax(q kᵀ / √d) v: q [B, H, L, d], k and v [B, H, S, d] → [B, H, L, d].
pub fn attention(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>) -> Tensor<4> {
    profile::operation(NAME, || {
        let ([b, h, l, d], [_, _, s, _]) = (q.dims(), k.dims());
        // q kᵀ, then the weights times v.
        profile::product(b * h * l, d, s);
        profile::product(b * h * l, s, d);
        if flex_op::serves(&q) {
            let (out, _weights) = <burn::backend::Dispatch as AttentionOps>::scaled_attention(
                q.into_dispatch(),
                k.into_dispatch(),
                v.into_dispatch(),
            );
            Tensor::from_dispatch(out)
        } else {
            composed(q, k, v)
        }
    })
}

/// [`attention`] from Burn's tensor ops, on any backend (what `MultiHeadAttention` computes
/// between its projections, without masks or dropout).
fn composed(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>) -> Tensor<4> {
    let d = q.dims()[3];
    softmax(q.matmul(k.transpose()).div_scalar((d as f32).sqrt()), 3).matmul(v)
}

/// The fused operation. Only flex implements it (and autodiff over flex); [`attention`] sends
/// every other backend through the composition.
#[backend_extension(Flex, Autodiff)]
pub trait AttentionOps: Backend {
    /// The context [B, H, L, d] and the attention weights [B, H, L, S] the backward takes.
    fn scaled_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);

    /// The gradients of q, k and v from the forward's `weights` and the context's `grad`.
    fn scaled_attention_backward(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        weights: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

/// [B·H, L, S, d] of a q of [B, H, L, d] and a k and v of [B, H, S, d].
fn sizes(q: &FlexTensor, k: &FlexTensor, v: &FlexTensor) -> [usize; 4] {
    assert_eq!(
        dims(k),
        dims(v),
        "attention's keys and values differ in shape"
    );
    match (&dims(q)[..], &dims(k)[..]) {
        (&[b, h, l, d], &[_, _, s, _]) => [b * h, l, s, d],
        (q, k) => unreachable!("attention takes [B, H, L, d] tensors, got {q:?} and {k:?}"),
    }
}

/// Σ a_i b_i, 8 products at a time.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    let lanes = ca.zip(cb).fold(f32x8::ZERO, |acc, (x, y)| {
        let x = f32x8::new(x.try_into().expect("8 values"));
        acc + x * f32x8::new(y.try_into().expect("8 values"))
    });
    lanes.reduce_add() + tail
}

simd_runtime_generate!(
    /// e^(x − max x) / Σ e^(x − max x) of `row`, in place, as 2^((x − max x)·log2 e) at the
    /// widest vectors the CPU has.
    fn softmax_row(row: &mut [f32]) {
        let peak = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let (lanes, whole) = (S::Vf32::WIDTH, row.len() - row.len() % S::Vf32::WIDTH);
        let (shift, scale) = (S::Vf32::set1(peak), S::Vf32::set1(std::f32::consts::LOG2_E));
        for at in (0..whole).step_by(lanes) {
            let x = S::Vf32::load_from_slice(&row[at..]);
            exp2::<S>((x - shift) * scale).copy_to_slice(&mut row[at..]);
        }
        for x in &mut row[whole..] {
            *x = ((*x - peak) * std::f32::consts::LOG2_E).exp2();
        }
        let total: f32 = row.iter().sum();
        row.iter_mut().for_each(|x| *x /= total);
    }
);

impl AttentionOps for Flex {
    fn scaled_attention(q: FlexTensor, k: FlexTensor, v: FlexTensor) -> (FlexTensor, FlexTensor) {
        let (q, k, v) = (contiguous(q), contiguous(k), contiguous(v));
        let [bh, l, s, d] = sizes(&q, &k, &v);
        let shape = dims(&q);
        let scale = 1.0 / (d as f32).sqrt();
        let (qs, ks, vs) = (values(&q), values(&k), values(&v));
        let mut out = vec![0.0f32; bh * l * d];
        let mut weights = vec![0.0f32; bh * l * s];
        out.par_chunks_mut(l * d)
            .zip(weights.par_chunks_mut(l * s))
            .enumerate()
            .for_each(|(i, (out, weights))| {
                let q = &qs[i * l * d..(i + 1) * l * d];
                let (kt, vt) = (
                    transposed(&ks[i * s * d..], s, d),
                    transposed(&vs[i * s * d..], s, d),
                );
                for ((o, p), qr) in out
                    .chunks_exact_mut(d)
                    .zip(weights.chunks_exact_mut(s))
                    .zip(q.chunks_exact(d))
                {
                    for (c, &qc) in qr.iter().enumerate() {
                        let qc = qc * scale;
                        p.iter_mut()
                            .zip(&kt[c * s..(c + 1) * s])
                            .for_each(|(pj, kj)| *pj += qc * kj);
                    }
                    softmax_row(p);
                    for (c, oc) in o.iter_mut().enumerate() {
                        *oc = dot(p, &vt[c * s..(c + 1) * s]);
                    }
                }
            });
        let mut weights_shape = shape.clone();
        weights_shape[3] = s;
        (
            owned(out, Shape::from(shape)),
            owned(weights, Shape::from(weights_shape)),
        )
    }

    fn scaled_attention_backward(
        q: FlexTensor,
        k: FlexTensor,
        v: FlexTensor,
        weights: FlexTensor,
        grad: FlexTensor,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let (q, k, v) = (contiguous(q), contiguous(k), contiguous(v));
        let (weights, grad) = (contiguous(weights), contiguous(grad));
        let [bh, l, s, d] = sizes(&q, &k, &v);
        let scale = 1.0 / (d as f32).sqrt();
        let (qs, ks, vs, ps, gs) = (
            values(&q),
            values(&k),
            values(&v),
            values(&weights),
            values(&grad),
        );
        let mut dq = vec![0.0f32; bh * l * d];
        let mut dk = vec![0.0f32; bh * s * d];
        let mut dv = vec![0.0f32; bh * s * d];
        dq.par_chunks_mut(l * d)
            .zip(dk.par_chunks_mut(s * d))
            .zip(dv.par_chunks_mut(s * d))
            .enumerate()
            .for_each(|(i, ((dq, dk), dv))| {
                let (q, p, g) = (
                    &qs[i * l * d..(i + 1) * l * d],
                    &ps[i * l * s..(i + 1) * l * s],
                    &gs[i * l * d..(i + 1) * l * d],
                );
                let (kt, vt) = (
                    transposed(&ks[i * s * d..], s, d),
                    transposed(&vs[i * s * d..], s, d),
                );
                // The gradients of k and v as [d, S], like kt and vt.
                let (mut dkt, mut dvt) = (vec![0.0f32; s * d], vec![0.0f32; s * d]);
                let mut ds = vec![0.0f32; s];
                for (((dqr, pr), gr), qr) in dq
                    .chunks_exact_mut(d)
                    .zip(p.chunks_exact(s))
                    .zip(g.chunks_exact(d))
                    .zip(q.chunks_exact(d))
                {
                    // ∂score_j = p_j (g · v_j − Σ_i p_i g · v_i), the softmax's Jacobian.
                    ds.fill(0.0);
                    for (c, &gc) in gr.iter().enumerate() {
                        ds.iter_mut()
                            .zip(&vt[c * s..(c + 1) * s])
                            .for_each(|(x, vj)| *x += gc * vj);
                        dvt[c * s..(c + 1) * s]
                            .iter_mut()
                            .zip(pr)
                            .for_each(|(x, pj)| *x += pj * gc);
                    }
                    let mean = dot(pr, &ds);
                    ds.iter_mut()
                        .zip(pr)
                        .for_each(|(x, pj)| *x = pj * (*x - mean) * scale);
                    for (c, (dqc, &qc)) in dqr.iter_mut().zip(qr).enumerate() {
                        *dqc = dot(&ds, &kt[c * s..(c + 1) * s]);
                        dkt[c * s..(c + 1) * s]
                            .iter_mut()
                            .zip(&ds)
                            .for_each(|(x, dsj)| *x += dsj * qc);
                    }
                }
                dk.copy_from_slice(&transposed(&dkt, d, s));
                dv.copy_from_slice(&transposed(&dvt, d, s));
            });
        let (qshape, kshape) = (dims(&q), dims(&k));
        (
            owned(dq, Shape::from(qshape)),
            owned(dk, Shape::from(kshape.clone())),
            owned(dv, Shape::from(kshape)),
        )
    }
}

#[derive(Debug)]
struct AttentionBackward;

impl<B: AttentionOps> Backward<B, 3> for AttentionBackward {
    /// q, k, v and the forward's weights.
    type State = (
        FloatTensor<B>,
        FloatTensor<B>,
        FloatTensor<B>,
        FloatTensor<B>,
    );

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        profile::operation(NAME, || {
            let [node_q, node_k, node_v] = ops.parents;
            let grad = grads.consume::<B>(&ops.node);
            let (q, k, v, weights) = ops.state;
            let ([b, h, l, d], [_, _, s, _]) = (q.shape().dims(), k.shape().dims());
            // The weights' gradient (grad vᵀ), v's, q's and k's.
            profile::product(b * h * l, d, s);
            profile::product(b * h * s, l, d);
            profile::product(b * h * l, s, d);
            profile::product(b * h * s, l, d);
            let (dq, dk, dv) = B::scaled_attention_backward(q, k, v, weights, grad);
            for (node, value) in [(node_q, dq), (node_k, dk), (node_v, dv)] {
                if let Some(node) = node {
                    grads.register::<B>(node.id, value);
                }
            }
        })
    }
}

impl<B: AttentionOps, C: CheckpointStrategy> AttentionOps for Autodiff<B, C> {
    fn scaled_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (pq, pk, pv) = (
            q.primitive().clone(),
            k.primitive().clone(),
            v.primitive().clone(),
        );
        let (out, weights) = B::scaled_attention(pq.clone(), pk.clone(), pv.clone());
        let out = match AttentionBackward
            .prepare::<C>([q.node(), k.node(), v.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish((pq, pk, pv, weights.clone()), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        };
        (
            out,
            <Self as burn::backend::AutodiffBackend>::from_inner(weights),
        )
    }

    fn scaled_attention_backward(
        _q: FloatTensor<Self>,
        _k: FloatTensor<Self>,
        _v: FloatTensor<Self>,
        _weights: FloatTensor<Self>,
        _grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        unreachable!("the backward of the fused attention is not differentiated again")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::flex_op::test_tensors::{assert_all_fused_equal, random, vector};
    use burn::tensor::Device;

    /// The widest vectors this CPU has (chosen at run time) give the softmax that one value at
    /// a time does, past the last whole vector too.
    #[test]
    fn every_vector_width_gives_the_scalar_softmax() {
        let row: Vec<f32> = (0..67)
            .map(|i| ((i * 37) % 23) as f32 * 0.9 - 9.0)
            .collect();
        let (mut fast, mut scalar) = (row.clone(), row);
        softmax_row(&mut fast);
        softmax_row_scalar(&mut scalar);
        for (a, b) in fast.iter().zip(&scalar) {
            assert!((a - b).abs() <= 1e-6 * b.abs().max(1e-6), "{a} against {b}");
        }
        assert!((fast.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }

    /// The output and the gradients of q, k and v of Σ attention(q, k, v) · r.
    fn run([b, h, l, s, d]: [usize; 5], fuse: bool) -> [Vec<f32>; 4] {
        let device = Device::flex().autodiff();
        let q = (random([b, h, l, d], 1, &device) * 3.0).require_grad();
        let k = random([b, h, s, d], 2, &device).require_grad();
        let v = random([b, h, s, d], 3, &device).require_grad();
        let out = if fuse {
            attention(q.clone(), k.clone(), v.clone())
        } else {
            composed(q.clone(), k.clone(), v.clone())
        };
        let grads = (out.clone() * random([b, h, l, d], 4, &device))
            .sum()
            .backward();
        [
            vector(out.inner()),
            vector(q.grad(&grads).unwrap()),
            vector(k.grad(&grads).unwrap()),
            vector(v.grad(&grads).unwrap()),
        ]
    }

    #[test]
    fn fused_attention_equals_the_composition_forward_and_backward() {
        // The prompt's shapes (4 heads of 2 channels, 64 queries), rows shorter and longer
        // than the exponential's 8 lanes, one key, one row.
        for shape in [
            [2, 4, 100, 64, 2],
            [3, 2, 7, 13, 3],
            [1, 1, 5, 1, 4],
            [2, 3, 1, 9, 2],
        ] {
            let (fused, composed) = (run(shape, true), run(shape, false));
            let names = ["output", "q grad", "k grad", "v grad"];
            assert_all_fused_equal(&names, &fused, &composed, &format!("{shape:?}"));
        }
    }
}
