//! Pair batches (REFERENCE §3): pick an unused scan, then one of its positives; B pairs make a
//! batch of 2B clouds ordered [a1..aB, p1..pB].

use crate::data::tuples::Tuples;
use rand::seq::SliceRandom;
use rand::Rng;

/// The batches of one epoch, as scan indices `[a1..aB, p1..pB]`, drawn from the first
/// `limit` scans (their positives lie among them). Scans without positives never anchor; a
/// scan is used at most once per epoch; the last incomplete batch is dropped.
pub fn epoch_batches(
    tuples: &Tuples,
    limit: usize,
    pairs_per_batch: usize,
    rng: &mut impl Rng,
) -> Vec<Vec<usize>> {
    let mut order: Vec<usize> = (0..limit.min(tuples.len())).collect();
    order.shuffle(rng);
    let mut used = vec![false; tuples.len()];
    let mut batches = vec![];
    let (mut anchors, mut positives) = (vec![], vec![]);
    for a in order {
        if used[a] {
            continue;
        }
        let free: Vec<u32> = tuples.positives[a]
            .iter()
            .copied()
            .filter(|&p| (p as usize) < limit && !used[p as usize])
            .collect();
        let Some(&p) = free.choose(rng) else { continue };
        used[a] = true;
        used[p as usize] = true;
        anchors.push(a);
        positives.push(p as usize);
        if anchors.len() == pairs_per_batch {
            let mut batch = std::mem::take(&mut anchors);
            batch.append(&mut positives);
            batches.push(batch);
        }
    }
    batches
}

/// Each batch `[a1..aB, p1..pB]` extended with memory pairs to `[a.., m_a.., p.., m_p..]`,
/// cycling through the pairs in a fresh random order, `per_batch` at a time.
pub fn with_memory(
    batches: Vec<Vec<usize>>,
    memory: &[[usize; 2]],
    per_batch: usize,
    rng: &mut impl Rng,
) -> Vec<Vec<usize>> {
    if memory.is_empty() {
        return batches;
    }
    let per_batch = per_batch.min(memory.len());
    let mut order: Vec<usize> = vec![];
    batches
        .into_iter()
        .map(|batch| {
            let mut chosen = vec![];
            while chosen.len() < per_batch {
                if order.is_empty() {
                    order = (0..memory.len()).collect();
                    order.shuffle(rng);
                }
                let m = order.pop().expect("refilled");
                if !chosen.contains(&m) {
                    chosen.push(m);
                }
            }
            let half = batch.len() / 2;
            let mut out = batch[..half].to_vec();
            out.extend(chosen.iter().map(|&m| memory[m][0]));
            out.extend_from_slice(&batch[half..]);
            out.extend(chosen.iter().map(|&m| memory[m][1]));
            out
        })
        .collect()
}

/// Boolean [n, n] masks of a batch: `positive[i][j]` and `negative[i][j]`, row-major.
pub fn batch_masks(tuples: &Tuples, batch: &[usize]) -> (Vec<bool>, Vec<bool>) {
    let n = batch.len();
    let mut positive = vec![false; n * n];
    let mut negative = vec![false; n * n];
    for (i, &a) in batch.iter().enumerate() {
        for (j, &b) in batch.iter().enumerate() {
            positive[i * n + j] = i != j && tuples.positives[a].binary_search(&(b as u32)).is_ok();
            negative[i * n + j] = tuples.is_negative(a, b);
        }
    }
    (positive, negative)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn batches_are_pairs_of_positives_without_reuse() {
        let positions: Vec<[f64; 2]> = (0..200)
            .map(|i| [(i / 2) as f64 * 30.0, (i % 2) as f64 * 3.0])
            .collect();
        let t = Tuples::build(&positions, 10.0, 50.0);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let batches = epoch_batches(&t, t.len(), 8, &mut rng);
        assert!(batches.len() >= 10);
        let mut seen = std::collections::HashSet::new();
        for b in &batches {
            assert_eq!(b.len(), 16);
            for k in 0..8 {
                assert!(t.positives[b[k]].contains(&(b[k + 8] as u32)));
            }
            for &s in b {
                assert!(seen.insert(s));
            }
        }
    }
}
