//! CCL's feature pool (REFERENCE §4): one key feature per sample of the training set, memory
//! included. Random unit vectors in the first step, a pass of the key encoder at the start of
//! every later one; each batch's keys overwrite their rows after the update. Each query draws
//! its negatives uniformly from the rows that are not its non-negatives, so geographic
//! neighbours are never pushed apart.

use super::config::Negatives;
use super::dataset::TrainingSet;
use crate::data::preprocess::Cloud;
use crate::data::tuples::Tuples;
use crate::model::encoder::Encoder;
use crate::model::input::{eval_subsample, to_tensor};
use burn::tensor::{Device, Tensor, TensorData};
use rand::seq::index::sample;
use rand::Rng;
use rand_distr::StandardNormal;

pub struct FeaturePool {
    pub dim: usize,
    /// Row-major [rows, dim], unit rows.
    pub rows: Vec<f32>,
}

fn normalize_rows(rows: &mut [f32], dim: usize) {
    for r in rows.chunks_mut(dim) {
        let n = r.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        r.iter_mut().for_each(|v| *v /= n);
    }
}

impl FeaturePool {
    /// `len` random unit vectors.
    pub fn random(len: usize, dim: usize, rng: &mut impl Rng) -> FeaturePool {
        let mut rows: Vec<f32> = (0..len * dim).map(|_| rng.sample(StandardNormal)).collect();
        normalize_rows(&mut rows, dim);
        FeaturePool { dim, rows }
    }

    /// The key encoder's projection of every sample (fixed evaluation subsample, no
    /// augmentation), `batch` clouds at a time on a plain `device`.
    pub fn from_keys(
        key: &Encoder,
        set: &TrainingSet,
        points: usize,
        batch: usize,
        device: &Device,
    ) -> FeaturePool {
        let dim = key.projection_dim();
        let mut rows = Vec::with_capacity(set.len() * dim);
        for start in (0..set.len()).step_by(batch.max(1)) {
            let end = (start + batch).min(set.len());
            let prepared: Vec<Cloud> = (start..end)
                .map(|i| eval_subsample(&set.clouds[i], points, i))
                .collect();
            let (_, z) = key.forward(to_tensor(&prepared, points, device)); // [b, D]
            rows.extend(
                z.into_data()
                    .convert::<f32>()
                    .try_into_vec::<f32>()
                    .expect("float keys"),
            );
        }
        normalize_rows(&mut rows, dim);
        FeaturePool { dim, rows }
    }

    pub fn len(&self) -> usize {
        self.rows.len() / self.dim
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// The pool as a constant [rows, dim] tensor.
    pub fn tensor(&self, device: &Device) -> Tensor<2> {
        Tensor::from_data(
            TensorData::new(self.rows.clone(), [self.len(), self.dim]),
            device,
        )
    }

    /// Rows `indices` ← `keys` (row-major [indices.len(), dim], unit rows).
    pub fn overwrite(&mut self, indices: &[usize], keys: &[f32]) {
        for (k, &i) in indices.iter().enumerate() {
            self.rows[i * self.dim..(i + 1) * self.dim]
                .copy_from_slice(&keys[k * self.dim..(k + 1) * self.dim]);
        }
    }

    /// For each query sample, which pool rows it draws as negatives: row-major
    /// [queries.len(), rows]. Only rows that are not the query's non-negatives are candidates.
    pub fn draw(
        &self,
        tuples: &Tuples,
        queries: &[usize],
        negatives: Negatives,
        rng: &mut impl Rng,
    ) -> Vec<bool> {
        draw_negatives(tuples, self.len(), queries, negatives, rng)
    }
}

/// See [`FeaturePool::draw`].
pub fn draw_negatives(
    tuples: &Tuples,
    rows: usize,
    queries: &[usize],
    negatives: Negatives,
    rng: &mut impl Rng,
) -> Vec<bool> {
    let mut drawn = vec![false; queries.len() * rows];
    for (b, &q) in queries.iter().enumerate() {
        let candidates: Vec<usize> = (0..rows).filter(|&r| tuples.is_negative(q, r)).collect();
        let take = negatives.take(candidates.len());
        let out = &mut drawn[b * rows..(b + 1) * rows];
        if take == candidates.len() {
            candidates.iter().for_each(|&r| out[r] = true);
        } else {
            for k in sample(rng, candidates.len(), take) {
                out[candidates[k]] = true;
            }
        }
    }
    drawn
}
