//! iCaRL's herding selection (Rebuffi et al., CVPR 2017), with environments for classes: the
//! new environment's share is filled one anchor at a time, each the one that brings the mean
//! of the chosen anchors' descriptors (L2-normalised, under the model just trained) closest to
//! the mean over all its anchors, so the memory's places average out like the environment's.
//! Shares are equal; each anchor gets a random positive.

use super::{Embed, Intake, MemoryBank, MemoryPair, Selection};
use rand::{Rng, RngCore};

pub struct Herding;

impl Selection for Herding {
    fn embeds(&self) -> bool {
        true
    }

    /// The herding order decides; ties fall to the lower scan index.
    fn order(&self, _anchors: &mut [usize], _rng: &mut dyn RngCore) {}

    fn choose(
        &self,
        _bank: &MemoryBank,
        intake: &Intake,
        embed: &mut dyn Embed,
        rng: &mut dyn RngCore,
    ) -> Vec<MemoryPair> {
        let d = embed.embed(intake.environment, intake.anchors, false);
        let rows: Vec<Vec<f64>> = (0..intake.anchors.len()).map(|i| unit(d.row(i))).collect();
        herd(&rows, intake.share)
            .into_iter()
            .map(|i| {
                let anchor = intake.anchors[i];
                let positives = &intake.tuples.positives[anchor];
                MemoryPair {
                    environment: intake.environment,
                    anchor,
                    positive: positives[rng.gen_range(0..positives.len())] as usize,
                    score: None,
                }
            })
            .collect()
    }
}

fn unit(v: &[f32]) -> Vec<f64> {
    let n = v.iter().map(|&x| x as f64 * x as f64).sum::<f64>().sqrt();
    v.iter()
        .map(|&x| x as f64 / n.max(f64::MIN_POSITIVE))
        .collect()
}

/// The first `k` rows in herding order: at step t the row whose addition brings the mean of
/// the rows chosen so far closest (Euclidean) to the mean of all rows.
pub fn herd(rows: &[Vec<f64>], k: usize) -> Vec<usize> {
    let dim = rows.first().map_or(0, Vec::len);
    let n = rows.len() as f64;
    let mean: Vec<f64> = (0..dim)
        .map(|c| rows.iter().map(|r| r[c]).sum::<f64>() / n)
        .collect();
    let mut sum = vec![0.0; dim];
    let mut taken = vec![false; rows.len()];
    let mut order = vec![];
    for t in 1..=k.min(rows.len()) {
        let gap = |r: &[f64]| -> f64 {
            (0..dim)
                .map(|c| (mean[c] - (sum[c] + r[c]) / t as f64).powi(2))
                .sum()
        };
        let best = (0..rows.len())
            .filter(|&i| !taken[i])
            .min_by(|&a, &b| gap(&rows[a]).total_cmp(&gap(&rows[b])).then(a.cmp(&b)))
            .expect("rows remain while t ≤ their count");
        taken[best] = true;
        for (s, v) in sum.iter_mut().zip(&rows[best]) {
            *s += v;
        }
        order.push(best);
    }
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn herding_picks_what_keeps_the_mean_and_not_only_the_typical() {
        // Four of five descriptors point along x, one along y: the mean is (0.8, 0.2). The
        // first pick is an x (distance² 0.08 against 1.28 for y), the second another x
        // ((1, 0) is 0.08 from the mean, (0.5, 0.5) 0.18), the third the y ((2, 1) / 3 is
        // 0.036 from the mean, (1, 0) 0.08), then the remaining x's.
        let x = vec![1.0, 0.0];
        let y = vec![0.0, 1.0];
        let rows = vec![x.clone(), y, x.clone(), x.clone(), x];
        assert_eq!(herd(&rows, 5), [0, 2, 1, 3, 4]);
        assert_eq!(herd(&rows, 3), [0, 2, 1]);
        assert_eq!(herd(&rows, 9).len(), 5);
        assert!(herd(&rows, 0).is_empty());
    }

    #[test]
    fn descriptors_are_compared_as_directions() {
        assert_eq!(unit(&[3.0, 4.0]), [0.6, 0.8]);
    }
}
