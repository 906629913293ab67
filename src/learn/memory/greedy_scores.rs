//! LifelongPR's greedy memory policies (Zou et al., T-ITS 2026, their `memory.py`): which of
//! a finished environment's training pairs to remember, and which of an old environment's
//! pairs to give up, both scored on the descriptors of the model just trained.
//!
//! Selection: KMeans on [descriptor ‖ position centred on the environment's mean] (min(20,
//! anchors / 50) clusters); per member j of a cluster, representativeness s1 = sim(q_j, centre),
//! diversity s2 = 1 − mean sim to the other members; the 50 best of each cluster by s1 + s2 stay
//! candidates, scored s1 + s2 + s3 + s4 with uncertainty s3 = 1 − sim(q_j, q'_j) (q' an
//! augmented copy) and s4 = ± max sim to the memory's anchors; then round-robin over the
//! clusters by rank. Each chosen anchor's positive: random for the first ten, then the one that
//! keeps the histogram of similarities among the chosen clouds closest to uniform. Forgetting:
//! an old pair's stored score × normalised (s2' + s3'), s2' = 1 − max sim to the other pairs of
//! its environment; the lowest go first. sim(a, b) = (cos(a, b) + 1) / 2 throughout.

use super::MemorySimilarity;
use crate::data::tuples::Tuples;
use crate::eval::knn::Descriptors;
use linfa::traits::{Fit, Predict};
use linfa::DatasetBase;
use linfa_clustering::KMeans;
use linfa_ndarray::Array2;
use rand::{Rng, SeedableRng};

/// Cluster members kept as candidates after the representativeness + diversity cut.
const PER_CLUSTER: usize = 50;
/// Anchors per cluster, and the most clusters.
const ANCHORS_PER_CLUSTER: usize = 50;
const MAX_CLUSTERS: usize = 20;
/// Positives drawn at random before the histogram criterion takes over.
const RANDOM_POSITIVES: usize = 10;
const HISTOGRAM_BINS: usize = 10;

/// An environment's training scans as the model just trained describes them.
pub struct Views<'a> {
    /// Row i: training scan i.
    pub plain: &'a Descriptors,
    /// Row i: an augmented copy of training scan i.
    pub augmented: &'a Descriptors,
    pub positions: &'a [[f64; 2]],
}

/// A pair the greedy selection chose, with its score (normalised over the chosen).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Chosen {
    pub anchor: usize,
    pub positive: usize,
    pub score: f64,
}

/// (cos(a, b) + 1) / 2, in [0, 1].
pub fn sim(a: &[f32], b: &[f32]) -> f64 {
    let (mut ab, mut aa, mut bb) = (0.0f64, 0.0f64, 0.0f64);
    for (&x, &y) in a.iter().zip(b) {
        ab += x as f64 * y as f64;
        aa += x as f64 * x as f64;
        bb += y as f64 * y as f64;
    }
    let cos = if aa > 0.0 && bb > 0.0 {
        ab / (aa.sqrt() * bb.sqrt())
    } else {
        0.0
    };
    (cos + 1.0) / 2.0
}

/// Cluster index of each anchor: KMeans (k-means++, seeded) on descriptor ‖ centred position.
fn clusters(views: &Views, anchors: &[usize], seed: u64) -> (usize, Vec<usize>) {
    let k = (anchors.len() / ANCHORS_PER_CLUSTER).clamp(1, MAX_CLUSTERS);
    if k == 1 {
        return (1, vec![0; anchors.len()]);
    }
    let dim = views.plain.dim;
    let n = anchors.len() as f64;
    let mean = anchors.iter().fold([0.0; 2], |m, &a| {
        let p = views.positions[a];
        [m[0] + p[0] / n, m[1] + p[1] / n]
    });
    let mut features = Array2::<f64>::zeros((anchors.len(), dim + 2));
    for (r, &a) in anchors.iter().enumerate() {
        for (c, &v) in views.plain.row(a).iter().enumerate() {
            features[[r, c]] = v as f64;
        }
        features[[r, dim]] = views.positions[a][0] - mean[0];
        features[[r, dim + 1]] = views.positions[a][1] - mean[1];
    }
    let data = DatasetBase::from(features);
    let model = KMeans::params_with_rng(k, rand_chacha::ChaCha8Rng::seed_from_u64(seed))
        .max_n_iterations(300)
        .tolerance(1e-4)
        .fit(&data)
        .expect("k ≤ anchors, finite features");
    (k, model.predict(&data).to_vec())
}

