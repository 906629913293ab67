//! `ccl report RESULTS_DIR`: every table and figure of a results folder, regenerated from its
//! `results.json` (and, for the t-SNE plots, the checkpoints beside it) without retraining:
//!
//! - `table.md` (as `ccl run` writes it) and `report.md`: the generalisation table (Recall@1
//!   on every environment after the first step), the figures, and what is missing;
//! - `figures/heatmap-<backbone>`: the mean recall matrix of each variant, side by side;
//! - `figures/curves-<backbone>`: Recall@1 on the first environment and mean forgetting after
//!   each step, one line per variant (the paper's Fig. 1);
//! - `figures/memory-<backbone>`: the memory's pairs per environment after each step;
//! - `figures/tsne-<backbone>`: descriptors of the first two environments after steps 1 and 2.

use super::cell::CellResult;
use super::config::Experiment;
use super::report::{write_reports, RESULTS_FORMAT};
use super::transfer::TransferMatrix;
use crate::data::environment::{load_all, LoadParts};
use crate::data::protocol::Protocol;
use crate::error::{Error, IoContext, Result};
use crate::eval::learned::describe;
use crate::eval::metrics::forgetting;
use crate::fsutil::write_atomic;
use crate::model::{backbone, checkpoint};
use crate::plot::charts::{self, Bars, Heatmap, Lines, Scatter, Series};
use crate::plot::tsne::{tsne, TsneOptions};
use crate::plot::Figure;
use crate::stats::mean_pm;
use crate::stats::{mean_std, seeds};
use burn::tensor::Device;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Descriptors per environment in a t-SNE panel.
const TSNE_POINTS: usize = 250;

/// What `ccl report` wrote and could not write.
#[derive(Debug, Default)]
pub struct ReportOutcome {
    pub files: Vec<PathBuf>,
    /// (variant, backbone, seed) cells the experiment declares but the results lack.
    pub missing_cells: Vec<String>,
    /// Figures that could not be made, and why.
    pub skipped: Vec<String>,
}

/// An experiment's configuration, benchmark identity and cells, each cell rescored from its
/// recall matrix (results written before a metric existed gain it).
pub(crate) fn read_results(dir: &Path) -> Result<(Experiment, String, Vec<CellResult>)> {
    let path = dir.join("results.json");
    let text = std::fs::read_to_string(&path).at(&path)?;
    let json: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| Error::format(&path, e.to_string()))?;
    match json.get("format").and_then(|v| v.as_u64()) {
        Some(RESULTS_FORMAT) => {}
        other => {
            return Err(Error::format(
                &path,
                format!(
                    "results format {} is not {RESULTS_FORMAT}: rerun `ccl run` on the experiment to rewrite it (finished cells are kept)",
                    other.map_or("(none)".to_string(), |v| v.to_string())
                ),
            ))
        }
    }
    let mut cells: Vec<CellResult> = serde_json::from_value(json["cells"].clone())
        .map_err(|e| Error::format(&path, format!("cells: {e}")))?;
    cells.iter_mut().for_each(CellResult::rescore);
    let benchmark = json["benchmark"]
        .as_str()
        .ok_or_else(|| Error::format(&path, "`benchmark` is missing or not a string"))?
        .to_string();
    let (exp, _) = Experiment::load_resolved(&dir.join("config.toml"))?;
    Ok((exp, benchmark, cells))
}

fn cell_dir(dir: &Path, c: &CellResult) -> PathBuf {
    dir.join("cells").join(c.dir_name())
}

/// The cells of one (variant, backbone), in seed order.
fn group<'a>(cells: &'a [CellResult], variant: &str, backbone: &str) -> Vec<&'a CellResult> {
    let mut g: Vec<&CellResult> = cells
        .iter()
        .filter(|c| c.variant == variant && c.backbone == backbone)
        .collect();
    g.sort_by_key(|c| c.seed);
    g
}

/// Element-wise mean of the groups' matrices.
fn mean_matrix(group: &[&CellResult]) -> Vec<Vec<f64>> {
    let rows = group[0].recall_matrix.len();
    let cols = group[0].recall_matrix[0].len();
    (0..rows)
        .map(|i| {
            (0..cols)
                .map(|j| {
                    group.iter().map(|c| c.recall_matrix[i][j]).sum::<f64>() / group.len() as f64
                })
                .collect()
        })
        .collect()
}

