//! Adam as one pass per parameter tensor on flex.
//!
//! Burn's Adam updates each parameter with about a dozen element-wise operations, each a pass
//! over the parameter. On flex this optimiser reads the parameter, its gradient and both
//! moments once and writes the new parameter and moments, with Burn's arithmetic in Burn's
//! order, so both give the same numbers (test below). Its state is Burn's `AdamState`; other
//! backends, and AMSGrad, take Burn's Adam itself.

use crate::ops::flex_op::{self, contiguous, values};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Flex};
use burn::optim::decay::WeightDecayConfig;
use burn::optim::{
    Adam, AdamConfig, AdamState, AdaptiveMomentumState, LearningRate, ModuleOptimizer, Optimizer,
};
use burn::tensor::{Device, Tensor};
use rayon::prelude::*;

/// Burn's Adam defaults.
const BETA_1: f32 = 0.9;
const BETA_2: f32 = 0.999;
const EPSILON: f32 = 1e-5;

/// Adam with Burn's defaults and an optional L2 weight decay (added to the gradient).
#[derive(Clone)]
pub struct FusedAdam {
    weight_decay: Option<f32>,
    /// Burn's Adam with the same settings, for the tensors this one does not serve.
    burn: Adam,
}

impl FusedAdam {
    pub fn new(weight_decay: Option<f32>) -> FusedAdam {
        let burn = AdamConfig::new()
            .with_beta_1(BETA_1)
            .with_beta_2(BETA_2)
            .with_epsilon(EPSILON)
            .with_weight_decay(weight_decay.map(WeightDecayConfig::new))
            .build();
        FusedAdam { weight_decay, burn }
    }

    /// The optimiser for a whole module.
    pub fn init(weight_decay: Option<f32>) -> ModuleOptimizer {
        ModuleOptimizer::from(FusedAdam::new(weight_decay))
    }
}

/// The constants of one step.
#[derive(Clone, Copy, Debug)]
pub struct StepConstants {
    pub lr: f32,
    pub weight_decay: Option<f32>,
    /// 1 for the first step (whose moments start from the gradient alone).
    pub time: usize,
}

impl Optimizer for FusedAdam {
    type State<const D: usize> = AdamState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<AdamState<D>>,
    ) -> (Tensor<D>, Option<AdamState<D>>) {
        let amsgrad = state
            .as_ref()
            .is_some_and(|s| s.momentum.max_moment_2.is_some());
        if !flex_op::serves(&tensor) || amsgrad {
            return self.burn.step(lr, tensor, grad, state);
        }
        let shape = tensor.shape();
        let (moments, time) = match state {
            Some(s) => (
                Some((s.momentum.moment_1, s.momentum.moment_2)),
                s.momentum.time + 1,
            ),
            None => (None, 1),
        };
        let constants = StepConstants {
            lr: lr as f32,
            weight_decay: self.weight_decay,
            time,
        };
        let (m, v) = match moments {
            Some((m, v)) => (m.into_dispatch(), v.into_dispatch()),
            None => {
                let zeros = || Tensor::<D>::zeros(shape.clone(), &tensor.device()).into_dispatch();
                (zeros(), zeros())
            }
        };
        let (param, m, v) = <burn::backend::Dispatch as AdamOps>::adam_step(
            tensor.into_dispatch(),
            grad.into_dispatch(),
            m,
            v,
            constants,
        );
        let momentum =
            AdaptiveMomentumState::new(time, Tensor::from_dispatch(m), Tensor::from_dispatch(v));
        (Tensor::from_dispatch(param), Some(AdamState::new(momentum)))
    }

    fn to_device<const D: usize>(state: AdamState<D>, device: &Device) -> AdamState<D> {
        <Adam as Optimizer>::to_device(state, device)
    }
}

