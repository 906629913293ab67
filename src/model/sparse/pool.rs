//! Per-cloud pooling of a sparse tensor's rows (GeM with a learnable p, max, mean), by
//! index-adding rows into their cloud, or by padding each cloud's rows into a dense block.

use super::tensor::SparseTensor;
use crate::profile;
use burn::module::{Module, Param};
use burn::tensor::{Device, IndexingUpdateOp, Int, Tensor, TensorData};

/// The operations' name in `ccl bench --profile` (their backward is Burn's).
const POOLING: &str = "per-cloud pooling";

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

/// Maximum of each cloud's rows: [B, C]. Each cloud's rows are gathered into a block padded
/// with −∞ rows, then reduced.
pub fn max_per_cloud(x: &SparseTensor) -> Tensor<2> {
    profile::operation(POOLING, || {
        let rows = x.coords().batch_of_rows();
        let b = x.context.batch;
        let mut members: Vec<Vec<i64>> = vec![vec![]; b];
        for (r, &cloud) in rows.iter().enumerate() {
            members[cloud].push(r as i64);
        }
        let longest = members.iter().map(Vec::len).max().unwrap_or(0).max(1);
        let pad = rows.len() as i64;
        let idx: Vec<i64> = members
            .iter()
            .flat_map(|m| {
                m.iter()
                    .copied()
                    .chain(std::iter::repeat(pad))
                    .take(longest)
            })
            .collect();
        let [_, c] = x.features.dims();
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
    })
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
            let p = self.p.val().reshape([1, 1]);
            let powered = (x.features.clone().clamp_min(self.eps).log() * p.clone()).exp(); // x^p
            let (sums, counts) = sum_per_cloud(powered, x);
            let device = sums.device();
            let mean = sums / counts_tensor(&counts, &device);
            (mean.log() / p).exp() // mean^(1/p)
        })
    }
}
