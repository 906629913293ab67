//! Per-cloud pooling of a sparse tensor's rows (GeM with a learnable p, max, mean), by
//! index-adding rows into their cloud, or by padding each cloud's rows into a dense block; on
//! flex, GeM and the maximum run as the fused operations of [`super::cloud_pool`].

use super::cloud_pool::{cloud_max, gem, CloudRows, POOLING};
use super::tensor::SparseTensor;
use crate::ops::flex_op;
use crate::profile;
use burn::module::{Module, Param};
use burn::tensor::{Device, IndexingUpdateOp, Int, Tensor, TensorData};
use std::sync::Arc;

/// Which cloud each row of `x` belongs to, for the fused pooling operations.
fn cloud_rows(x: &SparseTensor) -> CloudRows {
    CloudRows::new(x.coords().batch_of_rows(), x.context.batch)
}

fn batch_index(x: &SparseTensor) -> (Tensor<1, Int>, Vec<usize>) {
    let rows = x.coords().batch_of_rows();
    let mut counts = vec![0usize; x.context.batch];
    for &b in &rows {
        counts[b] += 1;
    }
    let idx: Vec<i64> = rows.iter().map(|&b| b as i64).collect();
    let n = idx.len();
    (
        Tensor::from_data(TensorData::new(idx, [n]), &x.features.device()),
        counts,
    )
}

/// Σ of each cloud's rows: [B, C].
fn sum_per_cloud(rows: Tensor<2>, x: &SparseTensor) -> (Tensor<2>, Vec<usize>) {
    let (idx, counts) = batch_index(x);
    let c = rows.dims()[1];
    let device = rows.device();
    let sums = Tensor::zeros([x.context.batch, c], &device).select_assign(
        0,
        idx,
        rows,
        IndexingUpdateOp::Add,
    );
    (sums, counts)
}

fn counts_tensor(counts: &[usize], device: &Device) -> Tensor<2> {
    let v: Vec<f32> = counts.iter().map(|&c| c.max(1) as f32).collect();
    Tensor::from_data(TensorData::new(v, [counts.len(), 1]), device)
}

/// Mean of each cloud's rows: [B, C].
pub fn mean_per_cloud(x: &SparseTensor) -> Tensor<2> {
    profile::operation(POOLING, || {
        let (sums, counts) = sum_per_cloud(x.features.clone(), x);
        let device = sums.device();
        sums / counts_tensor(&counts, &device)
    })
}

/// Maximum of each cloud's rows: [B, C].
pub fn max_per_cloud(x: &SparseTensor) -> Tensor<2> {
    profile::operation(POOLING, || {
        if flex_op::serves(&x.features) {
            cloud_max(x.features.clone(), Arc::new(cloud_rows(x)))
        } else {
            max_composed(x)
        }
    })
}

/// [`max_per_cloud`] from Burn's tensor ops, on any backend: each cloud's rows are gathered
/// into a block padded with −∞ rows, then reduced.
fn max_composed(x: &SparseTensor) -> Tensor<2> {
    let clouds = cloud_rows(x);
    let b = x.context.batch;
    let longest = clouds.rows().iter().map(Vec::len).max().unwrap_or(0).max(1);
    let [pad, c] = x.features.dims();
    let idx: Vec<i64> = clouds
        .rows()
        .iter()
        .flat_map(|m| {
            m.iter()
                .map(|&r| r as i64)
                .chain(std::iter::repeat(pad as i64))
                .take(longest)
        })
        .collect();
    let device = x.features.device();
    let padded = Tensor::cat(
        vec![
            x.features.clone(),
            Tensor::full([1, c], f32::NEG_INFINITY, &device),
        ],
        0,
    );
    let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [b * longest]), &device);
    padded
        .select(0, idx)
        .reshape([b, longest, c])
        .max_dim(1)
        .reshape([b, c])
}

/// Generalised-mean pooling, (mean of clamp(x, ε)^p)^(1/p) per cloud, with a learnable p.
#[derive(Module, Debug)]
pub struct Gem {
    pub p: Param<Tensor<1>>,
    pub eps: f64,
}

impl Gem {
    pub fn new(p: f64, eps: f64, device: &Device) -> Gem {
        Gem {
            p: Param::from_tensor(Tensor::from_data(
                TensorData::new(vec![p as f32], [1]),
                device,
            )),
            eps,
        }
    }

    /// x: [M, C] rows of B clouds → [B, C].
    pub fn forward(&self, x: &SparseTensor) -> Tensor<2> {
        profile::operation(POOLING, || {
            if flex_op::serves(&x.features) {
                gem(
                    x.features.clone(),
                    self.p.val(),
                    self.eps,
                    Arc::new(cloud_rows(x)),
                )
            } else {
                self.composed(x)
            }
        })
    }

    /// [`Gem::forward`] from Burn's tensor ops, on any backend.
    fn composed(&self, x: &SparseTensor) -> Tensor<2> {
        let p = self.p.val().reshape([1, 1]);
        let powered = (x.features.clone().clamp_min(self.eps).log() * p.clone()).exp(); // x^p
        let (sums, counts) = sum_per_cloud(powered, x);
        let device = sums.device();
        let mean = sums / counts_tensor(&counts, &device);
        (mean.log() / p).exp() // mean^(1/p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::flex_op::test_tensors::{assert_all_fused_equal, random, vector};
    use crate::ops::sparse::from_coords;

    /// Output and gradients (of x, then of any `params`) of Σ pool(x) · r for x [348, 33]
    /// over three clouds of 7, 40 and 301 rows whose rows interleave.
    fn run(
        pool: impl Fn(&SparseTensor) -> Tensor<2>,
        params: &[&Param<Tensor<1>>],
    ) -> Vec<Vec<f32>> {
        let device = Device::flex().autodiff();
        let coords: Vec<_> = (0..348)
            .map(|i| {
                let b = match i % 6 {
                    0 if i < 42 => 0,
                    1 | 2 if i < 120 => 1,
                    _ => 2,
                };
                [b, i, 0, 0]
            })
            .collect();
        let x = random([coords.len(), 33], 1, &device).require_grad();
        let out = pool(&from_coords(coords, 3, x.clone()));
        let grads = (out.clone() * random([3, 33], 2, &device)).sum().backward();
        let mut values = vec![vector(out.inner()), vector(x.grad(&grads).unwrap())];
        values.extend(params.iter().map(|p| vector(p.grad(&grads).unwrap())));
        values
    }

    const NAMES: [&str; 3] = ["output", "x grad", "p grad"];

    #[test]
    fn fused_gem_equals_the_composition_forward_and_backward() {
        // About half the values lie below ε and are clamped.
        for p in [3.0, 1.7] {
            let pool = Gem::new(p, 1e-6, &Device::flex().autodiff());
            assert_all_fused_equal(
                &NAMES,
                &run(|x| pool.forward(x), &[&pool.p]),
                &run(|x| pool.composed(x), &[&pool.p]),
                &format!("GeM p = {p}"),
            );
        }
    }

    #[test]
    fn fused_maximum_equals_the_composition_forward_and_backward() {
        let (fused, composed) = (run(max_per_cloud, &[]), run(max_composed, &[]));
        assert_all_fused_equal(&NAMES, &fused, &composed, "max");
    }
}
