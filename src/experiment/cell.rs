//! One cell of an experiment: a (variant, backbone, seed) run through the protocol, or in a
//! transfer matrix one step on one environment. Its name, its folder, its recall matrix and
//! the continual metrics scored from it.

use super::calibration::CalibrationRow;
use crate::eval::metrics::{Scores, JOINT};
use serde::{Deserialize, Serialize};

/// What the untrained row of a transfer matrix is called in `trained_on`.
pub const UNTRAINED: &str = "none";

/// The folder name of a cell under `cells/`.
pub fn cell_name(variant: &str, backbone: &str, seed: u64, trained_on: Option<&str>) -> String {
    match trained_on {
        Some(on) => format!("{variant}__{backbone}__s{seed}__on-{on}"),
        None => format!("{variant}__{backbone}__s{seed}"),
    }
}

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
    pub calibration: Vec<CalibrationRow>,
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
        cell_name(
            &self.variant,
            &self.backbone,
            self.seed,
            self.trained_on.as_deref(),
        )
    }
}
