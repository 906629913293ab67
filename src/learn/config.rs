//! Training settings, read from the `[training]` table of an experiment file.

use super::adam::FusedAdam;
pub use super::memory::MemoryConfig;
use super::strategy::Objective;
use burn::optim::decay::WeightDecayConfig;
use burn::optim::momentum::MomentumConfig;
use burn::optim::{ModuleOptimizer, SgdConfig};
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
    #[serde(default)]
    pub contrastive: ContrastiveConfig,
    #[serde(default)]
    pub memory: MemoryConfig,
    #[serde(default)]
    pub distillation: DistillationConfig,
    #[serde(default, skip_serializing_if = "is_default")]
    pub prompt: PromptConfig,
}

/// `[training.prompt]`: the prompt-only stage of LifelongPR's two-stage training (variants with
/// `prompt = "two-stage"` or `"prompt-only"`); the backbone stage trains `continual_epochs` at
/// the continual learning rate, as every method's later steps do.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PromptConfig {
    /// Epochs of the prompt-only stage of each later step (default: `continual_epochs`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epochs: Option<usize>,
    /// Its learning rate over the backbone stage's (default 5: LifelongPR's 1e-3 against 2e-4).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learning_rate_factor: Option<f64>,
    /// Dropout in the prompt's FFN while it trains (default 0.5, LifelongPR's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dropout: Option<f64>,
}

impl PromptConfig {
    pub fn dropout(&self) -> f64 {
        self.dropout.unwrap_or(crate::model::prompt::DROPOUT)
    }

    pub fn learning_rate_factor(&self) -> f64 {
        self.learning_rate_factor.unwrap_or(5.0)
    }
}

/// How many pool rows each query draws as negatives.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Negatives {
    Count(usize),
    /// Every pool row that is not one of the query's non-negatives.
    Every(AllRows),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AllRows {
    All,
}

impl Negatives {
    /// The number drawn from `available` valid rows.
    pub fn take(self, available: usize) -> usize {
        match self {
            Negatives::Count(k) => k.min(available),
            Negatives::Every(_) => available,
        }
    }
}

fn default_temperature() -> f32 {
    0.07
}
fn default_key_momentum() -> f64 {
    0.99
}
fn default_negatives() -> Negatives {
    Negatives::Count(10_000)
}
fn default_continual_negatives() -> Negatives {
    Negatives::Count(1_000)
}

/// `[training.contrastive]`: the asymmetric contrastive objective (REFERENCE §4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ContrastiveConfig {
    /// τ of the InfoNCE loss.
    #[serde(default = "default_temperature")]
    pub temperature: f32,
    /// m of the key encoder's update θ_k ← m·θ_k + (1 − m)·θ_q.
    #[serde(default = "default_key_momentum")]
    pub momentum: f64,
    /// Negatives per query in the first step: a count, or "all".
    #[serde(default = "default_negatives")]
    pub negatives: Negatives,
    /// Negatives per query in every later step.
    #[serde(default = "default_continual_negatives")]
    pub continual_negatives: Negatives,
}

impl Default for ContrastiveConfig {
    fn default() -> Self {
        ContrastiveConfig {
            temperature: default_temperature(),
            momentum: default_key_momentum(),
            negatives: default_negatives(),
            continual_negatives: default_continual_negatives(),
        }
    }
}

impl ContrastiveConfig {
    pub fn negatives(&self, step: usize) -> Negatives {
        if step == 0 {
            self.negatives
        } else {
            self.continual_negatives
        }
    }
}

/// For keys whose default is left out of the resolved configuration (and so of fingerprints).
pub(crate) fn is_default<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
}

/// Where the weight λ of the distillation term comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KdWeighting {
    /// λ = memory clouds / current clouds (the paper).
    #[default]
    Ratio,
    /// λ = 1 / (1 + exp(γ·(e/E − 0.5))) over the step's epochs (the authors' code).
    Sigmoid,
}

/// How distribution KD treats each cloud's similarity to itself.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Diagonal {
    /// Left out of both softmaxes.
    #[default]
    Exclude,
    /// Kept as a constant logit of 0 (the authors' code multiplies it by zero).
    Zero,
}

fn default_kd_temperature() -> f32 {
    0.1
}
fn default_kd_gamma() -> f64 {
    10.0
}
fn default_structure_margin() -> f32 {
    0.0002
}
fn default_structure_weight() -> f64 {
    110.0
}

/// `[training.distillation]`: the teacher terms (REFERENCE §4 and §5).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DistillationConfig {
    /// τ' of distribution KD.
    #[serde(default = "default_kd_temperature")]
    pub temperature: f32,
    #[serde(default)]
    pub diagonal: Diagonal,
    /// λ of distribution KD.
    #[serde(default)]
    pub weighting: KdWeighting,
    /// γ of the sigmoid schedule (both KDs).
    #[serde(default = "default_kd_gamma")]
    pub gamma: f64,
    /// Structure-aware KD (InCloud): hinge margin on the smooth-L1 angle difference.
    #[serde(default = "default_structure_margin")]
    pub structure_margin: f32,
    /// Structure-aware KD: weight, times the sigmoid schedule.
    #[serde(default = "default_structure_weight")]
    pub structure_weight: f64,
}

