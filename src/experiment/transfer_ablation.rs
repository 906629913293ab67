//! `ccl compare-transfer`: the benchmark ablation for a learned descriptor. One transfer
//! matrix made on the full benchmark (the reference) beside matrices of the same experiment
//! made on benchmarks with realism mechanisms switched off, and how much of the reference's
//! off-diagonal drop each of them accounts for.
//!
//! The drop of a matrix is 1 − its median off-diagonal ratio (the measure of the transfer
//! target); a mechanism accounts for the share of the reference's drop that disappears when
//! it is switched off. A negative share means the gap grew without it.

use super::figures::read_results;
use super::transfer::TransferMatrix;
use crate::error::{Error, Result};
use crate::stats::mean_std;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// A transfer matrix and the benchmark it was made on.
pub struct LabelledMatrix {
    pub folder: PathBuf,
    /// The benchmark's identity, as `results.json` records it.
    pub benchmark: String,
    pub variant: String,
    pub backbone: String,
    pub matrix: TransferMatrix,
    /// The median off-diagonal ratio of each seed's own matrix, in seed order.
    pub seed_medians: Vec<f64>,
}

/// The comparison of `ccl compare-transfer`. The variant and backbone, where not given, are
/// the ones the first ablated folder holds.
pub fn compare(
    reference: &Path,
    ablated: &[PathBuf],
    variant: Option<&str>,
    backbone: Option<&str>,
) -> Result<String> {
    let first = load(
        ablated
            .first()
            .ok_or_else(|| Error::Invalid("no ablated results folder named".into()))?,
        variant,
        backbone,
    )?;
    let (v, b) = (first.variant.clone(), first.backbone.clone());
    let reference = load(reference, Some(&v), Some(&b))?;
    let mut rows = vec![first];
    for d in &ablated[1..] {
        rows.push(load(d, Some(&v), Some(&b))?);
    }
    markdown(&reference, &rows)
}

/// The transfer matrix of (variant, backbone) in a results folder. Where `variant` or
/// `backbone` is not given, the folder must hold exactly one.
pub fn load(dir: &Path, variant: Option<&str>, backbone: Option<&str>) -> Result<LabelledMatrix> {
    let path = dir.join("results.json");
    let (_, benchmark, cells) = read_results(dir)?;
    let pick = |what: &str, given: Option<&str>, mut names: Vec<&str>| -> Result<String> {
        names.sort_unstable();
        names.dedup();
        match given {
            Some(g) if names.contains(&g) => Ok(g.to_string()),
            Some(g) => Err(Error::format(
                &path,
                format!(
                    "no transfer cells of {what} `{g}` (it has {})",
                    names.join(", ")
                ),
            )),
            None if names.len() == 1 => Ok(names[0].to_string()),
            None => Err(Error::format(
                &path,
                format!(
                    "{} {what}s have transfer cells ({}): name one with --{what}",
                    names.len(),
                    names.join(", ")
                ),
            )),
        }
    };
    let transfer: Vec<_> = cells.iter().filter(|c| c.trained_on.is_some()).collect();
    if transfer.is_empty() {
        return Err(Error::format(
            &path,
            "no transfer cells (the experiment needs `transfer = true`)",
        ));
    }
    let variant = pick(
        "variant",
        variant,
        transfer.iter().map(|c| c.variant.as_str()).collect(),
    )?;
    let backbone = pick(
        "backbone",
        backbone,
        transfer.iter().map(|c| c.backbone.as_str()).collect(),
    )?;
    let matrix = TransferMatrix::of(&cells, &variant, &backbone)
        .filter(|m| m.median_ratio().is_some())
        .ok_or_else(|| {
            Error::format(
                &path,
                format!(
                    "{variant} / {backbone}: no off-diagonal ratio (fewer than two trained rows)"
                ),
            )
        })?;
    let mut seeds: Vec<u64> = cells.iter().map(|c| c.seed).collect();
    seeds.sort_unstable();
    seeds.dedup();
    let seed_medians = seeds
        .iter()
        .filter_map(|s| {
            let of_seed: Vec<_> = cells.iter().filter(|c| c.seed == *s).cloned().collect();
            TransferMatrix::of(&of_seed, &variant, &backbone)?.median_ratio()
        })
        .collect();
    Ok(LabelledMatrix {
        folder: dir.to_path_buf(),
        benchmark,
        variant,
        backbone,
        matrix,
        seed_medians,
    })
}

/// What a benchmark label says was switched off ("none" for the full benchmark).
fn switched_off(benchmark: &str) -> String {
    match benchmark.split_once(", without ") {
        Some((_, rest)) => rest.trim_end_matches(')').to_string(),
        None => "none".into(),
    }
}

/// Mean ± std of per-seed values at two decimals.
fn seed_spread(v: &[f64]) -> String {
    match v {
        [] => "–".into(),
        [one] => format!("{one:.2}"),
        _ => {
            let (m, sd) = mean_std(v);
            format!("{m:.2} ± {sd:.2}")
        }
    }
}