/// Up to `share` pairs of the environment described by `views`, best first (the round-robin
/// order), among `anchors` (training scans with at least one positive). `memory` holds the
/// current memory's anchors under the new model.
pub fn select(
    views: &Views,
    tuples: &Tuples,
    anchors: &[usize],
    share: usize,
    memory: &[Vec<f32>],
    memory_similarity: MemorySimilarity,
    rng: &mut (impl Rng + ?Sized),
) -> Vec<Chosen> {
    let (k, label) = clusters(views, anchors, rng.gen());
    let q = |a: usize| views.plain.row(a);
    // Per cluster: (anchor, score) of its candidates, best first.
    let mut ranked: Vec<Vec<(usize, f64)>> = vec![];
    for c in 0..k {
        let members: Vec<usize> = (0..anchors.len())
            .filter(|&i| label[i] == c)
            .map(|i| anchors[i])
            .collect();
        if members.is_empty() {
            continue;
        }
        let mut centre = vec![0.0f32; views.plain.dim];
        for &m in &members {
            for (s, &v) in centre.iter_mut().zip(q(m)) {
                *s += v / members.len() as f32;
            }
        }
        let mut scored: Vec<(usize, f64)> = members
            .iter()
            .map(|&j| {
                let s1 = sim(q(j), &centre);
                let others = members.len().saturating_sub(1).max(1) as f64;
                let s2 = 1.0
                    - members
                        .iter()
                        .filter(|&&o| o != j)
                        .map(|&o| sim(q(j), q(o)))
                        .sum::<f64>()
                        / others;
                (j, s1 + s2)
            })
            .collect();
        scored.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        scored.truncate(PER_CLUSTER);
        for (j, s) in &mut scored {
            let s3 = 1.0 - sim(q(*j), views.augmented.row(*j));
            let s4 = memory.iter().map(|m| sim(q(*j), m)).fold(0.0f64, f64::max);
            *s += s3
                + match memory_similarity {
                    MemorySimilarity::Reward => s4,
                    MemorySimilarity::Penalise => -s4,
                };
        }
        scored.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        ranked.push(scored);
    }
    let depth = ranked.iter().map(Vec::len).max().unwrap_or(0);
    let picked: Vec<(usize, f64)> = (0..depth)
        .flat_map(|rank| ranked.iter().filter_map(move |r| r.get(rank).copied()))
        .take(share)
        .collect();
    let positives = choose_positives(views, tuples, &picked, rng);
    let total: f64 = picked.iter().map(|p| p.1.max(f64::EPSILON)).sum();
    picked
        .iter()
        .zip(positives)
        .map(|(&(anchor, score), positive)| Chosen {
            anchor,
            positive,
            score: score.max(f64::EPSILON) / total,
        })
        .collect()
}

fn bin(s: f64) -> usize {
    ((s * HISTOGRAM_BINS as f64) as usize).min(HISTOGRAM_BINS - 1)
}

/// One positive per picked anchor: random for the first few, then the positive whose
/// similarities to the clouds chosen so far bring their histogram closest to uniform.
fn choose_positives(
    views: &Views,
    tuples: &Tuples,
    picked: &[(usize, f64)],
    rng: &mut (impl Rng + ?Sized),
) -> Vec<usize> {
    let q = |a: usize| views.plain.row(a);
    let mut chosen: Vec<usize> = vec![];
    let mut histogram = [0.0f64; HISTOGRAM_BINS];
    let add = |chosen: &mut Vec<usize>, histogram: &mut [f64; HISTOGRAM_BINS], s: usize| {
        for &o in chosen.iter() {
            histogram[bin(sim(q(s), q(o)))] += 1.0;
        }
        chosen.push(s);
    };
    let uniformity = |h: &[f64; HISTOGRAM_BINS]| {
        let norm = h.iter().map(|v| v * v).sum::<f64>().sqrt();
        h.iter().sum::<f64>() / (norm * (HISTOGRAM_BINS as f64).sqrt()).max(f64::EPSILON)
    };
    let mut out = vec![];
    for (i, &(anchor, _)) in picked.iter().enumerate() {
        add(&mut chosen, &mut histogram, anchor);
        let candidates = &tuples.positives[anchor];
        let positive = if i < RANDOM_POSITIVES {
            candidates[rng.gen_range(0..candidates.len())] as usize
        } else {
            let mut best = (f64::NEG_INFINITY, candidates[0] as usize);
            for &p in candidates {
                let mut h = histogram;
                for &o in &chosen {
                    h[bin(sim(q(p as usize), q(o)))] += 1.0;
                }
                let u = uniformity(&h);
                if u > best.0 {
                    best = (u, p as usize);
                }
            }
            best.1
        };
        add(&mut chosen, &mut histogram, positive);
        out.push(positive);
    }
    out
}

