//! The transfer matrix of a `transfer = true` experiment: Recall@1 on every environment of a
//! model trained on one environment alone, for each environment in turn, and of an untrained
//! model; and the figures that say how large the domain gaps are.

use super::cell::{CellResult, UNTRAINED};
use crate::stats::{mean_std, median, seeds};
use std::fmt::Write as _;

/// Mean and spread over seeds of R@1(trained on row, tested on column).
#[derive(Clone, Debug, PartialEq)]
pub struct TransferMatrix {
    /// Training environments (the protocol's order), then `UNTRAINED` if present.
    pub rows: Vec<String>,
    pub columns: Vec<String>,
    pub mean: Vec<Vec<f64>>,
    pub std: Vec<Vec<f64>>,
    pub seeds: usize,
}

impl TransferMatrix {
    /// The matrix of one (variant, backbone) from its cells, if it has any.
    pub fn of(cells: &[CellResult], variant: &str, backbone: &str) -> Option<TransferMatrix> {
        let group: Vec<&CellResult> = cells
            .iter()
            .filter(|c| c.variant == variant && c.backbone == backbone && c.trained_on.is_some())
            .collect();
        let columns = group.first()?.environments.clone();
        let mut rows: Vec<String> = columns
            .iter()
            .filter(|e| group.iter().any(|c| c.trained_on.as_ref() == Some(e)))
            .cloned()
            .collect();
        if group
            .iter()
            .any(|c| c.trained_on.as_deref() == Some(UNTRAINED))
        {
            rows.push(UNTRAINED.into());
        }
        let mut mean = vec![];
        let mut std = vec![];
        let mut seeds = usize::MAX;
        for r in &rows {
            let row: Vec<&CellResult> = group
                .iter()
                .filter(|c| c.trained_on.as_ref() == Some(r))
                .copied()
                .collect();
            seeds = seeds.min(row.len());
            let (m, s): (Vec<f64>, Vec<f64>) = (0..columns.len())
                .map(|j| {
                    mean_std(
                        &row.iter()
                            .map(|c| c.recall_matrix[0][j])
                            .collect::<Vec<_>>(),
                    )
                })
                .unzip();
            mean.push(m);
            std.push(s);
        }
        Some(TransferMatrix {
            rows,
            columns,
            mean,
            std,
            seeds,
        })
    }

    fn row(&self, name: &str) -> Option<&Vec<f64>> {
        self.rows
            .iter()
            .position(|r| r == name)
            .map(|i| &self.mean[i])
    }

    /// R@1 on each environment of the model trained on it.
    pub fn in_domain(&self) -> Vec<Option<f64>> {
        self.columns
            .iter()
            .enumerate()
            .map(|(j, e)| self.row(e).map(|r| r[j]))
            .collect()
    }

    /// R@1(trained on i, tested on j) / R@1(trained on j, tested on j) for every off-diagonal
    /// pair of trained rows: how much of its in-domain recall a model keeps elsewhere.
    pub fn ratios(&self) -> Vec<(String, String, f64)> {
        let diag = self.in_domain();
        let mut out = vec![];
        for (i, r) in self.rows.iter().enumerate() {
            if r == UNTRAINED {
                continue;
            }
            for (j, c) in self.columns.iter().enumerate() {
                if r == c {
                    continue;
                }
                if let Some(d) = diag[j].filter(|d| *d > 0.0) {
                    out.push((r.clone(), c.clone(), self.mean[i][j] / d));
                }
            }
        }
        out
    }

    /// The median of [`TransferMatrix::ratios`].
    pub fn median_ratio(&self) -> Option<f64> {
        let r: Vec<f64> = self.ratios().into_iter().map(|r| r.2).collect();
        median(&r)
    }

    /// The untrained model's R@1 over the in-domain R@1, per environment.
    pub fn untrained_share(&self) -> Vec<Option<f64>> {
        let Some(none) = self.row(UNTRAINED) else {
            return vec![None; self.columns.len()];
        };
        self.in_domain()
            .iter()
            .enumerate()
            .map(|(j, d)| d.filter(|d| *d > 0.0).map(|d| none[j] / d))
            .collect()
    }

