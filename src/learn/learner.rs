//! The continual learner: one model carried through the environments of a protocol, trained
//! at each step by the parts its [`Strategy`] names. With every part switched on this is CCL
//! (Sec. III of the paper):
//!
//! - **asymmetric contrastive learning**: queries [A; P] through the trained encoder, keys
//!   [P; A] through a momentum copy of it, negatives from a pool of past keys
//!   ([`super::pool`], [`super::contrastive`], [`super::momentum`]);
//! - **memory review**: beside each batch of the new environment, a batch of remembered pairs
//!   from the old ones, all mutual negatives ([`super::memory`], [`super::dataset`]);
//! - **distribution KD**: on the memory clouds, the similarity distribution of a frozen teacher
//!   (the model as the previous step left it) is distilled into the student
//!   ([`super::distill`]).
//!
//! Switched to the triplet objective with replay and structure-aware KD it is InCloud; with
//! nothing but the triplet objective it is fine-tuning. Each loss term is one file of
//! [`super::loss`]; this file owns the loop around them.

use super::config::TrainingConfig;
use super::dataset::TrainingSet;
use super::input::{prepare_in_background, PreparedBatch};
use super::loss::{self, StepStart};
use super::pairs::{epoch_batches, with_memory};
use super::step::{BatchForward, StepState};
use super::strategy::{Distillation, Memory, Prompting, Strategy};
use crate::error::{Error, Result};
use crate::model::encoder::Encoder;
use crate::model::input::to_tensor;
use crate::model::prompt::Prompt;
use crate::model::Network;
use crate::model::{Backbone, BackboneEntry};
use crate::profile;
use crate::rng::stream;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use indicatif::{ProgressBar, ProgressStyle};
use rand::RngCore;
use std::time::Instant;

/// What a step of training did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TrainLog {
    /// Total loss of every batch, in order.
    pub losses: Vec<f64>,
    /// Distillation term (before λ) of every batch that had one.
    pub distillation: Vec<f64>,
    /// Clouds through the trained encoder (current and memory alike).
    pub clouds: usize,
    /// Of those, clouds of the step's own environment.
    pub current_clouds: usize,
    pub seconds: f64,
    /// Wall time of every batch (forward, backward, optimiser step), in order.
    pub batch_seconds: Vec<f64>,
}

impl TrainLog {
    pub fn clouds_per_second(&self) -> f64 {
        self.clouds as f64 / self.seconds.max(1e-9)
    }
}

/// Initialises a backbone from its registry entry on `device`, with a seeded initialisation.
pub fn init_backbone(entry: &BackboneEntry, device: &Device, seed: u64) -> Backbone {
    device.seed(seed);
    (entry.build)(device)
}

pub struct ContinualLearner {
    pub strategy: Strategy,
    pub config: TrainingConfig,
    /// Points per cloud the backbone is fed.
    pub points: usize,
    /// The autodiff device the student trains on.
    pub device: Device,
    /// The trained model.
    pub student: Encoder,
}

/// Which parameters a stage updates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Part {
    /// Everything the student holds.
    All,
    /// The prompt alone, the backbone (and head) frozen.
    Prompt,
    /// The backbone and head, the prompt frozen.
    Backbone,
}

impl Part {
    fn label(self) -> &'static str {
        match self {
            Part::All => "",
            Part::Prompt => "prompt ",
            Part::Backbone => "backbone ",
        }
    }
}

/// Part of a step's training: what it updates, for how long, at what rate.
struct Stage {
    part: Part,
    epochs: usize,
    learning_rate: f64,
    /// Distinguishes the random streams of a step's second stage from its first.
    salt: Option<u64>,
}

impl Stage {
    /// The random stream of `kind` at `epoch` of `step`: the one-stage streams unchanged.
    fn path(&self, step: usize, epoch: usize, kind: u64) -> Vec<u64> {
        let mut p = vec![step as u64, epoch as u64, kind];
        p.extend(self.salt);
        p
    }
}

/// The loss of one batch and its parts.
struct BatchLoss {
    total: Tensor<1>,
    distillation: Option<f64>,
}

impl ContinualLearner {
    pub fn new(
        student: Encoder,
        strategy: Strategy,
        config: TrainingConfig,
        points: usize,
        device: &Device,
    ) -> ContinualLearner {
        ContinualLearner {
            strategy,
            config,
            points,
            device: device.clone(),
            student,
        }
    }

    /// The plain device the teacher and key encoder run on.
    fn plain(&self) -> Device {
        self.device.clone().without_autodiff()
    }

    /// The epochs of a stage of step `step` as batches of sample indices.
    fn plan(
        &self,
        set: &TrainingSet,
        step: usize,
        seed: u64,
        stage: &Stage,
    ) -> Vec<Vec<Vec<usize>>> {
        let cfg = &self.config;
        (0..stage.epochs)
            .map(|e| {
                let rng = &mut stream(seed, &stage.path(step, e, 1));
                match self.strategy.memory {
                    Memory::Review => with_memory(
                        epoch_batches(&set.tuples, set.current, cfg.pairs_per_batch, rng),
                        &set.memory_pairs,
                        cfg.memory_pairs_per_batch(),
                        rng,
                    ),
                    Memory::Replay | Memory::None => {
                        epoch_batches(&set.tuples, set.len(), cfg.pairs_per_batch, rng)
                    }
                }
            })
            .collect()
    }