/// Keep scores of one old environment's memory pairs (anchor descriptors under the new model,
/// plain and augmented; their stored scores): stored × normalised (s2' + s3'), summing to 1.
pub fn keep_scores(plain: &[Vec<f32>], augmented: &[Vec<f32>], stored: &[f64]) -> Vec<f64> {
    let n = plain.len();
    let info: Vec<f64> = (0..n)
        .map(|i| {
            let nearest = (0..n)
                .filter(|&j| j != i)
                .map(|j| sim(&plain[i], &plain[j]))
                .fold(0.0f64, f64::max);
            (1.0 - nearest) + (1.0 - sim(&plain[i], &augmented[i]))
        })
        .collect();
    let info_total: f64 = info.iter().sum::<f64>().max(f64::EPSILON);
    let keep: Vec<f64> = (0..n)
        .map(|i| (stored[i] * info[i] / info_total).max(f64::MIN_POSITIVE))
        .collect();
    let total: f64 = keep.iter().sum();
    keep.iter().map(|v| v / total).collect()
}

#[cfg(test)]
mod tests {
    //! Known answers worked out by hand on two-dimensional descriptors, where
    //! sim = (cos + 1) / 2 takes the values 1 (same direction), ½ (orthogonal) and 0 (opposite).
    use super::*;

    fn descriptors(rows: &[[f32; 2]]) -> Descriptors {
        Descriptors::new(2, rows.iter().flatten().copied().collect())
    }

    fn tuples(positives: Vec<Vec<u32>>) -> Tuples {
        let non_negatives = (0..positives.len() as u32).map(|i| vec![i]).collect();
        Tuples {
            positives,
            non_negatives,
        }
    }

    #[test]
    fn the_four_scores_rank_and_weigh_the_pairs() {
        // q0 = q1 = x, q2 = y: centre (2, 1) / 3, so s1 = (1 + 2/√5) / 2 for q0, q1 and
        // (1 + 1/√5) / 2 for q2; s2 = 1 − mean sim to the others = ¼, ¼, ½. Augmented copies
        // x, y, y: s3 = 0, ½, 0. Memory anchor −x: s4 = 0, 0, ½.
        let plain = descriptors(&[[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]);
        let augmented = descriptors(&[[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]]);
        let positions = [[0.0, 0.0], [4.0, 0.0], [8.0, 0.0]];
        let views = Views {
            plain: &plain,
            augmented: &augmented,
            positions: &positions,
        };
        let t = tuples(vec![vec![1], vec![0, 2], vec![1]]);
        let memory = vec![vec![-1.0f32, 0.0]];
        let s1_x = (1.0 + 2.0 / 5f64.sqrt()) / 2.0;
        let s1_y = (1.0 + 1.0 / 5f64.sqrt()) / 2.0;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);

        // Penalised memory similarity: q1 (s1 + ¼ + ½), q0 (s1 + ¼), q2 (s1 + ½ − ½).
        let chosen = select(
            &views,
            &t,
            &[0, 1, 2],
            3,
            &memory,
            MemorySimilarity::Penalise,
            &mut rng,
        );
        let order: Vec<usize> = chosen.iter().map(|c| c.anchor).collect();
        assert_eq!(order, [1, 0, 2]);
        let raw = [s1_x + 0.75, s1_x + 0.25, s1_y];
        let total: f64 = raw.iter().sum();
        for (c, r) in chosen.iter().zip(raw) {
            assert!((c.score - r / total).abs() < 1e-6, "{chosen:?}");
            assert!(t.positives[c.anchor].contains(&(c.positive as u32)));
        }
        // s1_y / total is exactly 1/5 with these descriptors.
        assert!((chosen[2].score - 0.2).abs() < 1e-6);

        // Rewarded: q2 gains ½ instead of losing it and comes first; a share of 2 stops there.
        let chosen = select(
            &views,
            &t,
            &[0, 1, 2],
            2,
            &memory,
            MemorySimilarity::Reward,
            &mut rng,
        );
        let order: Vec<usize> = chosen.iter().map(|c| c.anchor).collect();
        assert_eq!(order, [2, 1]);
    }

