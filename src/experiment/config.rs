//! Experiment files: a benchmark (a protocol file, or a preset generated when missing),
//! variants, backbones, seeds and the training settings. A new variant is a table here, not code.

use crate::error::{Error, IoContext, Result};
use crate::learn::config::{is_default, TrainingConfig};
use crate::learn::strategy::Prompting;
pub use crate::learn::strategy::{Distillation, Memory, Objective, Strategy};
use crate::model::Network;
use crate::sim::Preset;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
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
    /// LifelongPR's prompt and how it trains: none, one-stage, two-stage, prompt-only.
    #[serde(default, skip_serializing_if = "is_default")]
    pub prompt: Prompting,
    /// `[variant.training]`: keys of `[training]` this variant sets otherwise, merged over the
    /// experiment's (and its backbone's recipe): `[variant.training.contrastive] momentum = 0.9`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training: Option<toml::Table>,
    /// Learning rate and epochs of a sweep's grid point (set by [`Experiment::cell_variants`]).
    #[serde(skip)]
    pub recipe: Recipe,
}

/// The learning rate and epochs a backbone (or a sweep's grid point) trains with, over the
/// experiment's `[training]`.
///
/// In `[recipe.<backbone>]` an objective swept on its own carries its own recipe, over the
/// backbone's (`[recipe.minkloc3d-small.contrastive]`): the rate that suits a loss is not the
/// rate that suits another one on the same network.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learning_rate: Option<f64>,
    /// Epochs of the first step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epochs: Option<usize>,
    /// Epochs of every later step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub continual_epochs: Option<usize>,
    /// The triplet loss's own recipe on this backbone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub triplet: Option<Box<Recipe>>,
    /// The contrastive objective's own recipe on this backbone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub contrastive: Option<Box<Recipe>>,
}

impl Recipe {
    /// This recipe's settings, then those of `objective`'s own recipe where it has one.
    pub fn apply(&self, objective: Objective, t: &mut TrainingConfig) {
        if let Some(lr) = self.learning_rate {
            t.optimizer.learning_rate = lr;
        }
        if let Some(e) = self.epochs {
            t.epochs = e;
        }
        if let Some(e) = self.continual_epochs {
            t.continual_epochs = Some(e);
        }
        if let Some(own) = self.for_objective(objective) {
            own.apply(objective, t);
        }
    }

    fn for_objective(&self, objective: Objective) -> Option<&Recipe> {
        match objective {
            Objective::Triplet => self.triplet.as_deref(),
            Objective::Contrastive => self.contrastive.as_deref(),
        }
    }

    pub fn is_empty(&self) -> bool {
        *self == Recipe::default()
    }

    /// An objective's recipe holds learning rate and epochs only.
    fn validate_objectives(&self) -> std::result::Result<(), String> {
        for (name, own) in [
            ("triplet", &self.triplet),
            ("contrastive", &self.contrastive),
        ] {
            if own
                .as_deref()
                .is_some_and(|r| r.triplet.is_some() || r.contrastive.is_some())
            {
                return Err(format!(
                    "`{name}`: an objective's recipe sets `learning_rate`, `epochs` and `continual_epochs` only"
                ));
            }
        }
        Ok(())
    }
}

/// `[sweep]`: the grid of recipes a sweep trains every variant with, scored on the
/// validation split only. `epochs` sets the first and the later steps' epochs alike.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sweep {
    pub learning_rate: Vec<f64>,
    pub epochs: Vec<usize>,
}

impl Sweep {
    /// Every grid point, learning rates outermost.
    pub fn grid(&self) -> Vec<Recipe> {
        self.learning_rate
            .iter()
            .flat_map(|&lr| {
                self.epochs.iter().map(move |&e| Recipe {
                    learning_rate: Some(lr),
                    epochs: Some(e),
                    continual_epochs: Some(e),
                    ..Recipe::default()
                })
            })
            .collect()
    }
}

/// A grid point's name, appended to a variant's.
pub fn recipe_label(r: &Recipe) -> String {
    let mut parts = vec![];
    if let Some(lr) = r.learning_rate {
        parts.push(format!("lr={lr:e}"));
    }
    if let Some(e) = r.epochs {
        parts.push(format!("epochs={e}"));
    }
    if let Some(e) = r.continual_epochs.filter(|c| Some(*c) != r.epochs) {
        parts.push(format!("continual_epochs={e}"));
    }
    parts.join(",")
}

