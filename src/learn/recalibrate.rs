//! BatchNorm's running statistics re-estimated on an environment, every weight left as it
//! is. It measures two things the calibration needs: what a network with random weights gets
//! from statistics calibrated to an environment's data alone, and how much of what a later
//! step cost an old environment is those statistics following the newest one rather than
//! the weights forgetting.

use crate::data::preprocess::Cloud;
use crate::model::encoder::Encoder;
use crate::model::input::{eval_subsample, to_tensor};
use burn::tensor::Device;

/// Forward passes BatchNorm re-estimates over: each moves the running statistics by its
/// momentum (0.1), so after this many less than 0.2 % of where they began is left.
pub const REESTIMATION_BATCHES: usize = 64;

/// `model` (on an autodiff device, in training mode) after forward passes over `clouds` in
/// batches of `batch`, cycling through them until [`REESTIMATION_BATCHES`] have run: each
/// cloud reduced to `points` by its evaluation subsample, no augmentation, no gradient step,
/// so that only BatchNorm's running statistics move. Returns the model in evaluation mode.
pub fn reestimate_batchnorm(
    model: Encoder,
    clouds: &[Cloud],
    points: usize,
    batch: usize,
    device: &Device,
) -> Encoder {
    assert!(
        device.is_autodiff(),
        "BatchNorm updates its statistics only in training mode"
    );
    // Training mode without gradients: nothing records a graph that no backward would free.
    let model = burn::module::Module::no_grad(model);
    let batch = batch.clamp(2, clouds.len().max(2));
    let mut next = 0;
    for _ in 0..REESTIMATION_BATCHES {
        let prepared: Vec<Cloud> = (0..batch)
            .map(|k| {
                let i = (next + k) % clouds.len();
                eval_subsample(&clouds[i], points, i)
            })
            .collect();
        next = (next + batch) % clouds.len();
        let _ = model.descriptor(to_tensor(&prepared, points, device));
    }
    burn::module::Module::valid(&model)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::learner::init_backbone;
    use crate::model::backbone;
    use burn::module::{Module, ModuleVisitor, Param, ParamId};
    use burn::tensor::Tensor;
    use rand::Rng;
    use std::collections::HashMap;

    /// Every float tensor of a module by id: whether it is a weight (a gradient reaches it),
    /// and its values.
    struct Floats(HashMap<ParamId, (bool, Vec<f32>)>);

    impl ModuleVisitor for Floats {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let t = param.val();
            let weight = t.is_require_grad();
            let values = t
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .unwrap();
            self.0.insert(param.id, (weight, values));
        }
    }

    fn floats(model: &Encoder) -> HashMap<ParamId, (bool, Vec<f32>)> {
        let mut f = Floats(HashMap::new());
        model.visit(&mut f);
        f.0
    }

    #[test]
    fn reestimation_changes_running_statistics_and_leaves_every_weight_bit_identical() {
        for name in ["pointnetvlad-small", "minkloc3d-small"] {
            let device = Device::flex().autodiff();
            let entry = backbone(name).unwrap();
            let model = Encoder::new(init_backbone(entry, &device, 3), false, &device);
            let mut rng = crate::rng::stream(5, &[1]);
            let clouds: Vec<Cloud> = (0..12)
                .map(|_| {
                    (0..entry.points)
                        .map(|_| {
                            [
                                rng.gen_range(-1.0..1.0),
                                rng.gen_range(-1.0..1.0),
                                rng.gen_range(-0.2..0.2),
                            ]
                        })
                        .collect()
                })
                .collect();
            let before = floats(&model);
            let after = floats(&reestimate_batchnorm(
                model,
                &clouds,
                entry.points,
                4,
                &device,
            ));
            assert_eq!(before.len(), after.len(), "{name}");
            let (mut weights, mut moved) = (0, 0);
            for (id, (weight, values)) in &before {
                let changed = after[id].1 != *values;
                if *weight {
                    weights += 1;
                    assert!(!changed, "{name}: a weight moved");
                } else if changed {
                    moved += 1;
                }
            }
            assert!(
                weights > 0 && moved > 0,
                "{name}: {weights} weights, {moved} statistics moved"
            );
        }
    }
}