/// The reference's drop that disappears in `m`, in % of the reference's drop.
pub fn share_of_drop(reference: f64, m: f64) -> Option<f64> {
    let drop = 1.0 - reference;
    (drop > 0.0).then(|| 100.0 * (m - reference) / drop)
}

/// The comparison table, reference first, as Markdown.
pub fn markdown(reference: &LabelledMatrix, ablated: &[LabelledMatrix]) -> Result<String> {
    for a in ablated {
        if a.matrix.columns != reference.matrix.columns {
            return Err(Error::Invalid(format!(
                "{} tests on {} but the reference {} on {}",
                a.folder.display(),
                a.matrix.columns.join(", "),
                reference.folder.display(),
                reference.matrix.columns.join(", ")
            )));
        }
    }
    let ref_median = reference.matrix.median_ratio().expect("checked by load");
    let mut s = format!(
        "| switched off | in-domain R@1 ({}) | median off-diagonal ratio | per-seed medians | mean ratio | cells ≤ 0.60 | untrained / in-domain (mean) | share of the drop it accounts for | seeds |\n|---|---|---|---|---|---|---|---|---|\n",
        reference.matrix.columns.join(", ")
    );
    for (i, m) in std::iter::once(reference).chain(ablated).enumerate() {
        let t = &m.matrix;
        let diag: Vec<String> = t
            .in_domain()
            .iter()
            .map(|d| d.map_or("–".into(), |d| format!("{d:.1}")))
            .collect();
        let ratios: Vec<f64> = t.ratios().iter().map(|r| r.2).collect();
        let median = t.median_ratio().expect("checked by load");
        let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
        let low = ratios.iter().filter(|r| **r <= 0.6).count();
        let untrained: Vec<f64> = t.untrained_share().into_iter().flatten().collect();
        let untrained = if untrained.is_empty() {
            "–".to_string()
        } else {
            format!(
                "{:.2}",
                untrained.iter().sum::<f64>() / untrained.len() as f64
            )
        };
        let share = if i == 0 {
            "–".to_string()
        } else {
            share_of_drop(ref_median, median).map_or("–".into(), |p| format!("{p:+.0} %"))
        };
        let off = switched_off(&m.benchmark);
        let label = if off == "none" {
            "(none: full benchmark)".to_string()
        } else {
            format!("`{off}`")
        };
        let _ = writeln!(
            s,
            "| {label} | {} | {median:.2} | {} | {mean:.2} | {low} of {} | {untrained} | {share} | {} |",
            diag.join(", "),
            seed_spread(&m.seed_medians),
            ratios.len(),
            t.seeds
        );
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn matrix(diag: f64, off: f64) -> TransferMatrix {
        TransferMatrix {
            rows: vec!["a".into(), "b".into()],
            columns: vec!["a".into(), "b".into()],
            mean: vec![vec![diag, off], vec![off, diag]],
            std: vec![vec![0.0; 2]; 2],
            seeds: 3,
        }
    }

    fn labelled(benchmark: &str, m: TransferMatrix) -> LabelledMatrix {
        LabelledMatrix {
            folder: PathBuf::from(benchmark),
            benchmark: benchmark.into(),
            variant: "v".into(),
            backbone: "b".into(),
            matrix: m,
            seed_medians: vec![0.7, 0.9],
        }
    }

    #[test]
    fn share_of_the_drop() {
        // Reference keeps 0.8 (drop 0.2); without the mechanism 0.9 (drop 0.1): half of it.
        assert!((share_of_drop(0.8, 0.9).unwrap() - 50.0).abs() < 1e-9);
        assert!((share_of_drop(0.8, 1.0).unwrap() - 100.0).abs() < 1e-9);
        assert!((share_of_drop(0.8, 0.7).unwrap() + 50.0).abs() < 1e-9);
        assert_eq!(share_of_drop(1.0, 0.9), None);
    }

    #[test]
    fn table_rows_name_what_was_switched_off() {
        let reference = labelled(
            "ccl-synthetic v2 demo seed 1 (4096 points)",
            matrix(50.0, 40.0),
        );
        let ablated = [labelled(
            "ccl-synthetic v2 demo seed 1 (4096 points, without frames)",
            matrix(50.0, 45.0),
        )];
        let md = markdown(&reference, &ablated).unwrap();
        assert!(
            md.contains(
                "| (none: full benchmark) | 50.0, 50.0 | 0.80 | 0.80 ± 0.14 | 0.80 | 0 of 2 | – | – | 3 |"
            ),
            "{md}"
        );
        assert!(
            md.contains(
                "| `frames` | 50.0, 50.0 | 0.90 | 0.80 ± 0.14 | 0.90 | 0 of 2 | – | +50 % | 3 |"
            ),
            "{md}"
        );
    }

    #[test]
    fn matrices_of_other_environments_are_refused() {
        let reference = labelled("r", matrix(50.0, 40.0));
        let mut other = matrix(50.0, 40.0);
        other.columns = vec!["a".into(), "c".into()];
        let err = markdown(&reference, &[labelled("x", other)]).unwrap_err();
        assert!(err.to_string().contains("tests on a, c"), "{err}");
    }
}
