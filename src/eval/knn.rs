//! Exact nearest-neighbour retrieval of global descriptors.
//!
//! Squared Euclidean distances come from one matrix product per block of queries
//! (‖q‖² + ‖d‖² − 2·q·dᵀ, through [`crate::ops::flex_op::gemm`]), blocks run in parallel, and each
//! query keeps its `n` best admissible matches. 25k × 3k × 256 takes about a second on 2 cores.

use crate::ops::flex_op::{gemm, Matrix};
use rayon::prelude::*;

/// Row-major descriptors, one row per scan.
#[derive(Clone, Debug, PartialEq)]
pub struct Descriptors {
    pub dim: usize,
    pub data: Vec<f32>,
}

impl Descriptors {
    pub fn new(dim: usize, data: Vec<f32>) -> Descriptors {
        assert!(
            dim > 0 && data.len().is_multiple_of(dim),
            "descriptor data is not a whole number of rows"
        );
        Descriptors { dim, data }
    }

    pub fn from_rows(rows: &[Vec<f32>]) -> Descriptors {
        let dim = rows.first().map_or(1, Vec::len);
        Descriptors::new(dim, rows.concat())
    }

    pub fn len(&self) -> usize {
        self.data.len() / self.dim
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }

    fn gather(&self, rows: &[usize]) -> Vec<f32> {
        let mut out = Vec::with_capacity(rows.len() * self.dim);
        for &r in rows {
            out.extend_from_slice(self.row(r));
        }
        out
    }
}

/// Decides whether database row `d` may be returned for query row `q` (both global rows).
pub type Admit<'a> = dyn Fn(usize, usize) -> bool + Sync + 'a;

/// Retrieves, for each query, up to `n` database rows, best first.
pub trait Matcher: Sync {
    fn top_n(
        &self,
        database: &[usize],
        queries: &[usize],
        n: usize,
        admit: &Admit,
    ) -> Vec<Vec<usize>>;
}

/// Plain Euclidean retrieval over a descriptor matrix.
pub struct Euclidean<'a>(pub &'a Descriptors);

impl Matcher for Euclidean<'_> {
    fn top_n(
        &self,
        database: &[usize],
        queries: &[usize],
        n: usize,
        admit: &Admit,
    ) -> Vec<Vec<usize>> {
        top_n_scored(self.0, database, queries, n, admit)
            .into_iter()
            .map(|r| r.into_iter().map(|(i, _)| i).collect())
            .collect()
    }
}

const BLOCK: usize = 128;

/// The `n` nearest admissible database rows of every query with their squared distances.
pub fn top_n_scored(
    desc: &Descriptors,
    database: &[usize],
    queries: &[usize],
    n: usize,
    admit: &Admit,
) -> Vec<Vec<(usize, f32)>> {
    let dim = desc.dim;
    let db = desc.gather(database);
    let db_norm: Vec<f32> = db
        .chunks_exact(dim)
        .map(|r| r.iter().map(|v| v * v).sum())
        .collect();
    let m = database.len();
    queries
        .par_chunks(BLOCK)
        .flat_map_iter(|block| {
            let q = desc.gather(block);
            let mut prod = vec![0.0f32; block.len() * m];
            if m > 0 {
                // prod = q · dbᵀ  ([b, dim] × [dim, m]).
                let (lhs, rhs) = (Matrix::row_major(&q, dim), Matrix::row_major(&db, dim).t());
                gemm(lhs, rhs, &mut prod, (block.len(), dim, m), false);
            }
            block
                .iter()
                .enumerate()
                .map(|(bi, &qrow)| {
                    let qn: f32 = q[bi * dim..(bi + 1) * dim].iter().map(|v| v * v).sum();
                    let row = &prod[bi * m..(bi + 1) * m];
                    let mut cand: Vec<(usize, f32)> = (0..m)
                        .filter(|&j| admit(qrow, database[j]))
                        .map(|j| (database[j], (qn + db_norm[j] - 2.0 * row[j]).max(0.0)))
                        .collect();
                    select_best(&mut cand, n);
                    cand
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

/// Keeps the `n` smallest by score (ties by index), sorted.
pub fn select_best(cand: &mut Vec<(usize, f32)>, n: usize) {
    let cmp = |a: &(usize, f32), b: &(usize, f32)| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0));
    if cand.len() > n && n > 0 {
        cand.select_nth_unstable_by(n - 1, cmp);
        cand.truncate(n);
    }
    cand.truncate(n);
    cand.sort_by(cmp);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_brute_force() {
        let mut state = 12345u64;
        let mut next = || {
            state = crate::rng::mix(state);
            (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        };
        let dim = 7;
        let desc = Descriptors::new(dim, (0..300 * dim).map(|_| next()).collect());
        let db: Vec<usize> = (0..200).collect();
        let q: Vec<usize> = (200..300).collect();
        let got = Euclidean(&desc).top_n(&db, &q, 3, &|_, d| d % 5 != 0);
        for (qi, res) in q.iter().zip(&got) {
            let mut all: Vec<(usize, f32)> = db
                .iter()
                .filter(|&&d| d % 5 != 0)
                .map(|&d| {
                    let s: f32 = (0..dim)
                        .map(|k| (desc.row(*qi)[k] - desc.row(d)[k]).powi(2))
                        .sum();
                    (d, s)
                })
                .collect();
            all.sort_by(|a, b| a.1.total_cmp(&b.1));
            let want: Vec<usize> = all[..3].iter().map(|x| x.0).collect();
            assert_eq!(res, &want);
        }
    }
}
