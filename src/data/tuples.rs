//! Training tuples: for every training scan, its positives (other scans within `positive_m`)
//! and its non-negatives (scans within `non_negative_m`, itself included). Everything else is a
//! negative. Built through a grid index, so 25k scans take milliseconds, not O(N²).

use super::spatial::GridIndex;
use rayon::prelude::*;

#[derive(Clone, Debug, PartialEq)]
pub struct Tuples {
    /// Sorted indices of each scan's positives (itself excluded).
    pub positives: Vec<Vec<u32>>,
    /// Sorted indices of each scan's non-negatives (itself included).
    pub non_negatives: Vec<Vec<u32>>,
}

impl Tuples {
    pub fn build(positions: &[[f64; 2]], positive_m: f64, non_negative_m: f64) -> Tuples {
        let index = GridIndex::new(positions, non_negative_m.max(1e-6));
        let (positives, non_negatives) = (0..positions.len())
            .into_par_iter()
            .map(|i| {
                let near = index.within(positions[i], non_negative_m);
                let p = positions[i];
                let pos = near
                    .iter()
                    .copied()
                    .filter(|&j| {
                        j as usize != i
                            && super::spatial::distance(p, positions[j as usize]) <= positive_m
                    })
                    .collect();
                (pos, near)
            })
            .unzip();
        Tuples {
            positives,
            non_negatives,
        }
    }

    /// Tuples of several sets side by side, indices offset in order: a scan of one part is a
    /// negative of every scan of another (they are different places by construction).
    pub fn concat(parts: &[Tuples]) -> Tuples {
        let mut out = Tuples {
            positives: vec![],
            non_negatives: vec![],
        };
        for part in parts {
            let offset = out.len() as u32;
            let shift = |v: &Vec<u32>| v.iter().map(|&j| j + offset).collect::<Vec<u32>>();
            out.positives.extend(part.positives.iter().map(shift));
            out.non_negatives
                .extend(part.non_negatives.iter().map(shift));
        }
        out
    }

    pub fn len(&self) -> usize {
        self.positives.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positives.is_empty()
    }

    pub fn mean_positives(&self) -> f64 {
        let total: usize = self.positives.iter().map(Vec::len).sum();
        total as f64 / self.len().max(1) as f64
    }

    /// Whether scan `j` is a negative of scan `i`.
    pub fn is_negative(&self, i: usize, j: usize) -> bool {
        self.non_negatives[i].binary_search(&(j as u32)).is_err()
    }
}
