//! The 1×1 convolution of PointNet's per-point layers, y_b = W·x_b + bias for every cloud b of
//! a [B, C, N] batch, as one operation on the flex backend.
//!
//! Composed from Burn's operations it costs a batched matmul and a broadcast bias add forward,
//! and backward two matmuls, a batch reduction of the weight gradient and a reduction for the
//! bias; flex allocates each matmul output zeroed and then copies it into an aligned buffer
//! (two passes over tensors of tens of megabytes before the GEMM writes a byte). Here the
//! output starts as the broadcast bias and the GEMM accumulates into it, the weight gradient
//! accumulates over the batch in one [O, C] buffer, and the input gradient is written once.
//! The GEMMs are the `gemm` crate's, which flex itself uses. Other backends take the
//! composition; both give the same numbers (tests below).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::{FlexTensor, Layout};
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Bytes, DispatchDevice, Flex};
use burn::tensor::{DType, Shape, Tensor};
use rayon::prelude::*;

/// W·x_b + bias for every b: x [B, C, N], weight [O, C], bias [O] → [B, O, N].
pub fn conv1x1(x: Tensor<3>, weight: Tensor<2>, bias: Tensor<1>) -> Tensor<3> {
    if fusable(&x) {
        let out = <burn::backend::Dispatch as Conv1x1Ops>::conv1x1(
            x.into_dispatch(),
            weight.into_dispatch(),
            bias.into_dispatch(),
        );
        return Tensor::from_dispatch(out);
    }
    composed(x, weight, bias)
}

/// Burn's composition, for every other backend.
fn composed(x: Tensor<3>, weight: Tensor<2>, bias: Tensor<1>) -> Tensor<3> {
    let [o, _] = weight.dims();
    weight.unsqueeze_dim::<3>(0).matmul(x) + bias.reshape([1, o, 1])
}

fn fusable(x: &Tensor<3>) -> bool {
    crate::model::norm::fused()
        && x.dtype() == DType::F32
        && matches!(
            x.device().as_dispatch().clone().inner(),
            DispatchDevice::Flex(_)
        )
}

#[backend_extension(Flex, Autodiff)]
pub trait Conv1x1Ops: Backend {
    fn conv1x1(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self>;

    /// Gradients for x, weight and bias.
    fn conv1x1_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

/// A contiguous copy of `t` unless it already is one, and its values.
fn contiguous(t: FlexTensor) -> FlexTensor {
    if t.is_contiguous() && t.layout().start_offset() == 0 {
        t
    } else {
        t.to_contiguous()
    }
}

fn values(t: &FlexTensor) -> &[f32] {
    let n = t.layout().shape().num_elements();
    &t.storage::<f32>()[..n]
}

/// A tensor of `shape` whose values `fill` writes (without a zeroed copy first).
fn filled(shape: Shape, fill: impl FnOnce(&mut [f32])) -> FlexTensor {
    let mut v = vec![0.0f32; shape.num_elements()];
    fill(&mut v);
    FlexTensor::new(Bytes::from_elems(v), Layout::contiguous(shape), DType::F32)
}

/// dst [m, n] (row-major) = (dst if `accumulate`) + lhs [m, k] · rhs [k, n], with the given
/// (row, column) strides of lhs and rhs; single-threaded (callers split the batch).
#[allow(clippy::too_many_arguments)]
fn gemm(
    (m, k, n): (usize, usize, usize),
    dst: &mut [f32],
    accumulate: bool,
    lhs: &[f32],
    (lhs_rs, lhs_cs): (isize, isize),
    rhs: &[f32],
    (rhs_rs, rhs_cs): (isize, isize),
) {
    assert!(dst.len() >= m * n);
    // SAFETY: the strides and sizes stay inside the three slices (checked by the callers'
    // shapes; dst asserted above).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs,
            lhs_rs,
            rhs.as_ptr(),
            rhs_cs,
            rhs_rs,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

impl Conv1x1Ops for Flex {
    fn conv1x1(x: FlexTensor, weight: FlexTensor, bias: FlexTensor) -> FlexTensor {
        let (x, weight, bias) = (contiguous(x), contiguous(weight), contiguous(bias));
        let (b, c, n) = dims3(&x);
        let o = weight.layout().shape()[0];
        let (xv, wv, bv) = (values(&x), values(&weight), values(&bias));
        filled(Shape::new([b, o, n]), |out| {
            out.par_chunks_mut(n)
                .enumerate()
                .for_each(|(row, r)| r.fill(bv[row % o]));
            for (cloud, out) in out.chunks_mut(o * n).enumerate() {
                let xb = &xv[cloud * c * n..(cloud + 1) * c * n];
                gemm(
                    (o, c, n),
                    out,
                    true,
                    wv,
                    (c as isize, 1),
                    xb,
                    (n as isize, 1),
                );
            }
        })
    }

    fn conv1x1_backward(
        x: FlexTensor,
        weight: FlexTensor,
        grad: FlexTensor,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let (x, weight, grad) = (contiguous(x), contiguous(weight), contiguous(grad));
        let (b, c, n) = dims3(&x);
        let o = weight.layout().shape()[0];
        let (xv, wv, gv) = (values(&x), values(&weight), values(&grad));
        // dx_b = Wᵀ · g_b: Wᵀ is W [O, C] read with swapped strides.
        let x_grad = filled(Shape::new([b, c, n]), |dx| {
            for (cloud, dx) in dx.chunks_mut(c * n).enumerate() {
                let g = &gv[cloud * o * n..(cloud + 1) * o * n];
                gemm(
                    (c, o, n),
                    dx,
                    false,
                    wv,
                    (1, c as isize),
                    g,
                    (n as isize, 1),
                );
            }
        });
        // dW = Σ_b g_b · x_bᵀ, accumulated in one [O, C] buffer.
        let w_grad = filled(Shape::new([o, c]), |dw| {
            for cloud in 0..b {
                let g = &gv[cloud * o * n..(cloud + 1) * o * n];
                let xb = &xv[cloud * c * n..(cloud + 1) * c * n];
                gemm(
                    (o, n, c),
                    dw,
                    cloud > 0,
                    g,
                    (n as isize, 1),
                    xb,
                    (1, n as isize),
                );
            }
        });
        let sums: Vec<f64> = gv
            .par_chunks(n)
            .map(|row| row.iter().map(|&v| v as f64).sum::<f64>())
            .collect();
        let bias_grad = filled(Shape::new([o]), |db| {
            for (row, s) in sums.iter().enumerate() {
                db[row % o] += *s as f32;
            }
        });
        (x_grad, w_grad, bias_grad)
    }
}

fn dims3(t: &FlexTensor) -> (usize, usize, usize) {
    let s = t.layout().shape();
    (s[0], s[1], s[2])
}

#[derive(Debug)]
struct Conv1x1Backward;

impl<B: Conv1x1Ops> Backward<B, 3> for Conv1x1Backward {
    /// x and weight.
    type State = (FloatTensor<B>, FloatTensor<B>);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_weight, node_bias] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x, weight) = ops.state;
        let (x_grad, w_grad, b_grad) = B::conv1x1_backward(x, weight, grad);
        for (node, value) in [(node_x, x_grad), (node_weight, w_grad), (node_bias, b_grad)] {
            if let Some(node) = node {
                grads.register::<B>(node.id, value);
            }
        }
    }
}

