//! A run beside the committed reference results of its experiment: after `ccl run`, the user
//! sees their mR@1 and F next to the ones in `results/`, on the same rows.

use super::cell::CellResult;
use super::figures::read_results;
use crate::error::Result;
use crate::stats::mean_pm;
use std::path::Path;

/// The summary rows of the run in `dir` beside those of `reference`, as a Markdown table;
/// `None` where there is no reference to compare with (none committed, or it is `dir`).
pub fn beside(dir: &Path, reference: &Path) -> Result<Option<String>> {
    let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    };
    if !reference.join("results.json").is_file() || same(dir, reference) {
        return Ok(None);
    }
    let (exp, benchmark, mine) = read_results(dir)?;
    let (_, reference_benchmark, theirs) = read_results(reference)?;
    let mut s = format!(
        "This run ({}) beside the committed reference ({}):\n\n",
        dir.display(),
        reference.display()
    );
    if reference_benchmark != benchmark {
        s += &format!(
            "(not comparable: the reference was made on {reference_benchmark}, this run on {benchmark})\n\n"
        );
    }
    s += "| variant | backbone | mR@1 (this run) | mR@1 (reference) | F (this run) | F (reference) | seeds |\n|---|---|---|---|---|---|---|\n";
    let group = |cells: &[CellResult], variant: &str, backbone: &str| -> Vec<CellResult> {
        cells
            .iter()
            .filter(|c| c.variant == variant && c.backbone == backbone && c.trained_on.is_none())
            .cloned()
            .collect()
    };
    let stat = |cells: &[CellResult], metric: fn(&CellResult) -> f64| {
        if cells.is_empty() {
            "–".to_string()
        } else {
            mean_pm(&cells.iter().map(metric).collect::<Vec<_>>())
        }
    };
    let mut rows = 0;
    for v in exp.cell_variants() {
        for b in exp.all_backbones() {
            let (a, r) = (group(&mine, &v.name, &b), group(&theirs, &v.name, &b));
            if a.is_empty() {
                continue;
            }
            rows += 1;
            let forgets = a[0].steps.len() > 1;
            let f = |cells: &[CellResult]| {
                if forgets {
                    stat(cells, |c| c.forgetting)
                } else {
                    "—".to_string()
                }
            };
            s += &format!(
                "| {} | {b} | {} | {} | {} | {} | {} / {} |\n",
                v.name,
                stat(&a, |c| c.mean_recall_at_1),
                stat(&r, |c| c.mean_recall_at_1),
                f(&a),
                f(&r),
                a.len(),
                r.len()
            );
        }
    }
    Ok((rows > 0).then_some(s))
}
