//! One continual step of fine-tuning: epochs of pair batches through the batch-hard triplet
//! loss, in the spirit of Burn's custom training loop.

use super::config::TrainingConfig;
use super::input::{prepare_in_background, to_tensor};
use super::pairs::{batch_masks, epoch_batches};
use super::triplet::batch_hard_triplet;
use crate::data::environment::ScanSet;
use crate::data::tuples::Tuples;
use crate::error::{Error, Result};
use crate::model::Backbone;
use crate::sim::rng::stream;
use burn::optim::GradientsParams;
use burn::tensor::Device;
use indicatif::{ProgressBar, ProgressStyle};
use std::sync::Arc;
use std::time::Instant;

/// What a step of training did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TrainLog {
    /// Loss of every batch, in order.
    pub losses: Vec<f64>,
    pub clouds: usize,
    pub seconds: f64,
}

impl TrainLog {
    pub fn clouds_per_second(&self) -> f64 {
        self.clouds as f64 / self.seconds.max(1e-9)
    }
}

/// Everything a step of training reads.
pub struct StepData<'a> {
    pub name: &'a str,
    pub set: &'a ScanSet,
    pub tuples: &'a Tuples,
    /// Points fed per cloud.
    pub points: usize,
}

/// Trains `model` (on an autodiff `device`) for continual step `step` on `data`.
pub fn train_step(
    mut model: Backbone,
    device: &Device,
    data: &StepData,
    cfg: &TrainingConfig,
    step: usize,
    seed: u64,
    progress: bool,
) -> Result<(Backbone, TrainLog)> {
    let epochs = cfg.epochs(step);
    let clouds = Arc::new(data.set.clouds.clone());
    let mut optim = cfg.optimizer.build();
    let mut log = TrainLog::default();
    let plan: Vec<Vec<Vec<usize>>> = (0..epochs)
        .map(|e| {
            epoch_batches(
                data.tuples,
                cfg.pairs_per_batch,
                &mut stream(seed, &[step as u64, e as u64, 1]),
            )
        })
        .collect();
    let total: usize = plan.iter().map(Vec::len).sum();
    if total == 0 {
        return Err(Error::Invalid(format!(
            "environment `{}`: no training pairs (no scan has a positive within the threshold, or fewer than {} pairs)",
            data.name, cfg.pairs_per_batch
        )));
    }
    let bar = if progress {
        let b = ProgressBar::new(total as u64);
        b.set_style(
            ProgressStyle::with_template(
                "{prefix:>12} [{bar:25}] {pos}/{len} batches {msg} ETA {eta}",
            )
            .unwrap()
            .progress_chars("=> "),
        );
        b.set_prefix(data.name.to_string());
        b
    } else {
        ProgressBar::hidden()
    };
    let start = Instant::now();
    for (epoch, batches) in plan.into_iter().enumerate() {
        let lr = cfg.learning_rate(step, epoch);
        let rx = prepare_in_background(
            clouds.clone(),
            batches,
            data.points,
            cfg.augment,
            rand::RngCore::next_u64(&mut stream(seed, &[step as u64, epoch as u64, 2])),
        );
        for (b, batch) in rx.into_iter().enumerate() {
            let x = to_tensor(&batch.clouds, data.points, device); // [2B, N, 3]
            let descriptors = model.forward(x); // [2B, 256]
            let (positive, negative) = batch_masks(data.tuples, &batch.indices);
            let (loss, _) =
                batch_hard_triplet(descriptors, &positive, &negative, cfg.margin, cfg.swap);
            let value = loss.clone().into_scalar::<f32>() as f64;
            if !value.is_finite() {
                bar.abandon();
                return Err(Error::Invalid(format!(
                    "environment `{}`: the loss became {value} at epoch {}, batch {} (learning rate {lr}); \
                     training stopped, the last finished step's checkpoint is kept",
                    data.name,
                    epoch + 1,
                    b + 1
                )));
            }
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            model = optim.step(lr, model, grads);
            log.losses.push(value);
            log.clouds += batch.clouds.len();
            bar.inc(1);
            let elapsed = start.elapsed().as_secs_f64();
            bar.set_message(format!(
                "epoch {}/{epochs} loss {value:.4} {:.1} clouds/s",
                epoch + 1,
                log.clouds as f64 / elapsed.max(1e-9)
            ));
        }
    }
    bar.finish_and_clear();
    log.seconds = start.elapsed().as_secs_f64();
    Ok((model, log))
}

/// Initialises a backbone from its registry entry on `device`, with a seeded initialisation.
pub fn init_backbone(entry: &crate::model::BackboneEntry, device: &Device, seed: u64) -> Backbone {
    device.seed(seed);
    (entry.build)(device)
}
