//! Experiment files: a benchmark (a protocol file, or a preset generated when missing),
//! variants, backbones, seeds and the training settings. A new variant is a table here, not code.

use crate::error::{Error, IoContext, Result};
use crate::learn::config::{Negatives, TrainingConfig};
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
    /// The key encoder's momentum for this variant (default: `training.contrastive`'s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub momentum: Option<f64>,
    /// Negatives per query in the first step for this variant.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub negatives: Option<Negatives>,
    /// Negatives per query in later steps for this variant.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub continual_negatives: Option<Negatives>,
}

impl Variant {
    /// The experiment's training settings with this variant's overrides applied.
    pub fn training(&self, base: &TrainingConfig) -> TrainingConfig {
        let mut t = base.clone();
        if let Some(m) = self.momentum {
            t.contrastive.momentum = m;
        }
        if let Some(n) = self.negatives {
            t.contrastive.negatives = n;
        }
        if let Some(n) = self.continual_negatives {
            t.contrastive.continual_negatives = n;
        }
        t
    }

    /// The variant without its overrides (they live in the effective training settings).
    pub fn without_overrides(&self) -> Variant {
        Variant {
            momentum: None,
            negatives: None,
            continual_negatives: None,
            ..self.clone()
        }
    }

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
    /// Train on only the first N environments of the protocol (every step is still tested
    /// on all of them): 1 gives the cross-dataset generalisation table.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub steps: Option<usize>,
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

    /// The resolved experiment a results folder's `config.toml` records (protocol path as
    /// given to the run), and the backend it ran on.
    pub fn load_resolved(path: &Path) -> Result<(Experiment, String)> {
        let text = std::fs::read_to_string(path).at(path)?;
        let mut table: toml::Table =
            toml::from_str(&text).map_err(|e| Error::config(path, e.message()))?;
        let backend = match table.remove("backend") {
            Some(toml::Value::String(b)) => b,
            _ => {
                return Err(Error::config(
                    path,
                    "no `backend` (not a results folder's config.toml)",
                ))
            }
        };
        let e: Experiment = table
            .try_into()
            .map_err(|e: toml::de::Error| Error::config(path, e.message()))?;
        e.validate().map_err(|m| Error::config(path, m))?;
        Ok((e, backend))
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
            if v.joint && self.steps.is_some() {
                return Err(format!(
                    "variant `{}`: joint training has one step; `steps` does not apply",
                    v.name
                ));
            }
            v.training(&self.training)
                .validate()
                .map_err(|m| format!("variant `{}`: {m}", v.name))?;
        }
        if self.steps == Some(0) {
            return Err("`steps` must be at least 1".into());
        }
        self.training.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variant_overrides_replace_only_their_keys() {
        let base: TrainingConfig = toml::from_str(
            "epochs = 1\n[optimizer]\nkind = \"adam\"\nlearning_rate = 1e-3\nweight_decay = 0.0",
        )
        .unwrap();
        let v: Variant = toml::from_str(
            "name = \"m\"\nobjective = \"contrastive\"\nmomentum = 0.9\ncontinual_negatives = 100",
        )
        .unwrap();
        let t = v.training(&base);
        assert_eq!(t.contrastive.momentum, 0.9);
        assert_eq!(t.contrastive.continual_negatives, Negatives::Count(100));
        assert_eq!(t.contrastive.negatives, base.contrastive.negatives);
        assert_eq!(t.contrastive.temperature, base.contrastive.temperature);
        // Without overrides a variant serialises as before (committed fingerprints hold).
        let plain = toml::to_string(&v.without_overrides()).unwrap();
        assert!(
            !plain.contains("momentum") && !plain.contains("negatives"),
            "{plain}"
        );
    }
}
