//! What an experiment writes: `results.json`, `table.md` (mR@1 and F per variant and backbone,
//! mean ± std over seeds) and a recall-matrix CSV per cell. Every file is written atomically
//! after each finished cell, so a killed run never leaves a half table.

use super::config::{recipe_label, Experiment, Recipe};
use crate::error::Result;
use crate::eval::metrics::{Scores, JOINT};
use crate::fsutil::write_atomic;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Version of `results.json`; `ccl report` refuses other versions.
pub const RESULTS_FORMAT: u64 = 2;

/// One (variant, backbone, seed) run through the protocol.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CellResult {
    pub variant: String,
    pub backbone: String,
    pub seed: u64,
    /// In a transfer matrix: the one environment the cell trained on ("none": untrained).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trained_on: Option<String>,
    pub environments: Vec<String>,
    /// What each training step learnt: an environment, or "joint" for joint training.
    pub steps: Vec<String>,
    /// R[i][j]: Recall@1 (%) on test set j after training step i.
    pub recall_matrix: Vec<Vec<f64>>,
    pub recall_at_1_percent: Vec<Vec<Option<f64>>>,
    pub mean_recall_at_1: f64,
    /// mIR@1: the mean over the steps of the recall on the environments learnt so far.
    #[serde(default)]
    pub mir_at_1: f64,
    /// Textbook forgetting (Chaudhry et al.).
    pub forgetting: f64,
    /// Forgetting as the published tables compute it (InCloud's tracker).
    #[serde(default)]
    pub forgetting_tracker: f64,
    /// Memory pairs per environment after each step (empty rows without memory).
    pub memory: Vec<Vec<usize>>,
    pub train_seconds: f64,
    /// A calibration experiment's rows, one per environment ([`super::calibration`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub calibration: Vec<super::calibration::CalibrationRow>,
}

/// Mean and sample standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n.max(1.0);
    let var = if v.len() > 1 {
        v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (mean, var.sqrt())
}

/// The median: the middle value, or the mean of the middle two for an even count; `None`
/// for no values.
pub fn median(values: &[f64]) -> Option<f64> {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(sorted[n / 2]),
        _ => Some((sorted[n / 2 - 1] + sorted[n / 2]) / 2.0),
    }
}

/// "mean ± std" over seeds, or the one value where there is one seed (no spread to show).
pub fn mean_pm(v: &[f64]) -> String {
    let (m, sd) = mean_std(v);
    if v.len() > 1 {
        format!("{m:.1} ± {sd:.1}")
    } else {
        format!("{m:.1}")
    }
}

fn matrix_csv(c: &CellResult) -> String {
    let mut s = format!("after_step,{}\n", c.environments.join(","));
    for (i, row) in c.recall_matrix.iter().enumerate() {
        s += &format!(
            "{},{}\n",
            c.steps[i],
            row.iter()
                .map(|v| format!("{v:.2}"))
                .collect::<Vec<_>>()
                .join(",")
        );
    }
    s
}

/// The paper-style table of an experiment.
pub fn table(exp: &Experiment, cells: &[CellResult]) -> String {
    let mut s = format!("# {}\n\n{}\n\n", exp.name, exp.description.trim());
    if exp.transfer {
        for v in &exp.cell_variants() {
            for b in &exp.all_backbones() {
                if let Some(m) = super::transfer::TransferMatrix::of(cells, &v.name, b) {
                    s += &m.markdown(&format!("{} / {b}", v.name));
                    s += "\n";
                }
            }
        }
        return s;
    }
    if exp.sweep.is_some() {
        s += &sweep_table(exp, cells);
    }
    if exp.calibration {
        for v in &exp.variants {
            for b in &exp.all_backbones() {
                if let Some(t) = super::calibration::table(cells, &v.name, b) {
                    s += &t;
                    s += "\n";
                }
            }
        }
    }
    s += "| variant | backbone | mR@1 | mIR@1 | F | F (tracker) | seeds |\n|---|---|---|---|---|---|---|\n";
    for v in &exp.cell_variants() {
        for b in &exp.all_backbones() {
            let group: Vec<&CellResult> = cells
                .iter()
                .filter(|c| c.variant == v.name && &c.backbone == b)
                .collect();
            if group.is_empty() {
                continue;
            }
            let stat = |metric: fn(&CellResult) -> f64| {
                mean_pm(&group.iter().map(|c| metric(c)).collect::<Vec<_>>())
            };
            // One training step (joint training) forgets nothing by construction.
            let forgot = |metric: fn(&CellResult) -> f64| {
                if group[0].steps.len() < 2 {
                    "—".to_string()
                } else {
                    stat(metric)
                }
            };
            s += &format!(
                "| {} | {} | {} | {} | {} | {} | {} |\n",
                v.name,
                b,
                stat(|c| c.mean_recall_at_1),
                stat(|c| c.mir_at_1),
                forgot(|c| c.forgetting),
                forgot(|c| c.forgetting_tracker),
                group.len()
            );
        }
    }
    for c in cells {
        s += &format!(
            "\n## {} / {} / seed {}: Recall@1 (row: after training on, column: tested on)\n\n| after \\ on | {} |\n|---|{}\n",
            c.variant,
            c.backbone,
            c.seed,
            c.environments.join(" | "),
            "---|".repeat(c.environments.len())
        );
        for (i, row) in c.recall_matrix.iter().enumerate() {
            s += &format!(
                "| {} | {} |\n",
                c.steps[i],
                row.iter()
                    .map(|v| format!("{v:.1}"))
                    .collect::<Vec<_>>()
                    .join(" | ")
            );
        }
        s += &format!(
            "\nmR@1 {:.1}, mIR@1 {:.1}, F {:.1}, tracker F {:.1}, training {:.0} s\n",
            c.mean_recall_at_1, c.mir_at_1, c.forgetting, c.forgetting_tracker, c.train_seconds
        );
    }
    s
}

