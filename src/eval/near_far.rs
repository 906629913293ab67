//! Recall split by how far each query lies from its nearest true match. Below the split a
//! place is seen again almost where it was seen before; above it, the two scans were cut at
//! places metres apart along the route (PNV-layout submaps start wherever a run starts) and
//! share only part of their scene. Which of the two a network fails on says whether what it
//! lacks is the environment's look or tolerance to a shifted cut.

use super::knn::Matcher;
use crate::data::environment::{EvalProtocol, ScanSet};
use crate::data::matches::{pair_offsets, revisit_offsets};
use crate::data::spatial::distance;
use serde::{Deserialize, Serialize};

/// Where the calibration splits: the queries within 5 m of their match, and the rest.
pub const SPLIT_M: f64 = 5.0;

/// R@1 of the queries on each side of the split, pooled over the environment's session
/// pairs or sequences (so their mean need not equal the environment's R@1, a mean of means).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct NearFar {
    pub near_queries: usize,
    pub near_correct: usize,
    pub far_queries: usize,
    pub far_correct: usize,
}

impl NearFar {
    /// R@1 of the near queries, in %, if there are any.
    pub fn near(&self) -> Option<f64> {
        percent(self.near_correct, self.near_queries)
    }

    /// R@1 of the far queries, in %, if there are any.
    pub fn far(&self) -> Option<f64> {
        percent(self.far_correct, self.far_queries)
    }

    fn count(&mut self, offset_m: f64, split_m: f64, correct: bool) {
        if offset_m < split_m {
            self.near_queries += 1;
            self.near_correct += usize::from(correct);
        } else {
            self.far_queries += 1;
            self.far_correct += usize::from(correct);
        }
    }
}

fn percent(correct: usize, queries: usize) -> Option<f64> {
    (queries > 0).then(|| 100.0 * correct as f64 / queries as f64)
}

/// Scores every query of `set` under `eval` as the recall protocols do (top-1 within the
/// threshold), counting it on the near or the far side of `split_m` by its offset.
pub fn near_far(
    matcher: &dyn Matcher,
    set: &ScanSet,
    eval: &EvalProtocol,
    split_m: f64,
) -> NearFar {
    let positions = set.positions();
    let threshold = eval.threshold_m();
    let hit = |q: usize, top: &[usize]| {
        top.first()
            .is_some_and(|&d| distance(positions[q], positions[d]) <= threshold)
    };
    let mut out = NearFar::default();
    match eval {
        EvalProtocol::MultiSession { sessions, .. } => {
            for (i, _, queries) in pair_offsets(&positions, sessions, threshold) {
                let rows: Vec<usize> = queries.iter().map(|&(q, _)| q).collect();
                let top = matcher.top_n(&sessions[i].database, &rows, 1, &|_, _| true);
                for (&(q, offset), t) in queries.iter().zip(&top) {
                    out.count(offset, split_m, hit(q, t));
                }
            }
        }
        EvalProtocol::SingleSession {
            exclude_recent_s,
            sequences,
            ..
        } => {
            let seconds: Vec<f64> = set.scans.iter().map(|s| s.seconds).collect();
            let admit = |q: usize, d: usize| seconds[d] <= seconds[q] - exclude_recent_s;
            for seq in sequences {
                let queries =
                    revisit_offsets(&positions, &seconds, seq, threshold, *exclude_recent_s);
                let rows: Vec<usize> = queries.iter().map(|&(q, _)| q).collect();
                let top = matcher.top_n(seq, &rows, 1, &admit);
                for (&(q, offset), t) in queries.iter().zip(&top) {
                    out.count(offset, split_m, hit(q, t));
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::environment::{ScanRecord, Session};
    use crate::eval::knn::{Descriptors, Euclidean};

    /// Scans at `(position along x, seconds, run)`, each described by one value.
    fn scans(points: &[(f64, f64, usize)]) -> ScanSet {
        ScanSet {
            runs: vec!["a".into(), "b".into()],
            scans: points
                .iter()
                .map(|&(x, seconds, run)| ScanRecord {
                    run,
                    timestamp: (seconds * 1e6) as i64,
                    seconds,
                    position: [x, 0.0],
                })
                .collect(),
            clouds: vec![vec![]; points.len()],
        }
    }

    #[test]
    fn multi_session_queries_split_by_their_offset_to_the_other_run() {
        // Run a at 0, 100, 200 m; run b cut 2, 7 and 7 m further along. The near pair's
        // descriptors agree; each far query looks most like the wrong place.
        let set = scans(&[
            (0.0, 0.0, 0),
            (100.0, 1.0, 0),
            (200.0, 2.0, 0),
            (2.0, 0.0, 1),
            (107.0, 1.0, 1),
            (207.0, 2.0, 1),
        ]);
        let d = Descriptors::new(1, vec![0.0, 10.0, 20.0, 0.1, 20.2, 10.3]);
        let session = |run, rows: Vec<usize>| Session {
            run,
            group: String::new(),
            queries: rows.clone(),
            database: rows,
        };
        let eval = EvalProtocol::MultiSession {
            threshold_m: 25.0,
            sessions: vec![session(0, vec![0, 1, 2]), session(1, vec![3, 4, 5])],
        };
        let split = near_far(&Euclidean(&d), &set, &eval, SPLIT_M);
        assert_eq!(
            split,
            NearFar {
                near_queries: 2,
                near_correct: 2,
                far_queries: 4,
                far_correct: 0
            }
        );
        assert_eq!((split.near(), split.far()), (Some(100.0), Some(0.0)));
        // With the split at 8 m every query is near.
        let all = near_far(&Euclidean(&d), &set, &eval, 8.0);
        assert_eq!((all.near_queries, all.far_queries), (6, 0));
        assert_eq!(all.far(), None);
    }

    #[test]
    fn single_session_queries_split_by_their_offset_to_an_older_scan() {
        // Revisits at 3 m (2 m from the scan at 1 m) and at 57 m (7 m from the one at 50 m);
        // the second looks most like the first revisit, 54 m away.
        let set = scans(&[
            (0.0, 0.0, 0),
            (1.0, 10.0, 0),
            (3.0, 200.0, 0),
            (50.0, 5.0, 0),
            (57.0, 300.0, 0),
        ]);
        let d = Descriptors::new(1, vec![0.0, 5.0, 0.1, 9.0, 0.2]);
        let eval = EvalProtocol::SingleSession {
            threshold_m: 10.0,
            exclude_recent_s: 90.0,
            sequences: vec![vec![0, 1, 2, 3, 4]],
        };
        let split = near_far(&Euclidean(&d), &set, &eval, SPLIT_M);
        assert_eq!((split.near(), split.far()), (Some(100.0), Some(0.0)));
        assert_eq!((split.near_queries, split.far_queries), (1, 1));
    }
}