/// The fused step. Only flex implements it; [`FusedAdam`] sends every other backend to
/// Burn's Adam, and nothing differentiates it.
#[backend_extension(Flex, Autodiff)]
pub trait AdamOps: Backend {
    /// The new parameter and moments from the parameter, its gradient and the moments.
    fn adam_step(
        param: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        moment_1: FloatTensor<Self>,
        moment_2: FloatTensor<Self>,
        constants: StepConstants,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

impl AdamOps for Flex {
    fn adam_step(
        param: FlexTensor,
        grad: FlexTensor,
        moment_1: FlexTensor,
        moment_2: FlexTensor,
        c: StepConstants,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        // Written over the parameter and the moments where nothing else holds them.
        let [mut param, mut m, mut v] = [param, moment_1, moment_2].map(flex_op::writable);
        let grad = contiguous(grad);
        // As Burn's `AdaptiveMomentum::transform`, in f32.
        let t = c.time as i32;
        let correction_2 = (1.0 - BETA_2.powi(t)).sqrt();
        let factor = correction_2 / (1.0 - BETA_1.powi(t));
        let epsilon = EPSILON * correction_2;
        let first = c.time == 1;
        const CHUNK: usize = 16384;
        param
            .storage_mut::<f32>()
            .par_chunks_mut(CHUNK)
            .zip(m.storage_mut::<f32>().par_chunks_mut(CHUNK))
            .zip(v.storage_mut::<f32>().par_chunks_mut(CHUNK))
            .zip(values(&grad).par_chunks(CHUNK))
            .for_each(|(((ps, ms), vs), gs)| {
                for (((p, m), v), &g) in ps.iter_mut().zip(ms).zip(vs).zip(gs) {
                    let g = match c.weight_decay {
                        Some(decay) => *p * decay + g,
                        None => g,
                    };
                    if first {
                        *m = g * (1.0 - BETA_1);
                        *v = g * g * (1.0 - BETA_2);
                    } else {
                        *m = *m * BETA_1 + g * (1.0 - BETA_1);
                        *v = *v * BETA_2 + g * g * (1.0 - BETA_2);
                    }
                    let update = *m * factor / (v.sqrt() + epsilon);
                    *p -= update * c.lr;
                }
            });
        (param, m, v)
    }
}

impl<B: AdamOps, C: burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy> AdamOps
    for Autodiff<B, C>
{
    fn adam_step(
        _param: FloatTensor<Self>,
        _grad: FloatTensor<Self>,
        _moment_1: FloatTensor<Self>,
        _moment_2: FloatTensor<Self>,
        _constants: StepConstants,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        unreachable!("optimisers step the parameters' inner tensors, off the autodiff device")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::flex_op::test_tensors::{random, vector};
    use burn::module::Param;
    use burn::nn::{Linear, LinearConfig};
    use burn::optim::GradientsParams;

    /// The parameters of a linear layer after three steps of `optim` at a shrinking rate.
    fn train(mut optim: ModuleOptimizer) -> Vec<Vec<f32>> {
        let device = Device::flex().autodiff();
        let mut layer: Linear = LinearConfig::new(37, 5).init(&device);
        layer.weight = Param::from_tensor(random([37, 5], 1, &device));
        layer.bias = Some(Param::from_tensor(random([5], 2, &device)));
        // The parameters' inner tensors, which an optimiser steps, take the fused pass.
        assert!(flex_op::serves(&layer.weight.val().inner()));
        for step in 0..3 {
            let x = random([11, 37], 10 + step, &device);
            let loss = (layer.forward(x) * random([11, 5], 20 + step, &device)).sum();
            let grads = GradientsParams::from_grads(loss.backward(), &layer);
            layer = optim.step(1e-2 / (step + 1) as f64, layer, grads);
        }
        vec![
            vector(layer.weight.val().inner().reshape([37 * 5])),
            vector(layer.bias.unwrap().val().inner()),
        ]
    }

    #[test]
    fn fused_adam_takes_the_steps_burns_adam_takes() {
        for decay in [None, Some(1e-3)] {
            let burn = AdamConfig::new()
                .with_weight_decay(decay.map(WeightDecayConfig::new))
                .init();
            let (fused, reference) = (train(FusedAdam::init(decay)), train(burn));
            for (a, b) in fused.iter().zip(&reference) {
                for (x, y) in a.iter().zip(b) {
                    assert!(
                        (x - y).abs() <= 1e-6 * (1.0 + y.abs()),
                        "{decay:?}: {x} vs {y}"
                    );
                }
            }
        }
    }
}
