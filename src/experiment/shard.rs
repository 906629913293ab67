//! `--shard K/N`: the K-th of N disjoint parts of an experiment's cells, so that an array job
//! of a cluster scheduler trains a whole grid on many machines into one shared folder. A
//! cell's part follows from a hash of its name alone, so every shard, and every rerun, agrees
//! on it without any of them talking to the others.

use crate::rng::{label, mix};
use std::str::FromStr;

/// The part `index` (1-based) of `count`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: u64,
    pub count: u64,
}

impl Shard {
    /// Whether the cell named `cell` (its folder name under `cells/`) belongs to this part.
    pub fn holds(&self, cell: &str) -> bool {
        mix(label(cell)) % self.count == self.index - 1
    }
}

impl FromStr for Shard {
    type Err = String;

    fn from_str(s: &str) -> Result<Shard, String> {
        let bad = || format!("`{s}` is not K/N with 1 ≤ K ≤ N (e.g. 2/8)");
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            k.trim().parse::<u64>().map_err(|_| bad())?,
            n.trim().parse::<u64>().map_err(|_| bad())?,
        );
        if index == 0 || index > count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_cell_falls_in_exactly_one_part() {
        let names: Vec<String> = (0..200).map(|i| format!("v{i}__b__s{}", i % 3)).collect();
        for n in 1..=5u64 {
            let parts: Vec<Shard> = (1..=n).map(|k| Shard { index: k, count: n }).collect();
            for name in &names {
                assert_eq!(parts.iter().filter(|p| p.holds(name)).count(), 1, "{name}");
            }
            // No part is empty or holds nearly everything with this many cells.
            for p in &parts {
                let held = names.iter().filter(|c| p.holds(c)).count();
                assert!(held * 2 * n as usize > names.len(), "{p}: {held}");
            }
        }
    }

    #[test]
    fn parses_k_of_n_and_refuses_the_rest() {
        assert_eq!("2/8".parse::<Shard>(), Ok(Shard { index: 2, count: 8 }));
        for bad in ["0/4", "5/4", "4", "a/b", "1/0", ""] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }
}
