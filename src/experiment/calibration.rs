//! The benchmark's calibration: does it pose the continual problem for a backbone at its
//! recipe? Per environment, on the validation split (the test sets are never loaded):
//!
//! - **frozen**: the randomly initialised network with BatchNorm's statistics re-estimated
//!   on the environment, what calibrated statistics give without any learning;
//! - **trained**: the network right after the step that learns the environment, with its
//!   queries split by the offset to their match (under and over 5 m);
//! - **after the next step**, and that network with BatchNorm re-estimated on the environment
//!   again: how much of what one more step costs is running statistics, not weights.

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