    /// Teacher, key encoder and pool at the start of step `step`.
    pub fn begin(&self, set: &TrainingSet, step: usize, seed: u64) -> StepState {
        let s = &self.strategy;
        let plain = self.plain();
        let teacher =
            (step > 0 && s.distillation != Distillation::None).then(|| self.student.valid());
        let (key, pool) = loss::objective(s.objective).begin(&StepStart {
            student: &self.student,
            set,
            step,
            seed,
            points: self.points,
            plain: &plain,
        });
        StepState {
            teacher,
            key,
            pool,
            memory_ratio: set.memory_len() as f64 / set.current.max(1) as f64,
            draws: stream(seed, &[step as u64, 3]),
        }
    }

    /// Trains the student for continual step `step` on `set`.
    pub fn train_step(
        &mut self,
        set: &TrainingSet,
        step: usize,
        seed: u64,
        progress: bool,
    ) -> Result<TrainLog> {
        // The teacher is the model as the last step left it: the step's new prompt comes after.
        let mut state = self.begin(set, step, seed);
        if self.add_prompt(step, seed)? {
            if let Some(key) = &mut state.key {
                key.prompt = self.student.prompt.as_ref().map(|p| p.valid());
            }
        }
        self.train_with(&mut state, set, step, seed, progress)
    }

    /// Gives the student its prompt at the first step that has one; whether it did.
    fn add_prompt(&mut self, step: usize, seed: u64) -> Result<bool> {
        if step == 0 || self.strategy.prompt == Prompting::None || self.student.prompt.is_some() {
            return Ok(false);
        }
        let width = self.student.backbone.prompt_width().ok_or_else(|| {
            Error::Invalid(
                "this backbone registers no input seam for a prompt; use prompt = \"none\"".into(),
            )
        })?;
        self.device.seed(stream(seed, &[step as u64, 7]).next_u64());
        self.student.prompt =
            Some(Prompt::new(width, &self.device).with_dropout(self.config.prompt.dropout()));
        Ok(true)
    }

    /// What step `step` trains, in order.
    fn stages(&self, step: usize) -> Vec<Stage> {
        let cfg = &self.config;
        let backbone_rate = cfg.base_learning_rate(step);
        let whole = |part| Stage {
            part,
            epochs: cfg.epochs(step),
            learning_rate: backbone_rate,
            salt: None,
        };
        let prompt = Stage {
            part: Part::Prompt,
            epochs: cfg.prompt.epochs.unwrap_or(cfg.epochs(step)),
            learning_rate: backbone_rate * cfg.prompt.learning_rate_factor(),
            salt: Some(1),
        };
        match (step, self.strategy.prompt) {
            (0, _) | (_, Prompting::None) | (_, Prompting::OneStage) => vec![whole(Part::All)],
            (_, Prompting::TwoStage) => vec![prompt, whole(Part::Backbone)],
            (_, Prompting::PromptOnly) => vec![prompt],
        }
    }

    /// [`ContinualLearner::train_step`] with the step's state made by [`ContinualLearner::begin`].
    pub fn train_with(
        &mut self,
        state: &mut StepState,
        set: &TrainingSet,
        step: usize,
        seed: u64,
        progress: bool,
    ) -> Result<TrainLog> {
        let mut log = TrainLog::default();
        for stage in self.stages(step) {
            self.train_stage(state, set, step, seed, &stage, progress, &mut log)?;
        }
        Ok(log)
    }