impl<B: Conv1x1Ops, C: CheckpointStrategy> Conv1x1Ops for Autodiff<B, C> {
    fn conv1x1(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let (px, pw) = (x.primitive().clone(), weight.primitive().clone());
        let out = B::conv1x1(px.clone(), pw.clone(), bias.primitive().clone());
        match Conv1x1Backward
            .prepare::<C>([x.node(), weight.node(), bias.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish((px, pw), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn conv1x1_backward(
        _x: FloatTensor<Self>,
        _weight: FloatTensor<Self>,
        _grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        unreachable!("the backward of the fused 1×1 convolution is not differentiated again")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution};

    fn assert_close(a: Tensor<1>, b: Tensor<1>, what: &str) {
        let a = a.into_data().try_to_vec::<f32>().unwrap();
        let b = b.into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(a.len(), b.len(), "{what}");
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!(
                (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
                "{what}[{i}]: fused {x}, composed {y}"
            );
        }
    }

    /// Output and the three gradients (of a weighted sum of the output), fused or composed.
    fn run(b: usize, c: usize, o: usize, n: usize, fuse: bool) -> Vec<Tensor<1>> {
        let device = Device::flex();
        device.seed(5);
        let x = Tensor::<3>::random([b, c, n], Distribution::Normal(0.3, 1.0), &device);
        let w = Tensor::<2>::random([o, c], Distribution::Normal(0.0, 0.5), &device);
        let bias = Tensor::<1>::random([o], Distribution::Normal(0.0, 0.5), &device);
        let weights = Tensor::<3>::random([b, o, n], Distribution::Normal(0.0, 1.0), &device);
        let (x, w, bias) = (
            x.autodiff().require_grad(),
            w.autodiff().require_grad(),
            bias.autodiff().require_grad(),
        );
        let y = if fuse {
            conv1x1(x.clone(), w.clone(), bias.clone())
        } else {
            composed(x.clone(), w.clone(), bias.clone())
        };
        let grads = (y.clone() * weights.autodiff()).sum().backward();
        let flat3 = |t: Tensor<3>| t.flatten::<1>(0, 2);
        vec![
            flat3(y.inner()),
            flat3(x.grad(&grads).unwrap()),
            w.grad(&grads).unwrap().flatten::<1>(0, 1),
            bias.grad(&grads).unwrap(),
        ]
    }

    #[test]
    fn fused_conv1x1_equals_burns_composition_forward_and_backward() {
        let names = ["output", "x grad", "weight grad", "bias grad"];
        for (b, c, o, n) in [(3, 5, 7, 33), (1, 3, 16, 100), (4, 32, 64, 257)] {
            let pairs = run(b, c, o, n, true)
                .into_iter()
                .zip(run(b, c, o, n, false));
            for ((fused, composed), name) in pairs.zip(names) {
                assert_close(fused, composed, &format!("{b}×{c}→{o}×{n} {name}"));
            }
        }
    }
}
