//! Which held-out scans can be scored, and how far each lies from its nearest true match: the
//! revisits of a single-session sequence and the queries of multi-session run pairs. The
//! loaders and the generator check with them that a held-out set has something to score; the
//! recall protocols and the calibration's near / far split score what they find.

use super::spatial::{distance, GridIndex};

/// One run of a multi-session test set.
#[derive(Clone, Debug, PartialEq)]
pub struct Session {
    pub run: usize,
    /// Runs are only paired with runs of the same group (in-house districts).
    pub group: String,
    pub database: Vec<usize>,
    pub queries: Vec<usize>,
}

/// The scans of sequence `seq` that are revisits: some scan of the sequence at least
/// `exclude_recent_s` older lies within `threshold_m`.
pub fn revisits(
    positions: &[[f64; 2]],
    seconds: &[f64],
    seq: &[usize],
    threshold_m: f64,
    exclude_recent_s: f64,
) -> Vec<usize> {
    revisit_offsets(positions, seconds, seq, threshold_m, exclude_recent_s)
        .into_iter()
        .map(|(q, _)| q)
        .collect()
}

/// Each revisit of sequence `seq` (see `revisits`) with its distance to the nearest scan at
/// least `exclude_recent_s` older.
pub fn revisit_offsets(
    positions: &[[f64; 2]],
    seconds: &[f64],
    seq: &[usize],
    threshold_m: f64,
    exclude_recent_s: f64,
) -> Vec<(usize, f64)> {
    let seq_pos: Vec<[f64; 2]> = seq.iter().map(|&r| positions[r]).collect();
    let index = GridIndex::new(&seq_pos, threshold_m);
    seq.iter()
        .filter_map(|&q| {
            let older = index
                .within(positions[q], threshold_m)
                .into_iter()
                .filter(|&c| seconds[seq[c as usize]] <= seconds[q] - exclude_recent_s)
                .map(|c| seq_pos[c as usize]);
            nearest(positions[q], older).map(|d| (q, d))
        })
        .collect()
}

/// The distance from `p` to the nearest of `candidates`, if there is one.
fn nearest(p: [f64; 2], candidates: impl Iterator<Item = [f64; 2]>) -> Option<f64> {
    candidates.map(|c| distance(p, c)).min_by(f64::total_cmp)
}

/// For every ordered pair of sessions of one group (database i, queries j), i ≠ j: how many of
/// j's queries have a true neighbour in i's database within `threshold_m`.
pub fn scorable_pairs(
    positions: &[[f64; 2]],
    sessions: &[Session],
    threshold_m: f64,
) -> Vec<(usize, usize, usize)> {
    pair_offsets(positions, sessions, threshold_m)
        .into_iter()
        .map(|(i, j, offsets)| (i, j, offsets.len()))
        .collect()
}

/// A query's row and the distance to its nearest true match, in metres.
pub type QueryOffset = (usize, f64);

/// For every ordered pair of sessions of one group (database i, queries j), i ≠ j: each of
/// j's queries with a true neighbour in i's database, with the distance to its nearest
/// database scan.
pub fn pair_offsets(
    positions: &[[f64; 2]],
    sessions: &[Session],
    threshold_m: f64,
) -> Vec<(usize, usize, Vec<QueryOffset>)> {
    let mut out = vec![];
    for (i, db) in sessions.iter().enumerate() {
        let db_pos: Vec<[f64; 2]> = db.database.iter().map(|&d| positions[d]).collect();
        let index = GridIndex::new(&db_pos, threshold_m);
        for (j, q) in sessions.iter().enumerate() {
            if i == j || q.group != db.group {
                continue;
            }
            let offsets = q
                .queries
                .iter()
                .filter_map(|&r| {
                    let near = index.within(positions[r], threshold_m);
                    nearest(positions[r], near.into_iter().map(|c| db_pos[c as usize]))
                        .map(|d| (r, d))
                })
                .collect();
            out.push((i, j, offsets));
        }
    }
    out
}
