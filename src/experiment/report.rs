//! What an experiment writes: `results.json`, `table.md` (mR@1 and F per variant and backbone,
//! mean ± std over seeds) and a recall-matrix CSV per cell. Every file is written atomically
//! after each finished cell, so a killed run never leaves a half table.

use super::calibration::CalibrationRow;
use super::cell::CellResult;
use super::config::{recipe_label, Experiment, Recipe};
use crate::error::Result;
use crate::eval::near_far::SPLIT_M;
use crate::fsutil::write_atomic;
use crate::stats::{mean_pm, mean_std, seeds};
use std::fmt::Write;
use std::path::Path;

/// Version of `results.json`; `ccl report` refuses other versions.
pub const RESULTS_FORMAT: u64 = 2;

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
                if let Some(t) = calibration_table(cells, &v.name, b) {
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

/// The calibration tables of `cells` (those of `backbone` that carry rows), mean ± std over
/// seeds, and what they say against the benchmark's targets.
fn calibration_table(cells: &[CellResult], variant: &str, backbone: &str) -> Option<String> {
    let group: Vec<&CellResult> = cells
        .iter()
        .filter(|c| c.variant == variant && c.backbone == backbone && !c.calibration.is_empty())
        .collect();
    let first = group.first()?;
    let mut s = format!(
        "## Calibration, {variant} / {backbone} ({}, validation split)\n\n\
         | environment | frozen | trained | trained − frozen | near / far (trained) | near / far (frozen) | after the next step | loss | BatchNorm re-estimated | loss from statistics |\n\
         |---|---|---|---|---|---|---|---|---|---|\n",
        seeds(group.len())
    );
    let n = first.calibration.len();
    let of = |k: usize, f: &dyn Fn(&CalibrationRow) -> Option<f64>| -> Vec<f64> {
        group
            .iter()
            .filter_map(|c| c.calibration.get(k).and_then(f))
            .collect()
    };
    let show = |v: Vec<f64>| {
        if v.is_empty() {
            "–".to_string()
        } else {
            mean_pm(&v)
        }
    };
    let split = |v: Vec<f64>, w: Vec<f64>| format!("{} / {}", show(v), show(w));
    let (mut gains, mut trained, mut frozen, mut losses, mut explained) =
        (vec![], vec![], vec![], vec![], vec![]);
    for k in 0..n {
        let name = &first.calibration[k].environment;
        let gain = of(k, &|r| Some(r.trained - r.frozen));
        let loss = of(k, &|r| r.after_next.map(|a| r.trained - a));
        // The share of the loss the re-estimated statistics win back, per seed.
        let share = of(k, &|r| match (r.after_next, r.reestimated) {
            (Some(a), Some(b)) if r.trained - a > 1.0 => Some(100.0 * (b - a) / (r.trained - a)),
            _ => None,
        });
        let _ = writeln!(
            s,
            "| {name} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            show(of(k, &|r| Some(r.frozen))),
            show(of(k, &|r| Some(r.trained))),
            show(gain.clone()),
            split(
                of(k, &|r| r.trained_split.near()),
                of(k, &|r| r.trained_split.far())
            ),
            split(
                of(k, &|r| r.frozen_split.near()),
                of(k, &|r| r.frozen_split.far())
            ),
            show(of(k, &|r| r.after_next)),
            show(loss.clone()),
            show(of(k, &|r| r.reestimated)),
            if share.is_empty() {
                "–".into()
            } else {
                format!("{} %", mean_pm(&share))
            },
        );
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        gains.push(mean(&gain));
        trained.push(mean(&of(k, &|r| Some(r.trained))));
        frozen.push(mean(&of(k, &|r| Some(r.frozen))));
        if !loss.is_empty() {
            losses.push(mean(&loss));
        }
        if !share.is_empty() {
            explained.push(mean(&share));
        }
    }
    let doubled = trained
        .iter()
        .zip(&frozen)
        .filter(|(t, f)| **t >= 2.0 * **f)
        .count();
    let above_60 = trained.iter().filter(|&&t| t >= 60.0).count();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let _ = write!(
        s,
        "\nLearnable: trained ≥ 2 × frozen on {doubled} of {n} environments, {:+.1} R@1 over frozen on average, ≥ 60 on {above_60}. \
         Forgetting: one more step costs {:.1} R@1 on average",
        mean(&gains),
        mean(&losses),
    );
    if !explained.is_empty() {
        let _ = write!(
            s,
            ", of which re-estimating BatchNorm on the old environment wins back {:.0} %",
            mean(&explained)
        );
    }
    let _ = writeln!(
        s,
        ". Near / far: R@1 of the queries under / over {SPLIT_M} m from their match, pooled over pairs."
    );
    Some(s)
}