    /// The matrix and its summary as Markdown.
    pub fn markdown(&self, title: &str) -> String {
        let mut s = format!(
            "### {title}: Recall@1 (%), row trained on, column tested on (mean ± std over {})\n\n| trained on \\ tested on | {} |\n|---|{}\n",
            seeds(self.seeds),
            self.columns.join(" | "),
            "---|".repeat(self.columns.len())
        );
        for (i, r) in self.rows.iter().enumerate() {
            let cells: Vec<String> = (0..self.columns.len())
                .map(|j| {
                    let v = format!("{:.1} ± {:.1}", self.mean[i][j], self.std[i][j]);
                    if *r == self.columns[j] {
                        format!("**{v}**")
                    } else {
                        v
                    }
                })
                .collect();
            let label = if r == UNTRAINED { "untrained" } else { r };
            let _ = writeln!(s, "| {label} | {} |", cells.join(" | "));
        }
        let ratios = self.ratios();
        if let Some(m) = self.median_ratio() {
            let low = ratios.iter().filter(|r| r.2 <= 0.6).count();
            let _ = writeln!(
                s,
                "\nOff-diagonal R@1 over the tested environment's in-domain R@1: median {m:.2} over {} cells, {low} at or below 0.60.",
                ratios.len()
            );
        }
        let share = self.untrained_share();
        if share.iter().any(Option::is_some) {
            let parts: Vec<String> = self
                .columns
                .iter()
                .zip(&share)
                .filter_map(|(c, s)| s.map(|s| format!("{c} {s:.2}")))
                .collect();
            let _ = writeln!(s, "Untrained over in-domain R@1: {}.", parts.join(", "));
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cell(on: &str, seed: u64, row: Vec<f64>) -> CellResult {
        CellResult {
            variant: "v".into(),
            backbone: "b".into(),
            seed,
            trained_on: Some(on.into()),
            environments: vec!["a".into(), "b".into()],
            steps: vec![on.into()],
            recall_matrix: vec![row],
            recall_at_1_percent: vec![vec![None, None]],
            mean_recall_at_1: 0.0,
            mir_at_1: 0.0,
            forgetting: 0.0,
            forgetting_tracker: 0.0,
            memory: vec![vec![]],
            train_seconds: 0.0,
            calibration: vec![],
        }
    }

    #[test]
    fn ratios_median_and_untrained_share() {
        let cells = vec![
            cell("a", 1, vec![80.0, 30.0]),
            cell("a", 2, vec![80.0, 50.0]),
            cell("b", 1, vec![20.0, 60.0]),
            cell("b", 2, vec![20.0, 60.0]),
            cell(UNTRAINED, 1, vec![10.0, 15.0]),
            cell(UNTRAINED, 2, vec![10.0, 15.0]),
        ];
        let m = TransferMatrix::of(&cells, "v", "b").unwrap();
        assert_eq!(m.rows, ["a", "b", UNTRAINED]);
        assert_eq!(m.seeds, 2);
        assert_eq!(m.mean[0], [80.0, 40.0]);
        let r = m.ratios();
        assert_eq!(r.len(), 2);
        assert!((r[0].2 - 40.0 / 60.0).abs() < 1e-12);
        assert!((r[1].2 - 0.25).abs() < 1e-12);
        assert!((m.median_ratio().unwrap() - (40.0 / 60.0 + 0.25) / 2.0).abs() < 1e-12);
        assert_eq!(m.untrained_share(), [Some(0.125), Some(0.25)]);
        let md = m.markdown("t");
        assert!(
            md.contains("| untrained | 10.0 ± 0.0 | 15.0 ± 0.0 |"),
            "{md}"
        );
        assert!(md.contains("1 at or below 0.60"), "{md}");
    }
}
