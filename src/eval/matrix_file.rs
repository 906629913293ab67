//! A recall matrix read from CSV, in the layout of the per-cell `recall_matrix.csv` that
//! `ccl run` writes, so that `ccl metrics` can score any matrix, a paper's included.
//!
//! Header `after_step,<environment>,…`; one row per training step, its first cell the
//! environment that step learnt (row t names column t; `joint` as the only row for joint
//! training); recall in percent; an empty cell or `-` for an environment not tested after
//! that step. Every cell the metrics read must be there: the diagonal and below, and the whole
//! final row.

use super::metrics::{Scores, JOINT};
use crate::error::{Error, Result};
use std::path::Path;

/// A recall matrix and what its rows and columns are.
#[derive(Clone, Debug, PartialEq)]
pub struct MatrixFile {
    pub environments: Vec<String>,
    pub steps: Vec<String>,
    /// R[t][j] in percent; NaN where the file says the environment was not tested.
    pub recall: Vec<Vec<f64>>,
}

impl MatrixFile {
    pub fn read(path: &Path) -> Result<MatrixFile> {
        let mut reader = csv::ReaderBuilder::new()
            .trim(csv::Trim::All)
            .from_path(path)
            .map_err(|e| Error::csv(path, e))?;
        let headers = reader.headers().map_err(|e| Error::csv(path, e))?.clone();
        let bad = |message: String| Error::format(path, message);
        if headers.get(0) != Some("after_step") || headers.len() < 2 {
            return Err(bad(format!(
                "header must be `after_step,<environment>,…`, found `{}`",
                headers.iter().collect::<Vec<_>>().join(",")
            )));
        }
        let environments: Vec<String> = headers.iter().skip(1).map(str::to_string).collect();
        for (j, e) in environments.iter().enumerate() {
            if e.is_empty() || environments[..j].contains(e) {
                return Err(bad(format!(
                    "header: environment {} `{e}` is empty or repeated",
                    j + 1
                )));
            }
        }
        let mut steps = vec![];
        let mut recall = vec![];
        for (t, record) in reader.records().enumerate() {
            let record = record.map_err(|e| Error::csv(path, e))?;
            let line = t + 2;
            let step = record.get(0).unwrap_or("").to_string();
            let expected = environments.get(t);
            if step != JOINT && Some(&step) != expected {
                return Err(bad(format!(
                    "line {line}: step `{step}` must be the environment of column {} (`{}`), or `{JOINT}` as the only row",
                    t + 1,
                    expected.map_or("none: more steps than environments", String::as_str)
                )));
            }
            let row = environments
                .iter()
                .enumerate()
                .map(|(j, env)| {
                    let cell = record.get(j + 1).unwrap_or("");
                    if cell.is_empty() || cell == "-" {
                        return Ok(f64::NAN);
                    }
                    match cell.parse::<f64>() {
                        Ok(v) if (0.0..=100.0).contains(&v) => Ok(v),
                        Ok(v) => Err(bad(format!(
                            "line {line}, `{env}`: recall {v} is outside [0, 100] (percent)"
                        ))),
                        Err(_) => Err(bad(format!(
                            "line {line}, `{env}`: `{cell}` is not a number"
                        ))),
                    }
                })
                .collect::<Result<Vec<f64>>>()?;
            steps.push(step);
            recall.push(row);
        }
        if recall.is_empty() {
            return Err(bad("no steps: the file has a header only".into()));
        }
        let joint = steps.iter().any(|s| s == JOINT);
        if joint && steps.len() > 1 {
            return Err(bad(format!(
                "`{JOINT}` must be the only row (joint training is one step)"
            )));
        }
        let last = recall.len() - 1;
        for (t, row) in recall.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                let needed = t == last || j <= t;
                if needed && v.is_nan() {
                    return Err(bad(format!(
                        "line {}, `{}`: recall missing, and the metrics need it ({})",
                        t + 2,
                        environments[j],
                        if t == last {
                            "the final row enters mR@1 whole"
                        } else {
                            "an environment learnt by then"
                        }
                    )));
                }
            }
        }
        Ok(MatrixFile {
            environments,
            steps,
            recall,
        })
    }

    /// Joint training: one step that learnt every environment.
    pub fn is_joint(&self) -> bool {
        self.steps.len() == 1 && self.steps[0] == JOINT
    }

    pub fn scores(&self) -> Scores {
        Scores::of(&self.recall, self.is_joint())
    }
}