/// A transfer experiment's matrices (row trained on, column tested on), one panel a variant.
fn transfer_figure(exp: &Experiment, cells: &[CellResult], b: &str) -> Option<crate::plot::Figure> {
    let panels: Vec<Heatmap> = exp
        .cell_variants()
        .iter()
        .filter_map(|v| {
            let m = TransferMatrix::of(cells, &v.name, b)?;
            Some(Heatmap {
                title: format!("{} (n={})", v.name, m.seeds),
                rows: m.rows.clone(),
                columns: m.columns.clone(),
                values: m
                    .mean
                    .into_iter()
                    .map(|r| r.into_iter().map(Some).collect())
                    .collect(),
            })
        })
        .collect();
    (!panels.is_empty()).then(|| {
        Figure::new(charts::heatmaps(
            &format!(
                "{}: Recall@1 (%) of models trained on one environment, {b}",
                exp.name
            ),
            ["trained on", "tested on"],
            panels,
            4,
        ))
    })
}

fn heatmap_figure(exp: &Experiment, cells: &[CellResult], b: &str) -> Option<crate::plot::Figure> {
    let panels: Vec<Heatmap> = exp
        .variants
        .iter()
        .filter_map(|v| {
            let g = group(cells, &v.name, b);
            let first = g.first()?;
            let m = mean_matrix(&g);
            Some(Heatmap {
                title: format!("{} (n={})", v.name, g.len()),
                rows: first.steps.clone(),
                columns: first.environments.clone(),
                values: m
                    .into_iter()
                    .map(|r| r.into_iter().map(Some).collect())
                    .collect(),
            })
        })
        .collect();
    (!panels.is_empty()).then(|| {
        Figure::new(charts::heatmaps(
            &format!("{}: Recall@1 (%) after each step, {b}", exp.name),
            ["after training on", "tested on"],
            panels,
            4,
        ))
    })
}

fn curves_figure(exp: &Experiment, cells: &[CellResult], b: &str) -> Option<crate::plot::Figure> {
    let mut first_env = vec![];
    let mut forgot = vec![];
    let mut steps = vec![];
    let mut env0 = String::new();
    for v in &exp.cell_variants() {
        let g = group(cells, &v.name, b);
        let Some(first) = g.first() else { continue };
        if first.steps.len() < 2 {
            continue; // joint training has no curve
        }
        steps = first.steps.clone();
        env0 = first.environments[0].clone();
        // Per step, over the seeds: R@1 on the first environment and F so far.
        let over_seeds = |f: &dyn Fn(&CellResult, usize) -> f64| {
            let (mut mean, mut std) = (vec![], vec![]);
            for k in 0..steps.len() {
                let values: Vec<f64> = g.iter().map(|c| f(c, k)).collect();
                let (m, sd) = mean_std(&values);
                mean.push(Some(m));
                std.push((values.len() > 1).then_some(sd));
            }
            Series {
                name: v.name.clone(),
                mean,
                std,
            }
        };
        first_env.push(over_seeds(&|c, k| c.recall_matrix[k][0]));
        forgot.push(over_seeds(&|c, k| forgetting(&c.recall_matrix[..=k])));
    }
    if first_env.is_empty() {
        return None;
    }
    Some(Figure::new(charts::lines(
        &format!(
            "{}: over the steps, {b} (mean ± std over {})",
            exp.name,
            seeds(exp.seeds.len())
        ),
        "after training on",
        vec![
            Lines {
                title: format!("Recall@1 on {env0}"),
                x_labels: steps.clone(),
                y_label: "Recall@1 (%)".into(),
                series: first_env,
            },
            Lines {
                title: "mean forgetting".into(),
                x_labels: steps,
                y_label: "forgetting F (R@1 points)".into(),
                series: forgot,
            },
        ],
    )))
}

fn memory_figure(exp: &Experiment, cells: &[CellResult], b: &str) -> Option<crate::plot::Figure> {
    let panels: Vec<Bars> = exp
        .variants
        .iter()
        .filter_map(|v| {
            let c = *group(cells, &v.name, b).first()?;
            if c.memory.iter().all(Vec::is_empty) {
                return None;
            }
            Some(Bars {
                title: format!("{} (seed {})", v.name, c.seed),
                x_labels: c.steps.clone(),
                stacks: c.environments.clone(),
                values: c
                    .memory
                    .iter()
                    .map(|row| {
                        (0..c.environments.len())
                            .map(|j| row.get(j).copied().unwrap_or(0) as f64)
                            .collect()
                    })
                    .collect(),
            })
        })
        .collect();
    (!panels.is_empty()).then(|| {
        Figure::new(charts::bars(
            &format!(
                "{}: memory pairs per environment after each step, {b}",
                exp.name
            ),
            ["after training on", "pairs in memory"],
            panels,
        ))
    })
}

