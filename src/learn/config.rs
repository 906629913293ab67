//! Training settings, read from the `[training]` table of an experiment file.

use burn::optim::decay::WeightDecayConfig;
use burn::optim::momentum::MomentumConfig;
use burn::optim::{AdamConfig, AdamWConfig, ModuleOptimizer, SgdConfig};
use serde::{Deserialize, Serialize};

fn default_pairs() -> usize {
    16
}
fn default_margin() -> f32 {
    0.2
}
fn default_true() -> bool {
    true
}
fn default_momentum() -> f64 {
    0.9
}
fn default_gamma() -> f64 {
    0.1
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingConfig {
    /// Pairs per batch: a batch holds twice as many clouds.
    #[serde(default = "default_pairs")]
    pub pairs_per_batch: usize,
    /// Epochs of the first continual step.
    pub epochs: usize,
    /// Epochs of every later step (default: `epochs`).
    #[serde(default)]
    pub continual_epochs: Option<usize>,
    pub optimizer: OptimizerConfig,
    #[serde(default)]
    pub schedule: ScheduleConfig,
    /// Triplet margin.
    #[serde(default = "default_margin")]
    pub margin: f32,
    /// Triplet "swap": the negative distance is min(d(a, n), d(p, n)).
    #[serde(default)]
    pub swap: bool,
    #[serde(default = "default_true")]
    pub augment: bool,
}

impl TrainingConfig {
    pub fn epochs(&self, step: usize) -> usize {
        if step == 0 {
            self.epochs
        } else {
            self.continual_epochs.unwrap_or(self.epochs)
        }
    }

    pub fn learning_rate(&self, step: usize, epoch: usize) -> f64 {
        let base = if step == 0 {
            self.optimizer.learning_rate
        } else {
            self.optimizer
                .continual_learning_rate
                .unwrap_or(self.optimizer.learning_rate)
        };
        self.schedule.at(base, epoch, self.epochs(step))
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.pairs_per_batch < 2 {
            return Err("training.pairs_per_batch must be at least 2".into());
        }
        if self.epochs == 0 {
            return Err("training.epochs must be at least 1".into());
        }
        if !self.optimizer.learning_rate.is_finite() || self.optimizer.learning_rate <= 0.0 {
            return Err("training.optimizer.learning_rate must be positive".into());
        }
        Ok(())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OptimizerKind {
    Sgd,
    Adam,
    Adamw,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimizerConfig {
    pub kind: OptimizerKind,
    pub learning_rate: f64,
    /// Learning rate of the continual steps (default: `learning_rate`).
    #[serde(default)]
    pub continual_learning_rate: Option<f64>,
    #[serde(default)]
    pub weight_decay: f64,
    /// SGD momentum (0 for none).
    #[serde(default = "default_momentum")]
    pub momentum: f64,
}

impl OptimizerConfig {
    pub fn build(&self) -> ModuleOptimizer {
        let decay =
            (self.weight_decay > 0.0).then(|| WeightDecayConfig::new(self.weight_decay as f32));
        match self.kind {
            OptimizerKind::Sgd => SgdConfig::new()
                .with_weight_decay(decay)
                .with_momentum((self.momentum > 0.0).then(|| {
                    MomentumConfig::new()
                        .with_momentum(self.momentum)
                        .with_dampening(0.0)
                }))
                .init(),
            OptimizerKind::Adam => AdamConfig::new().with_weight_decay(decay).init(),
            OptimizerKind::Adamw => AdamWConfig::new()
                .with_weight_decay(self.weight_decay as f32)
                .init(),
        }
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScheduleKind {
    #[default]
    Constant,
    Multistep,
    Cosine,
}

/// A per-epoch learning-rate schedule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleConfig {
    #[serde(default)]
    pub kind: ScheduleKind,
    /// Multistep: epochs at which the rate is multiplied by `gamma`.
    #[serde(default)]
    pub milestones: Vec<usize>,
    #[serde(default = "default_gamma")]
    pub gamma: f64,
    /// Cosine: the rate reached at the last epoch.
    #[serde(default)]
    pub min_learning_rate: f64,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        ScheduleConfig {
            kind: ScheduleKind::Constant,
            milestones: vec![],
            gamma: default_gamma(),
            min_learning_rate: 0.0,
        }
    }
}

impl ScheduleConfig {
    pub fn at(&self, base: f64, epoch: usize, epochs: usize) -> f64 {
        match self.kind {
            ScheduleKind::Constant => base,
            ScheduleKind::Multistep => {
                base * self
                    .gamma
                    .powi(self.milestones.iter().filter(|&&m| epoch >= m).count() as i32)
            }
            ScheduleKind::Cosine => {
                let t = epoch as f64 / (epochs.max(2) - 1) as f64;
                self.min_learning_rate
                    + 0.5
                        * (base - self.min_learning_rate)
                        * (1.0 + (std::f64::consts::PI * t).cos())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedules() {
        let m = ScheduleConfig {
            kind: ScheduleKind::Multistep,
            milestones: vec![2, 4],
            ..Default::default()
        };
        let lr: Vec<f64> = (0..6).map(|e| m.at(1.0, e, 6)).collect();
        assert_eq!(
            lr.iter().map(|v| (v * 100.0).round()).collect::<Vec<_>>(),
            [100.0, 100.0, 10.0, 10.0, 1.0, 1.0]
        );
        let c = ScheduleConfig {
            kind: ScheduleKind::Cosine,
            min_learning_rate: 0.1,
            ..Default::default()
        };
        assert!((c.at(1.0, 0, 5) - 1.0).abs() < 1e-12 && (c.at(1.0, 4, 5) - 0.1).abs() < 1e-12);
    }
}
