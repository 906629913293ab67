//! A kernel map's pairs grouped by the part of the destination rows they write.
//!
//! Within one offset no destination row repeats, but two offsets share rows, so run offset by
//! offset a 3³ convolution would be 26 parallel loops, each ending in a wait for its slowest
//! block. Here the destination rows are cut into parts and each offset's pairs grouped by
//! part, so that one parallel loop over the parts runs every offset for its own rows: parts
//! write disjoint rows, each row still takes its offsets' products in offset order (the same
//! sums as offset by offset), and a part's rows stay in cache from one offset to the next.

use rayon::prelude::*;

/// Pairs a part should hold per offset, on average: fewer make products too short to
/// amortise packing (the fused convolution's blocks are 128 pairs).
const PAIRS_PER_PART: usize = 128;

/// Parts per thread of rayon's pool at most: enough to balance parts of uneven cost.
const PARTS_PER_THREAD: usize = 4;

/// One offset's pairs (source row, destination row), those of each part together, in their
/// original order within a part.
#[derive(Debug, Default)]
pub struct Grouped {
    from: Vec<i64>,
    to: Vec<i64>,
    /// Where each part's pairs start, one value more than there are parts.
    starts: Vec<usize>,
}

impl Grouped {
    /// Groups `(from, to)` into `parts` parts of the destination rows, `rows_per_part` rows
    /// each, of `rows` rows in all.
    ///
    /// # Panics
    /// When a destination row is not below `rows`.
    fn new(
        from: &[i64],
        to: &[i64],
        rows: usize,
        (parts, rows_per_part): (usize, usize),
    ) -> Grouped {
        let part = |t: i64| t as usize / rows_per_part;
        let mut starts = vec![0; parts + 1];
        for &t in to {
            assert!(
                (t as usize) < rows,
                "a destination row lies outside its rows"
            );
            starts[part(t) + 1] += 1;
        }
        for p in 0..parts {
            starts[p + 1] += starts[p];
        }
        let mut next = starts.clone();
        let (mut sources, mut destinations) = (vec![0; to.len()], vec![0; to.len()]);
        for (&f, &t) in from.iter().zip(to) {
            let at = &mut next[part(t)];
            (sources[*at], destinations[*at]) = (f, t);
            *at += 1;
        }
        Grouped {
            from: sources,
            to: destinations,
            starts,
        }
    }

    /// The (sources, destinations) of part `p`; none for an offset left out.
    pub fn part(&self, p: usize) -> (&[i64], &[i64]) {
        match self.starts.get(p..p + 2) {
            Some(&[start, end]) => (&self.from[start..end], &self.to[start..end]),
            _ => (&[], &[]),
        }
    }
}

/// Every offset's pairs grouped by part of `rows` destination rows.
#[derive(Debug)]
pub struct RowParts {
    /// How many parts the rows are cut into.
    pub parts: usize,
    /// Per offset, in the map's offset order.
    pub offsets: Vec<Grouped>,
}

impl RowParts {
    /// Groups each offset's `(from, to)` pairs, but for the offsets `skip` says to leave out
    /// (which then have no pairs in any part).
    ///
    /// # Panics
    /// When a destination row of an offset it groups is not below `rows`.
    pub fn new(
        pairs: &[(&[i64], &[i64])],
        rows: usize,
        skip: impl Fn(usize) -> bool + Sync,
    ) -> RowParts {
        let grouped = (0..pairs.len()).filter(|&k| !skip(k));
        let (count, total) = grouped.fold((0, 0), |(n, sum), k| (n + 1, sum + pairs[k].1.len()));
        let parts = (total / count.max(1) / PAIRS_PER_PART)
            .clamp(1, PARTS_PER_THREAD * rayon::current_num_threads())
            .min(rows.max(1));
        let rows_per_part = rows.div_ceil(parts).max(1);
        let offsets = pairs
            .par_iter()
            .enumerate()
            .map(|(k, (from, to))| match skip(k) {
                true => Grouped::default(),
                false => Grouped::new(from, to, rows, (parts, rows_per_part)),
            })
            .collect();
        RowParts { parts, offsets }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[should_panic(expected = "a destination row lies outside its rows")]
    fn a_destination_row_outside_the_rows_is_refused() {
        // Row 10 of 10 rows: refused with the reason, before it is counted into a part.
        let (from, to) = (vec![0, 1], vec![2, 10]);
        RowParts::new(&[(&from, &to)], 10, |_| false);
    }

    #[test]
    fn each_part_holds_the_pairs_of_its_rows_in_their_order_and_nothing_is_lost() {
        let rows = 3000;
        let to: Vec<i64> = (0..rows as i64).rev().filter(|r| r % 3 != 0).collect();
        let from: Vec<i64> = (0..to.len() as i64).collect();
        let skipped = (vec![1, 2], vec![3, 4]);
        let parts = RowParts::new(&[(&from, &to), (&skipped.0, &skipped.1)], rows, |k| k == 1);
        assert!(parts.parts > 1);
        let rows_per_part = rows.div_ceil(parts.parts);
        let mut seen = vec![];
        for p in 0..parts.parts {
            let (f, t) = parts.offsets[0].part(p);
            assert!(t.iter().all(|&r| r as usize / rows_per_part == p));
            // Within a part, the pairs keep their original order (sources ascend here).
            assert!(f.windows(2).all(|w| w[0] < w[1]));
            seen.extend(f.iter().zip(t).map(|(&f, &t)| (f, t)));
            assert_eq!(parts.offsets[1].part(p), (&[][..], &[][..]));
        }
        seen.sort();
        let mut all: Vec<(i64, i64)> = from.into_iter().zip(to).collect();
        all.sort();
        assert_eq!(seen, all);
    }
}
