//! Experiment files: a benchmark (a protocol file, or a preset generated when missing),
//! variants, backbones, seeds and the training settings. A new variant is a table here, not code.

use crate::error::{Error, IoContext, Result};
use crate::learn::config::TrainingConfig;
pub use crate::learn::strategy::{Distillation, Memory, Objective, Strategy};
use crate::sim::Preset;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// One variant of an experiment: how the continual learner is composed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Variant {
    pub name: String,
    #[serde(default)]
    pub description: String,
    #[serde(default)]
    pub objective: Objective,
    #[serde(default)]
    pub projector: bool,
    #[serde(default)]
    pub memory: Memory,
    #[serde(default)]
    pub distillation: Distillation,
    /// Train once on every environment's data together (the upper bound of the methods table).
    #[serde(default)]
    pub joint: bool,
}

impl Variant {
    /// The parts of the learner this variant declares.
    pub fn strategy(&self) -> Strategy {
        Strategy {
            objective: self.objective,
            projector: self.projector,
            memory: self.memory,
            distillation: self.distillation,
            joint: self.joint,
        }
    }
}

fn default_seeds() -> Vec<u64> {
    vec![1]
}

fn default_eval_batch() -> usize {
    64
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// A protocol file (relative to the experiment file) …
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub protocol: Option<PathBuf>,
    /// … or a synthetic preset, generated under `data/<preset>` when missing.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<Preset>,
    pub backbones: Vec<String>,
    #[serde(default = "default_seeds")]
    pub seeds: Vec<u64>,
    /// Clouds per batch when computing evaluation descriptors.
    #[serde(default = "default_eval_batch")]
    pub eval_batch: usize,
    pub training: TrainingConfig,
    #[serde(rename = "variant")]
    pub variants: Vec<Variant>,
}

impl Experiment {
    pub fn load(path: &Path) -> Result<Experiment> {
        let text = std::fs::read_to_string(path).at(path)?;
        let mut e: Experiment =
            toml::from_str(&text).map_err(|e| Error::config(path, e.message()))?;
        if let Some(p) = &e.protocol {
            if p.is_relative() {
                e.protocol = Some(path.parent().unwrap_or(Path::new("")).join(p));
            }
        }
        e.validate().map_err(|m| Error::config(path, m))?;
        Ok(e)
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.protocol.is_some() == self.preset.is_some() {
            return Err("name exactly one of `protocol` and `preset`".into());
        }
        if self.variants.is_empty() || self.backbones.is_empty() || self.seeds.is_empty() {
            return Err("at least one [[variant]], one backbone and one seed are needed".into());
        }
        for b in &self.backbones {
            crate::model::backbone(b).map_err(|e| e.to_string())?;
        }
        let mut names = std::collections::HashSet::new();
        for v in &self.variants {
            if !names.insert(&v.name) {
                return Err(format!("variant `{}` appears twice", v.name));
            }
            v.strategy()
                .validate()
                .map_err(|m| format!("variant `{}`: {m}", v.name))?;
        }
        self.training.validate()
    }
}