/// A resolved configuration written before `[variant.training]` existed, rewritten to it:
/// its variants' own `momentum`, `negatives` and `continual_negatives` move to
/// `training.contrastive`, `selection` and `forget` to `training.memory`. Results folders made
/// then still compare equal to the same experiment now.
pub fn migrate_variant_overrides(resolved: &mut toml::Table) {
    let Some(toml::Value::Array(variants)) = resolved.get_mut("variant") else {
        return;
    };
    for v in variants.iter_mut().filter_map(toml::Value::as_table_mut) {
        for (section, keys) in [
            (
                "contrastive",
                &["momentum", "negatives", "continual_negatives"][..],
            ),
            ("memory", &["selection", "forget"][..]),
        ] {
            for key in keys {
                if let Some(value) = v.remove(*key) {
                    let training = v
                        .entry("training")
                        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
                    if let Some(t) = training.as_table_mut() {
                        let part = t
                            .entry(section)
                            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
                        if let Some(part) = part.as_table_mut() {
                            part.insert((*key).to_string(), value);
                        }
                    }
                }
            }
        }
    }
}

/// `over` merged into `base`, table by table; any other value of `over` replaces `base`'s.
fn merge(base: &mut toml::Table, over: &toml::Table) {
    for (key, value) in over {
        match (base.get_mut(key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            _ => {
                base.insert(key.clone(), value.clone());
            }
        }
    }
}

impl Variant {
    /// `base` with this variant's `[variant.training]` merged over it, then a sweep's grid
    /// point.
    pub fn training(&self, base: &TrainingConfig) -> std::result::Result<TrainingConfig, String> {
        let mut t = match &self.training {
            None => base.clone(),
            Some(over) => {
                let mut table = toml::Table::try_from(base).expect("training settings serialise");
                merge(&mut table, over);
                table
                    .try_into()
                    .map_err(|e: toml::de::Error| format!("[variant.training]: {}", e.message()))?
            }
        };
        self.recipe.apply(self.objective, &mut t);
        Ok(t)
    }

    /// The variant without its overrides (they live in the effective training settings).
    pub fn without_overrides(&self) -> Variant {
        Variant {
            training: None,
            recipe: Recipe::default(),
            ..self.clone()
        }
    }

    /// The name the experiment file gives this variant (a sweep's cell appends its grid point).
    pub fn file_name(&self) -> &str {
        if self.recipe.is_empty() {
            return &self.name;
        }
        let point = format!(" {}", recipe_label(&self.recipe));
        self.name.strip_suffix(point.as_str()).unwrap_or(&self.name)
    }

    /// This variant as its first step sees it: the parts that start later at their defaults
    /// ([`Strategy::first_step`]).
    pub fn first_step(&self) -> Variant {
        let s = self.strategy().first_step();
        Variant {
            memory: s.memory,
            distillation: s.distillation,
            prompt: s.prompt,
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
            prompt: self.prompt,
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
    /// The transfer matrix: every cell trains one step on one environment alone (each in
    /// turn) and is tested on all of them; an untrained network's row comes with it.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub transfer: bool,
    pub training: TrainingConfig,
    /// The recipe of each backbone (chosen by its sweep), over `[training]`.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub recipe: BTreeMap<String, Recipe>,
    /// Backbones that train only when named with `--backbone` (slow on a CPU); their finished
    /// cells are reported like the others'.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub optional_backbones: Vec<String>,
    /// A sweep: every variant trains at every grid point, scored on the validation split only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sweep: Option<Sweep>,
    /// The benchmark's calibration: cells scored on the validation split, and per environment
    /// the frozen network, the trained one, the next step's loss, the near / far split and
    /// the recall with BatchNorm re-estimated ([`super::calibration`]).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub calibration: bool,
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
        migrate_variant_overrides(&mut table);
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

    /// Every backbone the experiment knows: the default ones, then the optional ones.
    pub fn all_backbones(&self) -> Vec<String> {
        self.backbones
            .iter()
            .chain(&self.optional_backbones)
            .cloned()
            .collect()
    }

    /// The variants cells are made of: a sweep's variants at every grid point, otherwise the
    /// file's.
    pub fn cell_variants(&self) -> Vec<Variant> {
        let Some(sweep) = &self.sweep else {
            return self.variants.clone();
        };
        self.variants
            .iter()
            .flat_map(|v| {
                sweep.grid().into_iter().map(move |r| Variant {
                    name: format!("{} {}", v.name, recipe_label(&r)),
                    recipe: r,
                    ..v.clone()
                })
            })
            .collect()
    }

    /// A variant's training settings on `backbone`, each layer replacing the keys it names:
    /// `[training]`, the backbone's recipe (then its objective's recipe there), the variant's
    /// `[variant.training]`, and a sweep's grid point. Validated when the file is loaded, so
    /// it cannot fail on a loaded experiment.
    pub fn training_for(&self, variant: &Variant, backbone: &str) -> TrainingConfig {
        self.try_training_for(variant, backbone)
            .expect("validated when the experiment was loaded")
    }

    fn try_training_for(
        &self,
        variant: &Variant,
        backbone: &str,
    ) -> std::result::Result<TrainingConfig, String> {
        let mut base = self.training.clone();
        if let Some(r) = self.recipe.get(backbone) {
            r.apply(variant.objective, &mut base);
        }
        variant.training(&base)
    }

    /// Cells are scored on the validation split (a sweep, a calibration) instead of the test
    /// sets.
    pub fn scores_validation(&self) -> bool {
        self.sweep.is_some() || self.calibration
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.protocol.is_some() == self.preset.is_some() {
            return Err("name exactly one of `protocol` and `preset`".into());
        }
        if self.variants.is_empty() || self.backbones.is_empty() || self.seeds.is_empty() {
            return Err("at least one [[variant]], one backbone and one seed are needed".into());
        }
        for b in self.all_backbones() {
            crate::model::backbone(&b).map_err(|e| e.to_string())?;
        }
        let all = self.all_backbones();
        if let Some(b) = all.iter().enumerate().find(|(i, b)| all[..*i].contains(b)) {
            return Err(format!("backbone `{}` is listed twice", b.1));
        }
        if let Some(b) = self.recipe.keys().find(|b| !all.contains(b)) {
            return Err(format!(
                "[recipe.{b}]: not one of the experiment's backbones"
            ));
        }
        for (b, r) in &self.recipe {
            r.validate_objectives()
                .map_err(|m| format!("[recipe.{b}]: {m}"))?;
        }
        if let Some(sweep) = &self.sweep {
            if sweep.learning_rate.is_empty() || sweep.epochs.is_empty() {
                return Err(
                    "[sweep]: `learning_rate` and `epochs` each need at least one value".into(),
                );
            }
            if sweep.epochs.contains(&0) {
                return Err("[sweep]: `epochs` must be at least 1".into());
            }
            if !self.recipe.is_empty() {
                return Err("[sweep] chooses the recipe: a sweep has no [recipe.*] tables".into());
            }
            if self.transfer || self.steps.is_some() {
                return Err("[sweep] runs the whole protocol: no `transfer` or `steps`".into());
            }
        }
        if self.calibration {
            if self.sweep.is_some() {
                return Err(
                    "`calibration` measures a recipe; a [sweep] chooses one: not both".into(),
                );
            }
            if self.transfer || self.steps.is_some() {
                return Err(
                    "`calibration` follows every step of the protocol: no `transfer` or `steps`"
                        .into(),
                );
            }
            if let Some(v) = self.variants.iter().find(|v| v.joint) {
                return Err(format!(
                    "variant `{}`: `calibration` needs a step per environment; joint training has one",
                    v.name
                ));
            }
        }
        let mut names = std::collections::HashSet::new();
        for v in &self.variants {
            if !names.insert(&v.name) {
                return Err(format!("variant `{}` appears twice", v.name));
            }
            v.strategy()
                .validate()
                .map_err(|m| format!("variant `{}`: {m}", v.name))?;
            if v.prompt != Prompting::None {
                for b in self.all_backbones() {
                    let entry = crate::model::backbone(&b).map_err(|e| e.to_string())?;
                    if (entry.build)(&burn::tensor::Device::flex())
                        .prompt_width()
                        .is_none()
                    {
                        return Err(format!(
                            "variant `{}`: prompt = {:?} needs the backbone's input seam, and `{b}` registers none",
                            v.name, v.prompt
                        ));
                    }
                }
            }
            let shapes_memory = v
                .training
                .as_ref()
                .and_then(|t| t.get("memory"))
                .and_then(|m| m.as_table())
                .is_some_and(|m| m.contains_key("selection") || m.contains_key("forget"));
            if shapes_memory && v.memory == crate::learn::strategy::Memory::None {
                return Err(format!(
                    "variant `{}`: [variant.training.memory] `selection` and `forget` shape the memory; the variant has memory = \"none\"",
                    v.name
                ));
            }
            if v.joint && self.steps.is_some() {
                return Err(format!(
                    "variant `{}`: joint training has one step; `steps` does not apply",
                    v.name
                ));
            }
            if v.joint && self.transfer {
                return Err(format!(
                    "variant `{}`: joint training sees every environment; `transfer` trains on one at a time",
                    v.name
                ));
            }
            for b in &all {
                self.try_training_for(v, b)
                    .and_then(|t| t.validate())
                    .map_err(|m| format!("variant `{}`: {m}", v.name))?;
            }
        }
        if self.steps == Some(0) {
            return Err("`steps` must be at least 1".into());
        }
        if self.transfer && self.steps.is_some() {
            return Err(
                "`transfer` trains one step per environment; `steps` does not apply".into(),
            );
        }
        self.training.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::config::Negatives;

    #[test]
    fn variant_overrides_replace_only_their_keys() {
        let base: TrainingConfig = toml::from_str(
            "epochs = 1\n[optimizer]\nkind = \"adam\"\nlearning_rate = 1e-3\nweight_decay = 0.0",
        )
        .unwrap();
        let v: Variant = toml::from_str(
            "name = \"m\"\nobjective = \"contrastive\"\n[training.contrastive]\nmomentum = 0.9\ncontinual_negatives = 100",
        )
        .unwrap();
        let t = v.training(&base).unwrap();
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
        // A key [training] does not have is refused, named.
        let bad: Variant =
            toml::from_str("name = \"m\"\n[training.contrastive]\nmomentun = 0.9").unwrap();
        let e = bad.training(&base).unwrap_err();
        assert!(e.contains("momentun"), "{e}");
    }

    const TWO_OBJECTIVES: &str = r#"
name = "x"
preset = "smoke"
backbones = ["pointnetvlad-small", "minkloc3d-small"]
[training]
epochs = 4
[training.optimizer]
kind = "adam"
learning_rate = 1e-3
weight_decay = 0.0
[recipe.minkloc3d-small]
learning_rate = 1e-3
epochs = 8
continual_epochs = 8
[recipe.minkloc3d-small.contrastive]
learning_rate = 3e-5
[[variant]]
name = "a"
objective = "triplet"
[[variant]]
name = "b"
objective = "contrastive"
"#;

    #[test]
    fn an_objectives_recipe_applies_to_its_variants_only_over_the_backbones() {
        let e: Experiment = toml::from_str(TWO_OBJECTIVES).unwrap();
        e.validate().unwrap();
        let (a, b) = (&e.variants[0], &e.variants[1]);
        let lr = |v, backbone| e.training_for(v, backbone).optimizer.learning_rate;
        assert_eq!(lr(a, "minkloc3d-small"), 1e-3);
        assert_eq!(lr(b, "minkloc3d-small"), 3e-5);
        // The objective's recipe keeps the backbone's epochs.
        let t = e.training_for(b, "minkloc3d-small");
        assert_eq!((t.epochs, t.continual_epochs), (8, Some(8)));
        // Another backbone is untouched.
        assert_eq!(lr(b, "pointnetvlad-small"), 1e-3);
        assert_eq!(e.training_for(b, "pointnetvlad-small").epochs, 4);
        // A sweep's grid point still wins over both.
        let mut swept = b.clone();
        swept.recipe.learning_rate = Some(1e-4);
        assert_eq!(
            e.training_for(&swept, "minkloc3d-small")
                .optimizer
                .learning_rate,
            1e-4
        );
    }

    #[test]
    fn an_objectives_recipe_is_learning_rate_and_epochs_only() {
        let nested = TWO_OBJECTIVES.replace(
            "[[variant]]\nname = \"a\"",
            "[recipe.minkloc3d-small.contrastive.triplet]\nepochs = 2\n[[variant]]\nname = \"a\"",
        );
        let e: Experiment = toml::from_str(&nested).unwrap();
        let err = e.validate().unwrap_err();
        assert!(
            err.starts_with("[recipe.minkloc3d-small]: `contrastive`"),
            "{err}"
        );
        let unknown = TWO_OBJECTIVES.replace(
            "[recipe.minkloc3d-small.contrastive]",
            "[recipe.minkloc3d-small.joint]",
        );
        let err = toml::from_str::<Experiment>(&unknown).unwrap_err();
        assert!(err.message().contains("unknown field `joint`"), "{err}");
    }

    #[test]
    fn a_sweeps_cells_keep_their_variants_file_name() {
        let mut e: Experiment = toml::from_str(TWO_OBJECTIVES).unwrap();
        e.recipe.clear();
        e.sweep = Some(Sweep {
            learning_rate: vec![1e-4, 1e-3],
            epochs: vec![4],
        });
        e.validate().unwrap();
        let cells = e.cell_variants();
        let names: Vec<(&str, &str)> = cells
            .iter()
            .map(|v| (v.name.as_str(), v.file_name()))
            .collect();
        assert_eq!(
            names,
            [
                ("a lr=1e-4,epochs=4", "a"),
                ("a lr=1e-3,epochs=4", "a"),
                ("b lr=1e-4,epochs=4", "b"),
                ("b lr=1e-3,epochs=4", "b"),
            ]
        );
        assert_eq!(e.variants[0].file_name(), "a");
    }
}
