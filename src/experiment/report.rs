//! What an experiment writes: `results.json`, `table.md` (mR@1 and F per variant and backbone,
//! mean ± std over seeds) and a recall-matrix CSV per cell. Every file is written atomically
//! after each finished cell, so a killed run never leaves a half table.

use super::config::Experiment;
use crate::error::Result;
use crate::fsutil::write_atomic;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Version of `results.json`; `ccl report` refuses other versions.
pub const RESULTS_FORMAT: u64 = 1;

/// One (variant, backbone, seed) run through the protocol.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CellResult {
    pub variant: String,
    pub backbone: String,
    pub seed: u64,
    pub environments: Vec<String>,
    /// What each training step learnt: an environment, or "joint" for joint training.
    pub steps: Vec<String>,
    /// R[i][j]: Recall@1 (%) on test set j after training step i.
    pub recall_matrix: Vec<Vec<f64>>,
    pub recall_at_1_percent: Vec<Vec<Option<f64>>>,
    pub mean_recall_at_1: f64,
    pub forgetting: f64,
    /// Memory pairs per environment after each step (empty rows without memory).
    pub memory: Vec<Vec<usize>>,
    pub train_seconds: f64,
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
    s += "| variant | backbone | mR@1 | F | seeds |\n|---|---|---|---|---|\n";
    for v in &exp.variants {
        for b in &exp.backbones {
            let group: Vec<&CellResult> = cells
                .iter()
                .filter(|c| c.variant == v.name && &c.backbone == b)
                .collect();
            if group.is_empty() {
                continue;
            }
            let (m, ms) = mean_std(&group.iter().map(|c| c.mean_recall_at_1).collect::<Vec<_>>());
            let (f, fs) = mean_std(&group.iter().map(|c| c.forgetting).collect::<Vec<_>>());
            // One training step (joint training) forgets nothing by construction.
            let f = if group[0].steps.len() < 2 {
                "—".to_string()
            } else {
                format!("{f:.1} ± {fs:.1}")
            };
            s += &format!(
                "| {} | {} | {m:.1} ± {ms:.1} | {f} | {} |\n",
                v.name,
                b,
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
            "\nmR@1 {:.1}, F {:.1}, training {:.0} s\n",
            c.mean_recall_at_1, c.forgetting, c.train_seconds
        );
    }
    s
}

pub fn write_reports(out: &Path, exp: &Experiment, cells: &[CellResult]) -> Result<()> {
    for c in cells {
        let dir = out
            .join("cells")
            .join(format!("{}__{}__s{}", c.variant, c.backbone, c.seed));
        write_atomic(&dir.join("recall_matrix.csv"), matrix_csv(c).as_bytes())?;
    }
    let json =
        serde_json::json!({ "format": RESULTS_FORMAT, "experiment": exp.name, "cells": cells });
    write_atomic(
        &out.join("results.json"),
        (serde_json::to_string_pretty(&json).unwrap() + "\n").as_bytes(),
    )?;
    write_atomic(&out.join("table.md"), table(exp, cells).as_bytes())
}
