//! How far a query lies from the nearest scan it could be matched with: for every query the
//! protocol scores (one with a true neighbour), the distance to the nearest database scan.
//!
//! A multi-session benchmark cuts each run's submaps from wherever the run starts, so two runs'
//! submaps lie a fixed distance apart along the route (up to half the submap spacing), and a
//! point-based descriptor loses most of its recall on the run pairs whose submaps are far
//! apart. With few runs, a handful of random starts sets how hard an environment is; this
//! statistic makes that visible before anything is trained.

use crate::data::environment::{EvalProtocol, ScanSet};
use crate::data::matches::{pair_offsets, revisit_offsets};

/// The offset of every scored query, in metres: per ordered pair of sessions of one group
/// (multi-session), or per revisit against the scans at least `exclude_recent_s` older
/// (single-session).
pub fn query_offsets(set: &ScanSet, eval: &EvalProtocol) -> Vec<f64> {
    let positions = set.positions();
    let threshold = eval.threshold_m();
    match eval {
        EvalProtocol::MultiSession { sessions, .. } => {
            pair_offsets(&positions, sessions, threshold)
                .into_iter()
                .flat_map(|(_, _, offsets)| offsets.into_iter().map(|(_, d)| d))
                .collect()
        }
        EvalProtocol::SingleSession {
            exclude_recent_s,
            sequences,
            ..
        } => {
            let seconds: Vec<f64> = set.scans.iter().map(|s| s.seconds).collect();
            sequences
                .iter()
                .flat_map(|seq| {
                    revisit_offsets(&positions, &seconds, seq, threshold, *exclude_recent_s)
                })
                .map(|(_, d)| d)
                .collect()
        }
    }
}

/// The `q`-quantile (0 … 1, nearest rank) of `values`; 0 when there are none.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::environment::{ScanRecord, Session};

    fn scans(points: &[([f64; 2], f64, usize)]) -> ScanSet {
        ScanSet {
            runs: vec!["a".into(), "b".into()],
            scans: points
                .iter()
                .map(|&(position, seconds, run)| ScanRecord {
                    run,
                    timestamp: (seconds * 1e6) as i64,
                    seconds,
                    position,
                })
                .collect(),
            clouds: vec![vec![]; points.len()],
        }
    }

    #[test]
    fn multi_session_offsets_are_the_distance_to_the_other_runs_nearest_submap() {
        // Run a at 0, 20, 40 m; run b cut 7 m further along, at 7, 27, 47 m; 100 m away a
        // query of b with no true neighbour in a.
        let set = scans(&[
            ([0.0, 0.0], 0.0, 0),
            ([20.0, 0.0], 1.0, 0),
            ([40.0, 0.0], 2.0, 0),
            ([7.0, 0.0], 0.0, 1),
            ([27.0, 0.0], 1.0, 1),
            ([47.0, 0.0], 2.0, 1),
            ([147.0, 0.0], 3.0, 1),
        ]);
        let session = |run, database: Vec<usize>| Session {
            run,
            group: String::new(),
            queries: database.clone(),
            database,
        };
        let eval = EvalProtocol::MultiSession {
            threshold_m: 25.0,
            sessions: vec![session(0, vec![0, 1, 2]), session(1, vec![3, 4, 5, 6])],
        };
        let mut offsets = query_offsets(&set, &eval);
        offsets.sort_by(f64::total_cmp);
        // a's queries against b: 7, 7, 7; b's against a: 7, 7, 7 (147 m has no neighbour).
        assert_eq!(offsets, vec![7.0; 6]);
        assert_eq!(quantile(&offsets, 0.5), 7.0);
    }

    #[test]
    fn single_session_offsets_count_only_scans_older_than_the_exclusion_window() {
        // A drive passes 0 m at t = 0, 1 m at t = 10 s and 3 m at t = 200 s.
        let set = scans(&[
            ([0.0, 0.0], 0.0, 0),
            ([1.0, 0.0], 10.0, 0),
            ([3.0, 0.0], 200.0, 0),
        ]);
        let eval = EvalProtocol::SingleSession {
            threshold_m: 10.0,
            exclude_recent_s: 90.0,
            sequences: vec![vec![0, 1, 2]],
        };
        // Only the last scan is a revisit; its nearest older scan is the one at 1 m.
        assert_eq!(query_offsets(&set, &eval), vec![2.0]);
    }

    #[test]
    fn quantiles_of_nothing_are_zero() {
        assert_eq!(quantile(&[], 0.5), 0.0);
        assert_eq!(quantile(&[4.0, 1.0, 9.0], 1.0), 9.0);
        assert_eq!(quantile(&[4.0, 1.0, 9.0], 0.0), 1.0);
    }
}