/// Descriptors of the first two environments' test sets under the checkpoints after steps 1
/// and 2 of each variant's first seed, embedded together per checkpoint.
fn tsne_figure(
    dir: &Path,
    exp: &Experiment,
    cells: &[CellResult],
    b: &str,
    device: &Device,
    outcome: &mut ReportOutcome,
) -> Result<Option<crate::plot::Figure>> {
    let Some(protocol_path) = &exp.protocol else {
        return Ok(None);
    };
    let mut wanted = vec![];
    for v in &exp.cell_variants() {
        let Some(c) = group(cells, &v.name, b).first().copied() else {
            continue;
        };
        if c.steps.len() < 2 {
            continue;
        }
        for step in 0..2 {
            let ckpt = cell_dir(dir, c).join(format!("step{step}.bpk"));
            if ckpt.is_file() {
                wanted.push((v.name.clone(), step, ckpt));
            } else {
                outcome.skipped.push(format!(
                    "t-SNE of {} / {b} after step {}: no checkpoint {}",
                    v.name,
                    step + 1,
                    ckpt.display()
                ));
            }
        }
    }
    if wanted.is_empty() {
        return Ok(None);
    }
    if !protocol_path.is_file() {
        outcome.skipped.push(format!(
            "t-SNE / {b}: the benchmark {} is not here",
            protocol_path.display()
        ));
        return Ok(None);
    }
    let protocol = Protocol::load(protocol_path)?;
    let two = Protocol {
        environments: protocol.environments.iter().take(2).cloned().collect(),
        ..protocol.clone()
    };
    let envs = load_all(&two, LoadParts::TEST)?;
    let names: Vec<String> = envs.iter().map(|e| e.spec.name.clone()).collect();
    // An even subsample of each test set, the same for every checkpoint.
    let mut clouds = vec![];
    let mut classes = vec![];
    for (k, e) in envs.iter().enumerate() {
        let n = e.test.clouds.len();
        let take = n.min(TSNE_POINTS);
        for i in 0..take {
            clouds.push(e.test.clouds[i * n / take].clone());
            classes.push(k);
        }
    }
    let points = backbone(b)?.points;
    let mut panels = vec![];
    for (variant, step, ckpt) in wanted {
        let model = checkpoint::load_descriptor(&ckpt, b, device)?;
        let d = describe(&model, &clouds, points, exp.eval_batch.max(1), device);
        let rows: Vec<Vec<f32>> = (0..d.len()).map(|i| d.row(i).to_vec()).collect();
        panels.push(Scatter {
            title: format!(
                "{variant} after step {} ({})",
                step + 1,
                names.get(step).map_or("", |s| s.as_str())
            ),
            points: tsne(&rows, &TsneOptions::default()),
            classes: classes.clone(),
        });
    }
    Ok(Some(Figure::new(charts::scatters(
        &format!(
            "{}: t-SNE of {} and {} test descriptors, {b}",
            exp.name,
            names[0],
            names.get(1).map_or("", |s| s.as_str())
        ),
        panels,
        &names,
        4,
    ))))
}

/// The step-1 row of every (variant, backbone): how a model trained on the first environment
/// alone does on all of them (the paper's multi-dataset generalisation table).
fn generalisation(exp: &Experiment, cells: &[CellResult]) -> String {
    let Some(envs) = cells.first().map(|c| c.environments.clone()) else {
        return String::new();
    };
    let mut s = format!(
        "## After the first step ({} only): Recall@1 / Recall@1% on every environment\n\n| variant | backbone | {} |\n|---|---|{}\n",
        envs[0],
        envs.join(" | "),
        "---|".repeat(envs.len())
    );
    for v in &exp.cell_variants() {
        for b in &exp.all_backbones() {
            let g = group(cells, &v.name, b);
            if g.is_empty() || g[0].steps[0] != envs[0] {
                // joint training's first step saw every environment
                continue;
            }
            let cols: Vec<String> = (0..envs.len())
                .map(|j| {
                    let r1 = mean_pm(&g.iter().map(|c| c.recall_matrix[0][j]).collect::<Vec<_>>());
                    let pct: Vec<f64> = g
                        .iter()
                        .filter_map(|c| c.recall_at_1_percent[0][j])
                        .collect();
                    if pct.is_empty() {
                        r1
                    } else {
                        format!("{r1} / {:.1}", mean_std(&pct).0)
                    }
                })
                .collect();
            let _ = writeln!(s, "| {} | {b} | {} |", v.name, cols.join(" | "));
        }
    }
    s
}

