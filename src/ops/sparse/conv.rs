//! Sparse 3D convolution and its transpose, from differentiable tensor ops: gather the input
//! rows of every (input, output, offset) pair, multiply each offset's rows by its weight
//! matrix, and index-add the products into the output rows. Burn's autodiff gives the
//! backward pass (gather ↔ index-add). Offsets with similar pair counts share one padded
//! batched matmul (a [`Bucket`]): slicing one gathered tensor per offset instead made the
//! backward allocate a full-size gradient for every offset. On flex the same convolution runs
//! as one operation ([`super::fused`]).

use super::fused;
use super::kernel_map::{Bucket, KernelMap, MapKind, Pairs, ROW_PRODUCT};
use super::tensor::SparseTensor;
use crate::profile;
use burn::module::{Module, Param};
use burn::nn::{Initializer, Linear};
use burn::tensor::{Device, IndexingUpdateOp, Tensor};
use std::sync::Arc;

/// out[o] = Σ_δ in[o + δ] · W_δ over the pairs of `map`; `weight`: [k³, C_in, C_out].
fn convolve(features: Tensor<2>, weight: Tensor<3>, map: &KernelMap) -> Tensor<2> {
    profile::operation(map.pairs.names()[0], || {
        let [_, cin, cout] = weight.dims();
        profile::product(map.pairs.count(), cin, cout);
        if fused::serves(&features) {
            fused::convolve(features, weight, &map.pairs)
        } else {
            composed(features, weight, map)
        }
    })
}

/// [`convolve`] from Burn's tensor ops, on any backend.
pub(crate) fn composed(features: Tensor<2>, weight: Tensor<3>, map: &KernelMap) -> Tensor<2> {
    let [_, cin, cout] = weight.dims();
    let device = features.device();
    let padded = Tensor::cat(vec![features, Tensor::zeros([1, cin], &device)], 0); // [M_in + 1, C_in]
    let mut out = Tensor::zeros([map.pairs.out_len + 1, cout], &device); // the last row takes padding
    for Bucket {
        offsets,
        rows,
        input,
        output,
    } in map.buckets()
    {
        let n = offsets.dims()[0];
        let gathered = padded
            .clone()
            .select(0, input.clone()) // [n · rows, C_in]
            .reshape([n, *rows, cin]);
        let products = gathered
            .matmul(weight.clone().select(0, offsets.clone())) // [n, rows, C_out]
            .reshape([n * rows, cout]);
        out = out.select_assign(0, output.clone(), products, IndexingUpdateOp::Add);
    }
    out.slice([0..map.pairs.out_len, 0..cout]) // [M_out, C_out]
}

/// features · weight, [M, C_in] · [C_in, C_out]: a 1×1 convolution, or a linear layer over
/// every row. On flex it is the fused convolution with one offset that pairs every row with
/// itself (a matmul into a fresh buffer, AVX-512 where the CPU has it), where flex's own
/// matmul runs AVX2 kernels into a zeroed buffer that it then copies.
pub fn rows_times(features: Tensor<2>, weight: Tensor<2>) -> Tensor<2> {
    profile::operation(ROW_PRODUCT[0], || {
        let ([rows, inner], [_, columns]) = (features.dims(), weight.dims());
        profile::product(rows, inner, columns);
        if fused::serves(&features) {
            let pairs = Arc::new(Pairs::identity(features.dims()[0]));
            fused::convolve(features, weight.unsqueeze_dim(0), &pairs)
        } else {
            features.matmul(weight)
        }
    })
}

/// `layer` applied to every row of `features`, its product through [`rows_times`].
pub fn linear_rows(layer: &Linear, features: Tensor<2>) -> Tensor<2> {
    let out = rows_times(features, layer.weight.val());
    match &layer.bias {
        Some(bias) => out + bias.val().unsqueeze_dim(0),
        None => out,
    }
}

/// A sparse convolution of `x` with `weight` [k³, C_in, C_out], stride 1 or 2.
pub fn sparse_conv(
    x: &SparseTensor,
    weight: Tensor<3>,
    kernel: usize,
    stride: usize,
) -> SparseTensor {
    if kernel == 1 && stride == 1 {
        let [_, cin, cout] = weight.dims();
        return x.with(rows_times(x.features.clone(), weight.reshape([cin, cout])));
    }
    let kind = if stride == 1 {
        MapKind::Same
    } else {
        MapKind::Down
    };
    let map = profile::operation(map_name(kernel), || x.context.map(x.stride, kernel, kind));
    SparseTensor {
        features: convolve(x.features.clone(), weight, &map),
        stride: x.stride * stride as i32,
        context: x.context.clone(),
    }
}

/// The transposed stride-2 convolution of `x` (at stride 2s) onto the coordinates of stride s.
pub fn sparse_conv_transpose(x: &SparseTensor, weight: Tensor<3>, kernel: usize) -> SparseTensor {
    assert!(
        x.stride >= 2,
        "a transposed convolution needs a downsampled input"
    );
    let map = profile::operation(map_name(kernel), || {
        x.context.map(x.stride, kernel, MapKind::Up)
    });
    SparseTensor {
        features: convolve(x.features.clone(), weight, &map),
        stride: x.stride / 2,
        context: x.context.clone(),
    }
}

