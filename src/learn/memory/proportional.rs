//! `selection = "random"`: the bank as a reservoir sample over every training anchor seen so
//! far holds it in expectation, each environment's share in proportion to its anchors
//! (largest remainder), filled with random anchors.

use super::{MemoryBank, Selection};

pub struct Proportional;

impl Selection for Proportional {
    fn shares(&self, bank: &mut MemoryBank, environment: usize, anchors: usize) -> Vec<usize> {
        let n = bank.composition().len().max(environment + 1);
        bank.seen.resize(n, 0);
        bank.seen[environment] = anchors;
        let total: usize = bank.seen.iter().sum();
        let exact: Vec<f64> = bank
            .seen
            .iter()
            .map(|&s| bank.capacity as f64 * s as f64 / total.max(1) as f64)
            .collect();
        let mut t: Vec<usize> = exact.iter().map(|v| v.floor() as usize).collect();
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| {
            (exact[b] - exact[b].floor())
                .total_cmp(&(exact[a] - exact[a].floor()))
                .then(a.cmp(&b))
        });
        let left = bank.capacity.min(total) - t.iter().sum::<usize>();
        for &e in order.iter().take(left) {
            t[e] += 1;
        }
        t.iter().zip(&bank.seen).map(|(&t, &s)| t.min(s)).collect()
    }
}