/// Writes every table and figure of the results folder `dir`.
pub fn report(dir: &Path, device: &Device, with_tsne: bool) -> Result<ReportOutcome> {
    let (exp, benchmark, cells) = read_results(dir)?;
    let mut outcome = ReportOutcome::default();
    for v in &exp.cell_variants() {
        for b in &exp.all_backbones() {
            for &seed in &exp.seeds {
                if !cells
                    .iter()
                    .any(|c| c.variant == v.name && &c.backbone == b && c.seed == seed)
                {
                    outcome
                        .missing_cells
                        .push(format!("{} / {b} / seed {seed}", v.name));
                }
            }
        }
    }
    write_reports(dir, &exp, &benchmark, &cells)?;
    outcome
        .files
        .extend(["results.json", "table.md"].map(|f| dir.join(f)));

    let figures = dir.join("figures");
    let mut md = format!("# {} — report\n\n{}\n\n", exp.name, exp.description.trim());
    if !exp.transfer {
        md += &generalisation(&exp, &cells);
    }
    for b in &exp.all_backbones() {
        if !cells.iter().any(|c| &c.backbone == b) {
            continue;
        }
        let _ = write!(md, "\n## {b}\n\n");
        if exp.transfer {
            for v in &exp.cell_variants() {
                if let Some(m) = TransferMatrix::of(&cells, &v.name, b) {
                    md += &m.markdown(&format!("{} / {b}", v.name));
                    md += "\n";
                }
            }
            if let Some(figure) = transfer_figure(&exp, &cells, b) {
                let [png, svg] = figure.save(&figures.join(format!("transfer-{b}")))?;
                let _ = writeln!(md, "![transfer {b}](figures/transfer-{b}.png)\n");
                outcome.files.extend([png, svg]);
            }
            continue;
        }
        let mut made = vec![
            ("heatmap", heatmap_figure(&exp, &cells, b)),
            ("curves", curves_figure(&exp, &cells, b)),
            ("memory", memory_figure(&exp, &cells, b)),
        ];
        if with_tsne {
            made.push((
                "tsne",
                tsne_figure(dir, &exp, &cells, b, device, &mut outcome)?,
            ));
        }
        for (kind, figure) in made {
            let Some(figure) = figure else { continue };
            let stem = figures.join(format!("{kind}-{b}"));
            let [png, svg] = figure.save(&stem)?;
            let _ = writeln!(md, "![{kind} {b}](figures/{kind}-{b}.png)\n");
            outcome.files.extend([png, svg]);
        }
    }
    if !outcome.missing_cells.is_empty() || !outcome.skipped.is_empty() {
        md += "\n## Missing\n\n";
        for m in &outcome.missing_cells {
            let _ = writeln!(
                md,
                "- cell {m}: not in results.json (not run, or the run was stopped)"
            );
        }
        for m in &outcome.skipped {
            let _ = writeln!(md, "- {m}");
        }
    }
    let report_path = dir.join("report.md");
    write_atomic(&report_path, md.as_bytes())?;
    outcome.files.push(report_path);
    Ok(outcome)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plot::charts::Chart;

    fn cell(seed: u64, first: f64) -> CellResult {
        let envs: Vec<String> = ["oxford", "dcc", "riverside"].map(String::from).to_vec();
        let m = vec![
            vec![first, 30.0, 30.0],
            vec![first - 5.0, 50.0, 31.0],
            vec![first - 9.0, 45.0, 60.0],
        ];
        CellResult {
            variant: "fine-tuning".into(),
            backbone: "pointnetvlad-small".into(),
            seed,
            trained_on: None,
            environments: envs.clone(),
            steps: envs,
            recall_at_1_percent: vec![vec![None; 3]; 3],
            mean_recall_at_1: 0.0,
            mir_at_1: 0.0,
            forgetting: 0.0,
            forgetting_tracker: 0.0,
            memory: vec![vec![]; 3],
            train_seconds: 1.0,
            calibration: vec![],
            recall_matrix: m,
        }
    }

    #[test]
    fn curves_carry_error_bars_once_a_variant_has_two_seeds() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/methods.toml");
        let exp = Experiment::load(&path).unwrap();
        let bars = |cells: &[CellResult]| {
            let figure = curves_figure(&exp, cells, "pointnetvlad-small").unwrap();
            let Chart::Lines { panels, .. } = &figure.chart else {
                panic!("curves are a line chart")
            };
            panels
                .iter()
                .map(|p| p.series[0].error_bars().len())
                .collect::<Vec<_>>()
        };
        assert_eq!(
            bars(&[cell(1, 40.0)]),
            [0, 0],
            "one seed: no spread to draw"
        );
        // Two seeds: a bar at every step of both panels, around the mean of the seeds.
        let two = [cell(1, 40.0), cell(2, 44.0)];
        assert_eq!(bars(&two), [3, 3]);
        let figure = curves_figure(&exp, &two, "pointnetvlad-small").unwrap();
        let Chart::Lines { panels, .. } = &figure.chart else {
            unreachable!()
        };
        let (i, lo, mean, hi) = panels[0].series[0].error_bars()[0];
        assert_eq!(i, 0);
        assert!((mean - 42.0).abs() < 1e-9 && (hi - lo - 2.0 * 8f64.sqrt()).abs() < 1e-9);
    }
}
