//! The momentum (EMA) update of CCL's key encoder: θ_k ← m·θ_k + (1 − m)·θ_q.
//!
//! Burn has no built-in EMA: a visitor collects the query encoder's float tensors by `ParamId`
//! and a mapper blends them into the key encoder, which shares the ids because it began as a
//! `valid()` copy of the query encoder. BatchNorm running statistics are float tensors with ids
//! too, so they are blended the same way: the key encoder runs in evaluation mode and its
//! statistics are the moving average of the query encoder's, exactly like its weights.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::Tensor;
use std::collections::HashMap;

/// Every float tensor of a module, flattened, by id.
struct Collect(HashMap<ParamId, Tensor<1>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val().without_autodiff();
        let n = t.shape().num_elements();
        self.0.insert(param.id, t.reshape([n]));
    }
}

struct Blend {
    query: HashMap<ParamId, Tensor<1>>,
    momentum: f64,
    missing: usize,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let id = param.id;
        match self.query.get(&id) {
            Some(q) => {
                let q = q.clone();
                let m = self.momentum;
                param.map(|k| {
                    let dims = k.dims();
                    k * m + q.reshape(dims) * (1.0 - m)
                })
            }
            None => {
                self.missing += 1;
                param
            }
        }
    }
}

/// `key` moved towards `query` by θ_k ← m·θ_k + (1 − m)·θ_q, parameters and BatchNorm
/// statistics alike. `key` must be a copy of `query` (same parameter ids) on a plain device.
pub fn momentum_update<M: Module>(key: M, query: &M, momentum: f64) -> M {
    let mut collect = Collect(HashMap::new());
    query.valid().visit(&mut collect);
    let mut blend = Blend {
        query: collect.0,
        momentum,
        missing: 0,
    };
    let key = key.map(&mut blend);
    assert_eq!(
        blend.missing, 0,
        "the key encoder must be a copy of the query encoder (parameter ids differ)"
    );
    key
}