/// The profile's name for building (or finding) a kernel map of `kernel`³ offsets.
fn map_name(kernel: usize) -> &'static str {
    match kernel {
        2 => "kernel maps 2³",
        3 => "kernel maps 3³",
        5 => "kernel maps 5³",
        _ => "kernel maps",
    }
}

fn init_weight(volume: usize, input: usize, output: usize, device: &Device) -> Param<Tensor<3>> {
    // PyTorch's convolution default: U(−1/√fan_in, 1/√fan_in), fan_in = k³·C_in.
    let bound = 1.0 / ((volume * input) as f64).sqrt();
    Initializer::Uniform {
        min: -bound,
        max: bound,
    }
    .init([volume, input, output], device)
}

/// A sparse convolution without bias, stride 1 (the output keeps the input's coordinates)
/// or 2 (downsampling).
#[derive(Module, Debug)]
pub struct SparseConv3d {
    /// [k³, C_in, C_out], offsets in [`super::kernel_map::offsets`] order.
    pub weight: Param<Tensor<3>>,
    pub kernel: usize,
    pub stride: usize,
}

impl SparseConv3d {
    pub fn new(input: usize, output: usize, kernel: usize, stride: usize, device: &Device) -> Self {
        assert!(
            stride == 1 || stride == 2,
            "sparse convolutions have stride 1 or 2"
        );
        SparseConv3d {
            weight: init_weight(kernel.pow(3), input, output, device),
            kernel,
            stride,
        }
    }

    pub fn forward(&self, x: &SparseTensor) -> SparseTensor {
        sparse_conv(x, self.weight.val(), self.kernel, self.stride)
    }
}

/// The transposed stride-2 convolution: from stride 2s back onto the coordinates of stride s,
/// through the downsampling map with inputs and outputs swapped.
#[derive(Module, Debug)]
pub struct SparseConvTranspose3d {
    /// [k³, C_in, C_out].
    pub weight: Param<Tensor<3>>,
    pub kernel: usize,
}

impl SparseConvTranspose3d {
    pub fn new(input: usize, output: usize, kernel: usize, device: &Device) -> Self {
        SparseConvTranspose3d {
            weight: init_weight(kernel.pow(3), input, output, device),
            kernel,
        }
    }

    pub fn forward(&self, x: &SparseTensor) -> SparseTensor {
        sparse_conv_transpose(x, self.weight.val(), self.kernel)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::flex_op::test_tensors::{assert_all_fused_equal, random, vector};
    use burn::nn::LinearConfig;

    /// Rows for several of the fused product's blocks, and a last block shorter than the rest.
    const ROWS: usize = 2500;

    #[test]
    fn rows_times_equals_the_matmul_forward_and_backward() {
        let train = Device::flex().autodiff();
        assert!(fused::serves(&random([ROWS, 9], 1, &train)));
        let run = |fuse: bool, want: (bool, bool)| {
            let x = random([ROWS, 9], 1, &train);
            let x = if want.0 { x.require_grad() } else { x };
            let w = random([9, 13], 2, &train);
            let w = if want.1 { w.require_grad() } else { w };
            let out = if fuse {
                rows_times(x.clone(), w.clone())
            } else {
                x.clone().matmul(w.clone())
            };
            let r = random(out.dims(), 3, &train);
            let grads = (out.clone() * r).sum().backward();
            vec![
                vector(out.inner()),
                x.grad(&grads).map(vector).unwrap_or_default(),
                w.grad(&grads).map(vector).unwrap_or_default(),
            ]
        };
        for want in [(true, true), (true, false), (false, true)] {
            let fused = run(true, want);
            assert_eq!(fused[1].is_empty(), !want.0);
            assert_eq!(fused[2].is_empty(), !want.1);
            let names = ["output", "features grad", "weight grad"];
            assert_all_fused_equal(&names, &fused, &run(false, want), &format!("{want:?}"));
        }
    }

    #[test]
    fn linear_rows_equals_the_linear_layer_forward_and_backward() {
        let train = Device::flex().autodiff();
        for bias in [true, false] {
            let layer = LinearConfig::new(9, 13).with_bias(bias).init(&train);
            let run = |fuse: bool| {
                let x = random([ROWS, 9], 1, &train).require_grad();
                let out = if fuse {
                    linear_rows(&layer, x.clone())
                } else {
                    layer.forward(x.clone())
                };
                let r = random(out.dims(), 3, &train);
                let grads = (out.clone() * r).sum().backward();
                let bias_grad = layer.bias.as_ref().and_then(|b| b.val().grad(&grads));
                vec![
                    vector(out.inner()),
                    vector(x.grad(&grads).unwrap()),
                    vector(layer.weight.val().grad(&grads).unwrap()),
                    bias_grad.map(vector).unwrap_or_default(),
                ]
            };
            let fused = run(true);
            assert_eq!(fused[3].is_empty(), !bias);
            let names = ["output", "input grad", "weight grad", "bias grad"];
            assert_all_fused_equal(&names, &fused, &run(false), &format!("bias {bias}"));
        }
    }
}
