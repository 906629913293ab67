//! A 1×1 convolution and the BatchNorm after it as one convolution, in inference.
//!
//! With running statistics BatchNorm is a fixed per-channel affine map, `scale · y + offset`,
//! so it folds into the convolution before it: weights `scale · W`, bias `scale · b + offset`.
//! The ReLU that follows runs on each cloud's output right after its product, while it is in
//! cache. Evaluation, the momentum encoder and the frozen teacher all run this way. Training
//! keeps the two apart (batch statistics do not fold, and the backward needs both); only a
//! T-Net's last layer, which is max-pooled, trains as one operation ([`super::conv_norm_max`]).
//! Off flex (and with `ccl bench --unfused`) inference takes the two operations; the results
//! agree within rounding (tests below).

use super::conv_norm_max;
use super::flex_op;
use super::norm::batch_norm;
use super::point_max::max_over_points;
use super::pointwise::{pointwise, PointwiseOps};
use crate::profile;
use burn::nn::BatchNorm;
use burn::tensor::Tensor;

/// The operation's name in `ccl bench --profile`.
const NAME: &str = "1×1 convolution, batch norm folded in";

/// `bn(weight · x + bias)`, then ReLU when `activate`: x [B, C_in, N], weight [C_out, C_in],
/// bias [C_out], `bn` over C_out features → [B, C_out, N].
pub fn pointwise_norm(
    x: Tensor<3>,
    (weight, bias): (Tensor<2>, Tensor<1>),
    bn: &BatchNorm,
    activate: bool,
) -> Tensor<3> {
    if !foldable(&x) {
        return batch_norm(bn, pointwise(x, weight, bias), activate);
    }
    profile::operation(NAME, || {
        super::pointwise::count_products(x.dims(), weight.dims());
        let (weight, bias) = folded((weight, bias), bn);
        Tensor::from_dispatch(
            <burn::backend::Dispatch as PointwiseOps>::pointwise_inference(
                x.into_dispatch(),
                weight.into_dispatch(),
                bias.into_dispatch(),
                activate,
            ),
        )
    })
}

/// Each channel's maximum over the points of `relu(bn(weight · x + bias))`, [B, C_out] (a
/// T-Net's last layer and its max-pool). On flex the [B, C_out, N] activations are never
/// written to memory: each cloud's are reduced while they are in cache, in inference here
/// and in training by [`super::conv_norm_max`].
pub fn pointwise_norm_max(
    x: Tensor<3>,
    (weight, bias): (Tensor<2>, Tensor<1>),
    bn: &BatchNorm,
) -> Tensor<2> {
    if !foldable(&x) {
        if conv_norm_max::trains(&x, bn) {
            return conv_norm_max::conv_norm_max(x, (weight, bias), bn);
        }
        return max_over_points(batch_norm(bn, pointwise(x, weight, bias), true));
    }
    profile::operation(NAME, || {
        super::pointwise::count_products(x.dims(), weight.dims());
        let (weight, bias) = folded((weight, bias), bn);
        Tensor::from_dispatch(
            <burn::backend::Dispatch as PointwiseOps>::pointwise_max_inference(
                x.into_dispatch(),
                weight.into_dispatch(),
                bias.into_dispatch(),
            ),
        )
    })
}

/// Whether `x` takes the folded convolution: inference on flex.
fn foldable(x: &Tensor<3>) -> bool {
    !x.device().is_autodiff() && flex_op::serves(x)
}

/// The weights and bias of the convolution followed by `bn` on its running statistics.
fn folded((weight, bias): (Tensor<2>, Tensor<1>), bn: &BatchNorm) -> (Tensor<2>, Tensor<1>) {
    let device = weight.device();
    let mean = bn.running_mean.value().to_device(&device);
    let variance = bn.running_var.value().to_device(&device);
    let scale = bn.gamma.val() / (variance + bn.epsilon).sqrt(); // [C_out]
    let offset = bn.beta.val() - mean * scale.clone();
    (
        weight * scale.clone().unsqueeze_dim::<2>(1),
        bias * scale + offset,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::flex_op::test_tensors::{assert_fused_equals_composed, random, vector};
    use burn::module::{Param, RunningState};
    use burn::nn::BatchNormConfig;
    use burn::tensor::Device;

    /// x [b, i, n], a convolution i → o and a BatchNorm over o features whose running
    /// statistics and affine parameters are far from their initial values, as after training.
    fn case(
        [b, i, o, n]: [usize; 4],
        device: &Device,
    ) -> (Tensor<3>, (Tensor<2>, Tensor<1>), BatchNorm) {
        let mut bn = BatchNormConfig::new(o).init(device);
        bn.gamma = Param::from_tensor(random([o], 41, device) * 1.5);
        bn.beta = Param::from_tensor(random([o], 42, device) * 0.5);
        bn.running_mean = RunningState::new(random([o], 43, device) * 3.0);
        bn.running_var = RunningState::new(random([o], 44, device).abs() * 4.0 + 0.05);
        let x = random([b, i, n], 1, device) * 2.0 + 0.3;
        (x, (random([o, i], 2, device), random([o], 3, device)), bn)
    }

    /// Against the two operations as inference ran them before: the fused 1×1 convolution,
    /// then the fused BatchNorm on running statistics.
    #[test]
    fn the_folded_convolution_equals_convolution_then_norm() {
        for (shape, activate) in [
            ([3, 5, 7, 37], true),
            ([2, 16, 32, 1000], true),
            ([2, 32, 16, 129], false),
        ] {
            let (x, (w, bias), bn) = case(shape, &Device::flex());
            let folded = vector(pointwise_norm(
                x.clone(),
                (w.clone(), bias.clone()),
                &bn,
                activate,
            ));
            let plain = vector(batch_norm(&bn, pointwise(x, w, bias), activate));
            assert_fused_equals_composed(&folded, &plain, &format!("{shape:?} relu={activate}"));
            assert!(!activate || folded.iter().all(|&v| v >= 0.0));
        }
    }

    #[test]
    fn the_folded_maximum_equals_convolution_norm_and_max_pool() {
        for shape in [[3, 5, 7, 37], [2, 32, 256, 1024]] {
            let (x, (w, bias), mut bn) = case(shape, &Device::flex());
            // Some channels negative at every point, so that ReLU's zero is their maximum.
            let shift = random([shape[2]], 45, &x.device()).abs() * 20.0;
            bn.beta = Param::from_tensor(bn.beta.val() - shift);
            let folded = vector(pointwise_norm_max(
                x.clone(),
                (w.clone(), bias.clone()),
                &bn,
            ));
            let plain = vector(max_over_points(batch_norm(
                &bn,
                pointwise(x, w, bias),
                true,
            )));
            assert!(folded.contains(&0.0) && folded.iter().any(|&v| v > 0.0));
            assert_fused_equals_composed(&folded, &plain, &format!("{shape:?}"));
        }
    }

    /// On the autodiff device the output is normalised by the batch's own statistics: each
    /// channel's mean over the batch is its β, whatever the running statistics say.
    #[test]
    fn training_keeps_the_batch_statistics() {
        let (x, (w, bias), bn) = case([2, 4, 6, 50], &Device::flex().autodiff());
        let y = pointwise_norm(x, (w, bias), &bn, false).inner(); // [2, 6, 50]
        let means = vector(y.swap_dims(0, 1).reshape([6, 100]).mean_dim(1));
        let beta = vector(bn.beta.val().inner());
        assert_fused_equals_composed(&means, &beta, "channel means in training");
    }
}