    #[test]
    fn round_robin_takes_each_cluster_in_turn() {
        // 100 anchors make two clusters (anchors / 50): 60 scans near x at one end of the
        // route, 40 near y at the other. Picks alternate between them until the share is met.
        let mut rows = vec![];
        let mut positions = vec![];
        for i in 0..100 {
            let wobble = 0.01 * (i % 7) as f32;
            rows.push(if i < 60 { [1.0, wobble] } else { [wobble, 1.0] });
            positions.push([if i < 60 { i as f64 } else { 1000.0 + i as f64 }, 0.0]);
        }
        let plain = descriptors(&rows);
        let views = Views {
            plain: &plain,
            augmented: &plain,
            positions: &positions,
        };
        let t = tuples((0..100u32).map(|i| vec![i ^ 1]).collect());
        let anchors: Vec<usize> = (0..100).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let chosen = select(
            &views,
            &t,
            &anchors,
            30,
            &[],
            MemorySimilarity::Reward,
            &mut rng,
        );
        assert_eq!(chosen.len(), 30);
        let side: Vec<bool> = chosen.iter().map(|c| c.anchor < 60).collect();
        for pair in side.windows(2) {
            assert_ne!(pair[0], pair[1], "not alternating: {side:?}");
        }
        let sum: f64 = chosen.iter().map(|c| c.score).sum();
        assert!((sum - 1.0).abs() < 1e-9);
    }

    #[test]
    fn after_ten_random_positives_the_histogram_rule_picks_the_one_that_spreads_it() {
        // Scans 0–20 all point along x, so every similarity among the chosen lands in the top
        // bin. The eleventh anchor may take scan 21 (x: the top bin again) or scan 22 (−x:
        // similarity 0, the bottom bin); the second brings the histogram closer to uniform.
        let mut rows = vec![[1.0f32, 0.0]; 22];
        rows.push([-1.0, 0.0]);
        let plain = descriptors(&rows);
        let positions = vec![[0.0, 0.0]; 23];
        let views = Views {
            plain: &plain,
            augmented: &plain,
            positions: &positions,
        };
        let mut positives: Vec<Vec<u32>> = (0..10).map(|i| vec![11 + i]).collect();
        positives.push(vec![21, 22]);
        positives.resize(23, vec![0]);
        let t = tuples(positives);
        let picked: Vec<(usize, f64)> = (0..11).map(|a| (a, 1.0)).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let out = choose_positives(&views, &t, &picked, &mut rng);
        assert_eq!(out, [11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 22]);
    }

    #[test]
    fn forgetting_keeps_what_is_distinct_and_unstable() {
        // Anchors x, x, y with augmented copies x, y, y: s2' = 1 − nearest sim = 0, 0, ½ and
        // s3' = 1 − sim to the augmented copy = 0, ½, 0, so the information is 0, ½, ½ of a
        // total 1. Stored scores ½, ¼, ¼ give keep ∝ 0, ⅛, ⅛: the first pair goes first.
        let x = vec![1.0f32, 0.0];
        let y = vec![0.0f32, 1.0];
        let keep = keep_scores(
            &[x.clone(), x.clone(), y.clone()],
            &[x, y.clone(), y],
            &[0.5, 0.25, 0.25],
        );
        assert!(keep[0] < 1e-12, "{keep:?}");
        assert!(
            (keep[1] - 0.5).abs() < 1e-9 && (keep[2] - 0.5).abs() < 1e-9,
            "{keep:?}"
        );
    }
}
