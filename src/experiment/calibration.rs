//! The benchmark's calibration: does it pose the continual problem for a backbone at its
//! recipe? Per environment, on the validation split (the test sets are never loaded):
//!
//! - **frozen**: the randomly initialised network with BatchNorm's statistics re-estimated
//!   on the environment, what calibrated statistics give without any learning;
//! - **trained**: the network right after the step that learns the environment, with its
//!   queries split by the offset to their match (under and over 5 m);
//! - **after the next step**, and that network with BatchNorm re-estimated on the environment
//!   again: how much of what one more step costs is running statistics, not weights.

use super::report::{mean_pm, CellResult};
use crate::data::environment::{Environment, HeldOut};
use crate::error::{Error, IoContext, Result};
use crate::eval::knn::Euclidean;
use crate::eval::learned::describe;
use crate::eval::near_far::{near_far, NearFar, SPLIT_M};
use crate::eval::recall::evaluate;
use crate::fsutil::write_atomic;
use crate::learn::learner::init_backbone;
use crate::learn::recalibrate::reestimate_batchnorm;
use crate::model::encoder::Encoder;
use crate::model::{BackboneEntry, Descriptor};
use burn::module::Module;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use std::fmt::Write;
use std::path::Path;

/// One environment of one cell.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationRow {
    pub environment: String,
    /// R@1 of the random network, BatchNorm re-estimated on the environment.
    pub frozen: f64,
    pub frozen_split: NearFar,
    /// R@1 right after the step that learns the environment.
    pub trained: f64,
    pub trained_split: NearFar,
    /// R@1 after the next step (none for the last environment).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub after_next: Option<f64>,
    /// That network's R@1 with BatchNorm re-estimated on the environment.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reestimated: Option<f64>,
}

/// What a cell's calibration needs besides its checkpoints.
pub struct Calibrate<'a> {
    pub envs: &'a [Environment],
    pub entry: &'a BackboneEntry,
    pub seed: u64,
    /// Clouds per re-estimation batch: the training batch.
    pub batch: usize,
    pub eval_batch: usize,
    pub device: &'a Device,
    /// The autodiff device, where BatchNorm follows the data.
    pub train_device: &'a Device,
}

impl Calibrate<'_> {
    /// The rows of a cell whose first `steps` steps learnt the protocol's environments in
    /// order; `load(k)` gives the network after step `k` on the training device.
    pub fn rows(
        &self,
        steps: usize,
        load: &dyn Fn(usize) -> Result<Encoder>,
    ) -> Result<Vec<CalibrationRow>> {
        let mut rows = vec![];
        for (e, env) in self.envs.iter().enumerate().take(steps) {
            let init = init_backbone(self.entry, self.train_device, self.seed);
            let frozen = self.reestimated(Encoder::new(init, false, self.train_device), env);
            let (frozen_r1, frozen_split) = self.score(&frozen, env);
            let (trained, trained_split) = self.score(&load(e)?.valid(), env);
            let (after_next, reestimated) = if e + 1 < steps {
                let after = load(e + 1)?;
                let before = self.score(&after.valid(), env).0;
                (
                    Some(before),
                    Some(self.score(&self.reestimated(after, env), env).0),
                )
            } else {
                (None, None)
            };
            rows.push(CalibrationRow {
                environment: env.spec.name.clone(),
                frozen: frozen_r1,
                frozen_split,
                trained,
                trained_split,
                after_next,
                reestimated,
            });
        }
        Ok(rows)
    }

    fn reestimated(&self, model: Encoder, env: &Environment) -> Encoder {
        let clouds = &env.training.clouds;
        reestimate_batchnorm(
            model,
            clouds,
            self.entry.points,
            self.batch,
            self.train_device,
        )
    }

    /// R@1 on the environment's validation split, and its near / far split.
    fn score(&self, model: &dyn Descriptor, env: &Environment) -> (f64, NearFar) {
        let (set, eval) = env.held_out(HeldOut::Validation);
        let d = describe(
            model,
            &set.clouds,
            self.entry.points,
            self.eval_batch,
            self.device,
        );
        let seconds: Vec<f64> = set.scans.iter().map(|s| s.seconds).collect();
        let matcher = Euclidean(&d);
        let r = evaluate(&env.spec.name, &matcher, &set.positions(), &seconds, eval);
        (r.recall_at_1, near_far(&matcher, set, eval, SPLIT_M))
    }
}

/// Where a cell folder keeps its calibration.
pub const FILE: &str = "calibration.json";

pub fn save(cell: &Path, rows: &[CalibrationRow]) -> Result<()> {
    let text = serde_json::to_string_pretty(rows).expect("rows serialise") + "\n";
    write_atomic(&cell.join(FILE), text.as_bytes())
}

/// A cell's calibration rows, if it has them.
pub fn load(cell: &Path) -> Result<Option<Vec<CalibrationRow>>> {
    let path = cell.join(FILE);
    if !path.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).at(&path)?;
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| Error::format(&path, e.to_string()))
}

/// The calibration tables of `cells` (those of `backbone` that carry rows), mean ± std over
/// seeds, and what they say against the benchmark's targets.
pub fn table(cells: &[CellResult], variant: &str, backbone: &str) -> Option<String> {
    let group: Vec<&CellResult> = cells
        .iter()
        .filter(|c| c.variant == variant && c.backbone == backbone && !c.calibration.is_empty())
        .collect();
    let first = group.first()?;
    let mut s = format!(
        "## Calibration, {variant} / {backbone} ({} seeds, validation split)\n\n\
         | environment | frozen | trained | trained − frozen | near / far (trained) | near / far (frozen) | after the next step | loss | BatchNorm re-estimated | loss from statistics |\n\
         |---|---|---|---|---|---|---|---|---|---|\n",
        group.len()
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
