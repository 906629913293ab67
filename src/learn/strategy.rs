//! What a continual learner is composed of, as an experiment variant declares it: an
//! objective, an optional projector, a memory and a distillation term. Each part is chosen
//! independently; [`Strategy::validate`] refuses the combinations that cannot mean anything.

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Objective {
    /// Batch-hard triplet loss on descriptors (fine-tuning, InCloud).
    #[default]
    Triplet,
    /// Asymmetric contrastive loss against a momentum encoder's feature pool (CCL).
    Contrastive,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Memory {
    #[default]
    None,
    /// InCloud: the memory's clouds are mixed into the step's training set.
    Replay,
    /// CCL: every current batch is accompanied by a batch of memory pairs.
    Review,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Distillation {
    #[default]
    None,
    /// InCloud: angles of every triple of the batch's descriptors, old model vs new.
    StructureAware,
    /// CCL: the similarity distribution of the memory clouds, old model vs new.
    Distribution,
}

/// LifelongPR's prompt at the backbone's input seam: from the second step on, trained with
/// the backbone (one stage), before it with the backbone frozen and then the backbone with the
/// prompt frozen (two stages), or alone.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Prompting {
    #[default]
    None,
    OneStage,
    TwoStage,
    PromptOnly,
}

/// The parts of a continual learner.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Strategy {
    pub objective: Objective,
    /// Train a projection head and compute the contrastive / KD losses on its output.
    pub projector: bool,
    pub memory: Memory,
    pub distillation: Distillation,
    /// Train once on every environment together (the upper bound), instead of step by step.
    pub joint: bool,
    pub prompt: Prompting,
}

impl Strategy {
    /// The parts that act in a first step. Memory, distillation and prompt start at the second:
    /// there is nothing to remember yet, no teacher, and the prompt is added then. Strategies
    /// equal here train the same first step, to the last bit.
    pub fn first_step(self) -> Strategy {
        Strategy {
            memory: Memory::None,
            distillation: Distillation::None,
            prompt: Prompting::None,
            ..self
        }
    }

    /// Refuses contradictory settings, naming the key.
    pub fn validate(&self) -> Result<(), String> {
        if self.distillation == Distillation::Distribution && self.memory == Memory::None {
            return Err(
                "distillation = \"distribution\" distils on the memory's clouds; it needs memory = \"review\" or \"replay\""
                    .into(),
            );
        }
        if self.joint && self.prompt != Prompting::None {
            return Err(
                "joint = true has one step; a prompt starts at the second (set prompt = \"none\")"
                    .into(),
            );
        }
        if self.joint && (self.memory != Memory::None || self.distillation != Distillation::None) {
            return Err(
                "joint = true trains on every environment at once, with no memory and no teacher; \
                 set memory = \"none\" and distillation = \"none\""
                    .into(),
            );
        }
        if self.projector
            && self.objective == Objective::Triplet
            && self.distillation != Distillation::Distribution
        {
            return Err(
                "projector = true with objective = \"triplet\": nothing would train the head \
                 (the triplet loss uses the descriptor); use objective = \"contrastive\" or distillation = \"distribution\""
                    .into(),
            );
        }
        Ok(())
    }
}

/// The methods of the comparison, by name (for `ccl bench --method`). LifelongPR's memory
/// policies are not a strategy's but the memory's (`[training.memory]`).
pub const METHODS: &[(&str, Strategy)] = &[
    (
        "fine-tuning",
        Strategy {
            objective: Objective::Triplet,
            projector: false,
            memory: Memory::None,
            distillation: Distillation::None,
            joint: false,
            prompt: Prompting::None,
        },
    ),
    (
        "incloud",
        Strategy {
            objective: Objective::Triplet,
            projector: false,
            memory: Memory::Replay,
            distillation: Distillation::StructureAware,
            joint: false,
            prompt: Prompting::None,
        },
    ),
    (
        "ccl",
        Strategy {
            objective: Objective::Contrastive,
            projector: true,
            memory: Memory::Review,
            distillation: Distillation::Distribution,
            joint: false,
            prompt: Prompting::None,
        },
    ),
    (
        "lifelongpr",
        Strategy {
            objective: Objective::Triplet,
            projector: false,
            memory: Memory::Review,
            distillation: Distillation::StructureAware,
            joint: false,
            prompt: Prompting::TwoStage,
        },
    ),
];

/// A method of [`METHODS`] by name; the error lists them.
pub fn method(name: &str) -> Result<Strategy, String> {
    METHODS
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, s)| *s)
        .ok_or_else(|| {
            format!(
                "unknown method `{name}` (known: {})",
                METHODS
                    .iter()
                    .map(|(n, _)| *n)
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })
}
