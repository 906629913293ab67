//! CCL's asymmetric contrastive objective (Sec. III-A): queries `[A; P]` through the student,
//! keys `[P; A]` through its momentum copy, negatives drawn from a pool of past keys, which
//! the batch's own keys then overwrite.

use super::{ObjectiveTerm, StepStart};
use crate::learn::contrastive::info_nce;
use crate::learn::momentum::momentum_update;
use crate::learn::pool::FeaturePool;
use crate::learn::step::{BatchForward, StepState};
use crate::learn::triplet::mask_tensor;
use crate::model::encoder::Encoder;
use crate::ops::l2_normalize::l2_normalize;
use crate::rng::stream;
use burn::module::Module;
use burn::tensor::Tensor;

pub struct AsymmetricContrastive;

impl ObjectiveTerm for AsymmetricContrastive {
    /// The key encoder starts as the student; the pool as random unit keys at the first step,
    /// the keys of the step's clouds after it.
    fn begin(&self, s: &StepStart) -> (Option<Encoder>, Option<FeaturePool>) {
        let key = s.student.valid();
        let pool = if s.step == 0 {
            FeaturePool::random(
                s.set.len(),
                key.projection_dim(),
                &mut stream(s.seed, &[s.step as u64, 4]),
            )
        } else {
            FeaturePool::from_keys(&key, s.set, s.points, 64, s.plain)
        };
        (Some(key), Some(pool))
    }

    fn loss(&self, b: &BatchForward, state: &mut StepState) -> Tensor<1> {
        let cfg = &b.config.contrastive;
        let n = b.indices.len();
        let key = state
            .key
            .take()
            .expect("contrastive steps hold a key encoder");
        let key = momentum_update(key, b.student, cfg.momentum);
        let (_, k) = key.forward(b.clouds.clone());
        let k = l2_normalize(k, 1); // [2B, D]
        state.key = Some(key);
        let (half, d) = (n / 2, k.dims()[1]);
        let k_pos = Tensor::cat(
            vec![
                k.clone().slice([half..n, 0..d]),
                k.clone().slice([0..half, 0..d]),
            ],
            0,
        ); // [P; A]
        let pool = state.pool.as_mut().expect("contrastive steps hold a pool");
        let drawn = pool.draw(
            &b.set.tuples,
            b.indices,
            cfg.negatives(b.step),
            &mut state.draws,
        );
        let loss = info_nce(
            l2_normalize(b.projections.clone(), 1),
            k_pos,
            pool.tensor(b.device),
            mask_tensor(&drawn, [n, pool.len()], b.device),
            cfg.temperature,
        );
        let keys = k
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .expect("float keys");
        pool.overwrite(b.indices, &keys);
        loss
    }
}