    /// One stage of a step: its epochs, with a fresh optimiser, updating only `stage.part`.
    #[allow(clippy::too_many_arguments)]
    fn train_stage(
        &mut self,
        state: &mut StepState,
        set: &TrainingSet,
        step: usize,
        seed: u64,
        stage: &Stage,
        progress: bool,
        log: &mut TrainLog,
    ) -> Result<()> {
        let plan = self.plan(set, step, seed, stage);
        let total: usize = plan.iter().map(Vec::len).sum();
        if total == 0 {
            return Err(Error::Invalid(format!(
                "environment `{}`: no training pairs (no scan has a positive within the threshold, or fewer than {} pairs)",
                set.name, self.config.pairs_per_batch
            )));
        }
        let epochs = plan.len();
        if self.student.prompt.is_some() {
            // The prompt's dropout draws from the backend's generator (one per process): seeded
            // per stage, so a resumed run draws what an uninterrupted one does.
            self.device
                .seed(stream(seed, &stage.path(step, 0, 8)).next_u64());
        }
        let mut optim = self.config.optimizer.build();
        let mut student = self.stage_model(stage.part);
        let bar = progress_bar(total, &set.name, progress);
        let start = Instant::now();
        let clouds_before = log.clouds;
        for (epoch, batches) in plan.into_iter().enumerate() {
            let lr = self.config.schedule.at(stage.learning_rate, epoch, epochs);
            let kd_weight = self.kd_weight(state, epoch, epochs);
            let rx = prepare_in_background(
                set.clouds.clone(),
                batches,
                self.points,
                self.config.augment,
                stream(seed, &stage.path(step, epoch, 2)).next_u64(),
            );
            for (b, batch) in rx.into_iter().enumerate() {
                let batch_start = Instant::now();
                let [forward, backward, optimiser] = profile::TRAINING;
                let loss = profile::phase(forward, || {
                    self.batch_loss(&student, state, set, step, &batch, kd_weight)
                });
                let value = loss.total.clone().into_scalar::<f32>() as f64;
                if !value.is_finite() {
                    bar.abandon();
                    return Err(Error::Invalid(format!(
                        "environment `{}`: the loss became {value} at epoch {}, batch {} (learning rate {lr}); \
                         training stopped, the last finished step's checkpoint is kept",
                        set.name,
                        epoch + 1,
                        b + 1
                    )));
                }
                let grads = profile::phase(backward, || {
                    GradientsParams::from_grads(loss.total.backward(), &student)
                });
                student = profile::phase(optimiser, || optim.step(lr, student, grads));
                log.batch_seconds.push(batch_start.elapsed().as_secs_f64());
                log.losses.push(value);
                log.distillation.extend(loss.distillation);
                log.clouds += batch.clouds.len();
                log.current_clouds += batch.indices.iter().filter(|&&i| i < set.current).count();
                bar.inc(1);
                bar.set_message(format!(
                    "{}epoch {}/{epochs} loss {value:.4} {:.1} clouds/s",
                    stage.part.label(),
                    epoch + 1,
                    (log.clouds - clouds_before) as f64 / start.elapsed().as_secs_f64().max(1e-9)
                ));
            }
        }
        bar.finish_and_clear();
        log.seconds += start.elapsed().as_secs_f64();
        self.student = self.after_stage(stage.part, student);
        Ok(())
    }

    /// The student as a stage trains it: the parts it does not train frozen (no gradient,
    /// BatchNorm on its running statistics, no dropout), still passing gradients through.
    fn stage_model(&self, part: Part) -> Encoder {
        let s = self.student.clone();
        match part {
            Part::All => s,
            Part::Prompt => Encoder {
                backbone: s.backbone.freeze(),
                head: s.head.map(Module::freeze),
                prompt: s.prompt,
            },
            Part::Backbone => Encoder {
                prompt: s.prompt.map(Module::freeze),
                ..s
            },
        }
    }

    /// The student after a stage: what it trained, and the frozen parts as they were.
    fn after_stage(&self, part: Part, trained: Encoder) -> Encoder {
        match part {
            Part::All => trained,
            Part::Prompt => Encoder {
                prompt: trained.prompt,
                ..self.student.clone()
            },
            Part::Backbone => Encoder {
                prompt: self.student.prompt.clone(),
                ..trained
            },
        }
    }

    /// λ at `epoch` of `epochs`.
    fn kd_weight(&self, state: &StepState, epoch: usize, epochs: usize) -> f64 {
        loss::distillation(self.strategy.distillation).map_or(0.0, |term| {
            term.weight(&self.config.distillation, state.memory_ratio, epoch, epochs)
        })
    }

    /// The objective plus λ times the distillation term, for one batch `[A; P]`.
    fn batch_loss(
        &self,
        student: &Encoder,
        state: &mut StepState,
        set: &TrainingSet,
        step: usize,
        batch: &PreparedBatch,
        kd_weight: f64,
    ) -> BatchLoss {
        let x = to_tensor(&batch.clouds, self.points, &self.device); // [2B, N, 3]
        let clouds = x.clone().without_autodiff();
        let (descriptors, projections) = student.forward(x); // [2B, 256], [2B, D]
        let forward = BatchForward {
            set,
            indices: &batch.indices,
            step,
            student,
            config: &self.config,
            device: &self.device,
            clouds,
            descriptors,
            projections,
        };
        let mut total = loss::objective(self.strategy.objective).loss(&forward, state);
        let mut distillation = None;
        let kd = loss::distillation(self.strategy.distillation);
        if let (Some(teacher), Some(kd)) = (&state.teacher, kd) {
            if let Some(term) = kd.term(&forward, teacher, self.strategy.memory) {
                distillation = Some(term.clone().into_scalar::<f32>() as f64);
                total = total + term * kd_weight;
            }
        }
        BatchLoss {
            total,
            distillation,
        }
    }
}

fn progress_bar(total: usize, prefix: &str, show: bool) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>12} [{bar:25}] {pos}/{len} batches {msg} ETA {eta}")
            .unwrap()
            .progress_chars("=> "),
    );
    bar.set_prefix(prefix.to_string());
    bar
}