impl Default for DistillationConfig {
    fn default() -> Self {
        DistillationConfig {
            temperature: default_kd_temperature(),
            diagonal: Diagonal::default(),
            weighting: KdWeighting::default(),
            gamma: default_kd_gamma(),
            structure_margin: default_structure_margin(),
            structure_weight: default_structure_weight(),
        }
    }
}

impl DistillationConfig {
    /// The sigmoid schedule at `epoch` of `epochs`: 1 / (1 + exp(γ·(e/E − 0.5))).
    pub fn sigmoid(&self, epoch: usize, epochs: usize) -> f64 {
        let t = epoch as f64 / epochs.max(1) as f64;
        1.0 / (1.0 + (self.gamma * (t - 0.5)).exp())
    }
}

impl TrainingConfig {
    /// The settings a first step with `objective` reads, every other key at its default: no
    /// continual epochs, rate or negatives, no memory, distillation or prompt (see
    /// [`super::strategy::Strategy::first_step`]), and only the objective's own loss settings.
    pub fn first_step(&self, objective: Objective) -> TrainingConfig {
        let mut t = TrainingConfig {
            continual_epochs: None,
            memory: MemoryConfig::default(),
            distillation: DistillationConfig::default(),
            prompt: PromptConfig::default(),
            ..self.clone()
        };
        t.optimizer.continual_learning_rate = None;
        t.contrastive.continual_negatives = default_continual_negatives();
        match objective {
            Objective::Triplet => t.contrastive = ContrastiveConfig::default(),
            Objective::Contrastive => {
                t.margin = default_margin();
                t.swap = false;
            }
        }
        t
    }

    pub fn epochs(&self, step: usize) -> usize {
        if step == 0 {
            self.epochs
        } else {
            self.continual_epochs.unwrap_or(self.epochs)
        }
    }

    /// Memory pairs beside each current batch under memory review.
    pub fn memory_pairs_per_batch(&self) -> usize {
        self.memory.pairs_per_batch.unwrap_or(self.pairs_per_batch)
    }

    /// The learning rate step `step` starts from, before the schedule.
    pub fn base_learning_rate(&self, step: usize) -> f64 {
        if step == 0 {
            self.optimizer.learning_rate
        } else {
            self.optimizer
                .continual_learning_rate
                .unwrap_or(self.optimizer.learning_rate)
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.pairs_per_batch < 2 {
            return Err("training.pairs_per_batch must be at least 2".into());
        }
        if self.epochs == 0 {
            return Err("training.epochs must be at least 1".into());
        }
        if self.continual_epochs == Some(0) {
            return Err("training.continual_epochs must be at least 1".into());
        }
        if !self.optimizer.learning_rate.is_finite() || self.optimizer.learning_rate <= 0.0 {
            return Err("training.optimizer.learning_rate must be positive".into());
        }
        let c = &self.contrastive;
        if !c.temperature.is_finite() || c.temperature <= 0.0 {
            return Err("training.contrastive.temperature must be positive".into());
        }
        if !(0.0..=1.0).contains(&c.momentum) {
            return Err("training.contrastive.momentum must lie in [0, 1]".into());
        }
        for (key, n) in [
            ("negatives", c.negatives),
            ("continual_negatives", c.continual_negatives),
        ] {
            if let Negatives::Count(k) = n {
                if k < 2 * self.pairs_per_batch {
                    return Err(format!(
                        "training.contrastive.{key} = {k} is below the batch ({} clouds); \
                         the pool must offer at least a batch of negatives",
                        2 * self.pairs_per_batch
                    ));
                }
            }
        }
        self.memory.validate()?;
        if self.memory.pairs == 0 {
            return Err("training.memory.pairs must be at least 1".into());
        }
        if let Some(k) = self.memory.pairs_per_batch {
            if k == 0 || k > self.memory.pairs {
                return Err(format!(
                    "training.memory.pairs_per_batch = {k} must lie in 1..={} (training.memory.pairs)",
                    self.memory.pairs
                ));
            }
        }
        if !self.distillation.temperature.is_finite() || self.distillation.temperature <= 0.0 {
            return Err("training.distillation.temperature must be positive".into());
        }
        if self.prompt.epochs == Some(0) {
            return Err("training.prompt.epochs must be at least 1: a stage with no epochs".into());
        }
        if let Some(f) = self.prompt.learning_rate_factor {
            if !f.is_finite() || f <= 0.0 {
                return Err("training.prompt.learning_rate_factor must be positive".into());
            }
        }
        if let Some(p) = self.prompt.dropout {
            if !(0.0..1.0).contains(&p) {
                return Err("training.prompt.dropout must be in [0, 1)".into());
            }
        }
        Ok(())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OptimizerKind {
    Sgd,
    Adam,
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
            OptimizerKind::Adam => {
                FusedAdam::init((self.weight_decay > 0.0).then_some(self.weight_decay as f32))
            }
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