impl CellResult {
    /// Computes mR@1, mIR@1 and both forgetting figures from the recall matrix, so that
    /// results written before a metric existed gain it without retraining.
    pub fn rescore(&mut self) {
        let joint = self.steps.len() == 1 && self.steps[0] == JOINT;
        let s = Scores::of(&self.recall_matrix, joint);
        self.mean_recall_at_1 = s.mean_recall_at_1;
        self.mir_at_1 = s.mir_at_1;
        self.forgetting = s.forgetting;
        self.forgetting_tracker = s.forgetting_tracker;
    }

    /// The cell's folder under `cells/`.
    pub fn dir_name(&self) -> String {
        super::runner::cell_name(
            &self.variant,
            &self.backbone,
            self.seed,
            self.trained_on.as_deref(),
        )
    }
}

/// One grid point of a sweep: its recipe, each variant's validation mR@1 per seed and the
/// score it is ranked by.
pub struct SweepRow {
    pub recipe: Recipe,
    /// Each variant's validation mR@1, one value per finished seed.
    pub per_variant: Vec<Vec<f64>>,
    pub score: f64,
}

/// A sweep's finished grid points for one backbone, scored by validation mR@1 (the mean over
/// the sweep's variants of their mean over seeds), best first: the first is the choice.
pub fn sweep_choice(exp: &Experiment, cells: &[CellResult], backbone: &str) -> Vec<SweepRow> {
    let Some(sweep) = &exp.sweep else {
        return vec![];
    };
    let mut rows = vec![];
    for r in sweep.grid() {
        let per_variant: Vec<Option<Vec<f64>>> = exp
            .variants
            .iter()
            .map(|v| {
                let name = format!("{} {}", v.name, recipe_label(&r));
                let scores: Vec<f64> = cells
                    .iter()
                    .filter(|c| c.variant == name && c.backbone == backbone)
                    .map(|c| c.mean_recall_at_1)
                    .collect();
                (!scores.is_empty()).then_some(scores)
            })
            .collect();
        // A grid point some variant has not finished is not a candidate yet.
        let Some(per_variant) = per_variant.into_iter().collect::<Option<Vec<_>>>() else {
            continue;
        };
        let score =
            per_variant.iter().map(|v| mean_std(v).0).sum::<f64>() / per_variant.len() as f64;
        rows.push(SweepRow {
            recipe: r,
            per_variant,
            score,
        });
    }
    rows.sort_by(|a, b| b.score.total_cmp(&a.score));
    rows
}

fn sweep_table(exp: &Experiment, cells: &[CellResult]) -> String {
    let mut s = String::from(
        "Every cell is scored on the **validation** split only (no test set is loaded). Score: validation mR@1 after the last step, mean over the variants of their mean over seeds; the best grid point is the backbone's recipe.\n\n",
    );
    for b in exp.all_backbones() {
        let rows = sweep_choice(exp, cells, &b);
        if rows.is_empty() {
            continue;
        }
        let names: Vec<&str> = exp.variants.iter().map(|v| v.name.as_str()).collect();
        s += &format!(
            "## Sweep, {b}\n\n| recipe | {} | score | |\n|---|{}---|---|\n",
            names.join(" | "),
            "---|".repeat(names.len())
        );
        for (i, row) in rows.iter().enumerate() {
            let cols: Vec<String> = row.per_variant.iter().map(|v| mean_pm(v)).collect();
            s += &format!(
                "| {} | {} | {:.1} | {} |\n",
                recipe_label(&row.recipe),
                cols.join(" | "),
                row.score,
                if i == 0 { "chosen" } else { "" }
            );
        }
        s += "\n";
    }
    s
}

pub fn write_reports(
    out: &Path,
    exp: &Experiment,
    benchmark: &str,
    cells: &[CellResult],
) -> Result<()> {
    for c in cells {
        let dir = out.join("cells").join(c.dir_name());
        write_atomic(&dir.join("recall_matrix.csv"), matrix_csv(c).as_bytes())?;
        if c.trained_on.is_some() {
            continue; // one step of a transfer matrix: no continual metrics
        }
        let scores = serde_json::json!({
            "mean_recall_at_1": c.mean_recall_at_1,
            "mir_at_1": c.mir_at_1,
            "forgetting": c.forgetting,
            "forgetting_tracker": c.forgetting_tracker,
        });
        write_atomic(
            &dir.join("metrics.json"),
            (serde_json::to_string_pretty(&scores).unwrap() + "\n").as_bytes(),
        )?;
    }
    let json = serde_json::json!({
        "format": RESULTS_FORMAT,
        "experiment": exp.name,
        "benchmark": benchmark,
        "cells": cells,
    });
    write_atomic(
        &out.join("results.json"),
        (serde_json::to_string_pretty(&json).unwrap() + "\n").as_bytes(),
    )?;
    write_atomic(&out.join("table.md"), table(exp, cells).as_bytes())
}

#[cfg(test)]
mod tests {
    use super::{mean_pm, median};

    #[test]
    fn one_seed_shows_no_spread() {
        assert_eq!(mean_pm(&[50.0]), "50.0");
        assert_eq!(mean_pm(&[1.0, 3.0]), "2.0 ± 1.4");
    }

    #[test]
    fn the_median_is_the_middle_value_or_the_mean_of_the_middle_two() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 30.0, 2.0]), Some(3.0));
        assert_eq!(median(&[0.5]), Some(0.5));
        assert_eq!(median(&[]), None);
    }
}
