//! Recall of place retrieval under the two evaluation protocols of the benchmarks
//! (REFERENCE §2). Every figure is a percentage.

use super::knn::{Descriptors, Matcher};
use crate::data::environment::{EvalProtocol, Session};
use crate::data::matches::revisits;
use crate::data::spatial::{distance, GridIndex};

/// Result of the multi-session protocol.
#[derive(Clone, Debug, PartialEq)]
pub struct MultiSessionRecall {
    pub recall_at_1: f64,
    pub recall_at_1_percent: f64,
    /// (database session, query session, R@1, R@1%) for every scored pair.
    pub pairs: Vec<(usize, usize, f64, f64)>,
}

/// Result of the single-session protocol.
#[derive(Clone, Debug, PartialEq)]
pub struct SingleSessionRecall {
    pub recall_at_1: f64,
    pub revisits: usize,
    /// (sequence, R@1, revisits) per sequence with at least one revisit.
    pub sequences: Vec<(usize, f64, usize)>,
}

/// Python's `round` (half to even), as the published evaluation scripts use for N = 1 %.
fn round_half_even(x: f64) -> f64 {
    let r = x.round();
    if (x - x.trunc()).abs() == 0.5 && r % 2.0 != 0.0 {
        r - x.signum()
    } else {
        r
    }
}

/// Every ordered pair (database i, queries j), i ≠ j, of sessions in the same group; queries
/// without a true neighbour within `threshold_m` are skipped; the environment's figure is the
/// mean over pairs that scored at least one query.
pub fn multi_session(
    matcher: &dyn Matcher,
    positions: &[[f64; 2]],
    sessions: &[Session],
    threshold_m: f64,
) -> MultiSessionRecall {
    let mut pairs = vec![];
    for (i, db) in sessions.iter().enumerate() {
        let db_pos: Vec<[f64; 2]> = db.database.iter().map(|&d| positions[d]).collect();
        let index = GridIndex::new(&db_pos, threshold_m);
        let n_pct = round_half_even(db.database.len() as f64 / 100.0).max(1.0) as usize;
        for (j, q) in sessions.iter().enumerate() {
            if i == j || q.group != db.group || q.queries.is_empty() {
                continue;
            }
            // True neighbours of each query, as sorted global rows of the database.
            let truth: Vec<Vec<usize>> = q
                .queries
                .iter()
                .map(|&r| {
                    index
                        .within(positions[r], threshold_m)
                        .iter()
                        .map(|&l| db.database[l as usize])
                        .collect()
                })
                .map(|mut v: Vec<usize>| {
                    v.sort_unstable();
                    v
                })
                .collect();
            let scored: Vec<usize> = (0..q.queries.len())
                .filter(|&k| !truth[k].is_empty())
                .collect();
            if scored.is_empty() {
                continue;
            }
            let rows: Vec<usize> = scored.iter().map(|&k| q.queries[k]).collect();
            let top = matcher.top_n(&db.database, &rows, n_pct, &|_, _| true);
            let (mut hit1, mut hit_pct) = (0usize, 0usize);
            for (&k, ranked) in scored.iter().zip(&top) {
                let is_true = |d: &usize| truth[k].binary_search(d).is_ok();
                if ranked.first().is_some_and(is_true) {
                    hit1 += 1;
                }
                if ranked.iter().take(n_pct).any(is_true) {
                    hit_pct += 1;
                }
            }
            let n = scored.len() as f64;
            pairs.push((i, j, 100.0 * hit1 as f64 / n, 100.0 * hit_pct as f64 / n));
        }
    }
    let mean = |f: fn(&(usize, usize, f64, f64)) -> f64| {
        if pairs.is_empty() {
            0.0
        } else {
            pairs.iter().map(f).sum::<f64>() / pairs.len() as f64
        }
    };
    MultiSessionRecall {
        recall_at_1: mean(|p| p.2),
        recall_at_1_percent: mean(|p| p.3),
        pairs,
    }
}

/// Each sequence in time order: a query is compared only with scans at least
/// `exclude_recent_s` older; it is a revisit if one of those lies within `threshold_m`, and
/// correct if its top-1 does. R@1 = correct / revisits; the environment's figure is the mean
/// over sequences with revisits.
pub fn single_session(
    matcher: &dyn Matcher,
    positions: &[[f64; 2]],
    seconds: &[f64],
    sequences: &[Vec<usize>],
    threshold_m: f64,
    exclude_recent_s: f64,
) -> SingleSessionRecall {
    let mut per_seq = vec![];
    let mut all_revisits = 0usize;
    for (s, seq) in sequences.iter().enumerate() {
        let revisits = revisits(positions, seconds, seq, threshold_m, exclude_recent_s);
        if revisits.is_empty() {
            continue;
        }
        let admit = |q: usize, d: usize| seconds[d] <= seconds[q] - exclude_recent_s;
        let top = matcher.top_n(seq, &revisits, 1, &admit);
        let correct = revisits
            .iter()
            .zip(&top)
            .filter(|(&q, t)| {
                t.first()
                    .is_some_and(|&d| distance(positions[q], positions[d]) <= threshold_m)
            })
            .count();
        all_revisits += revisits.len();
        per_seq.push((
            s,
            100.0 * correct as f64 / revisits.len() as f64,
            revisits.len(),
        ));
    }
    let recall_at_1 = if per_seq.is_empty() {
        0.0
    } else {
        per_seq.iter().map(|p| p.1).sum::<f64>() / per_seq.len() as f64
    };
    SingleSessionRecall {
        recall_at_1,
        revisits: all_revisits,
        sequences: per_seq,
    }
}

/// Recall per environment, and the descriptors that produced it (one matrix per environment).
pub struct Evaluation {
    pub recalls: Vec<EnvironmentRecall>,
    pub descriptors: Vec<Descriptors>,
}

/// The recall figures of one environment.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EnvironmentRecall {
    pub name: String,
    pub protocol: &'static str,
    pub threshold_m: f64,
    pub recall_at_1: f64,
    pub recall_at_1_percent: Option<f64>,
}

/// Scores an environment's test set under its protocol.
pub fn evaluate(
    name: &str,
    matcher: &dyn Matcher,
    positions: &[[f64; 2]],
    seconds: &[f64],
    protocol: &EvalProtocol,
) -> EnvironmentRecall {
    match protocol {
        EvalProtocol::MultiSession {
            threshold_m,
            sessions,
        } => {
            let r = multi_session(matcher, positions, sessions, *threshold_m);
            EnvironmentRecall {
                name: name.to_string(),
                protocol: protocol.name(),
                threshold_m: *threshold_m,
                recall_at_1: r.recall_at_1,
                recall_at_1_percent: Some(r.recall_at_1_percent),
            }
        }
        EvalProtocol::SingleSession {
            threshold_m,
            exclude_recent_s,
            sequences,
        } => {
            let r = single_session(
                matcher,
                positions,
                seconds,
                sequences,
                *threshold_m,
                *exclude_recent_s,
            );
            EnvironmentRecall {
                name: name.to_string(),
                protocol: protocol.name(),
                threshold_m: *threshold_m,
                recall_at_1: r.recall_at_1,
                recall_at_1_percent: None,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::round_half_even;

    #[test]
    fn rounding_is_pythons() {
        assert_eq!(round_half_even(2.5), 2.0);
        assert_eq!(round_half_even(3.5), 4.0);
        assert_eq!(round_half_even(1.8), 2.0);
        assert_eq!(round_half_even(0.4), 0.0);
    }
}
