//! `ccl bench`: inference and training throughput of a backbone on a backend, and the process's
//! peak memory. Speed is measured here, never asserted in tests.

use crate::backend::BackendKind;
use crate::error::Result;
use crate::learn::config::{OptimizerConfig, OptimizerKind};
use crate::learn::trainer::init_backbone;
use crate::learn::triplet::batch_hard_triplet;
use crate::model::backbone;
use crate::sim::rng::stream;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Tensor, TensorData};
use rand::Rng;
use serde::Serialize;
use std::time::Instant;

#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    pub backbone: String,
    pub backend: String,
    pub batch: usize,
    pub points: usize,
    pub infer_clouds_per_s: f64,
    pub train_clouds_per_s: f64,
    pub peak_rss_mb: f64,
}

/// Peak resident set size of this process (Linux `VmHWM`), in MiB.
pub fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| {
                l.split_whitespace()
                    .nth(1)
                    .and_then(|v| v.parse::<f64>().ok())
            })
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// Times `iterations` inference batches and training steps (after one warm-up of each).
pub fn bench(
    name: &str,
    backend: BackendKind,
    batch: usize,
    iterations: usize,
) -> Result<BenchReport> {
    let entry = backbone(name)?;
    let device = backend.device()?;
    let train_device = device.clone().autodiff();
    let points = entry.points;
    let mut rng = stream(7, &[1]);
    let data: Vec<f32> = (0..batch * points * 3)
        .map(|_| rng.gen_range(-1.0..1.0))
        .collect();
    let clouds =
        |dev| Tensor::<3>::from_data(TensorData::new(data.clone(), [batch, points, 3]), dev);

    let mut model = init_backbone(entry, &train_device, 1);
    let eval_model = model.valid();
    let infer = |n: usize| {
        let start = Instant::now();
        for _ in 0..n {
            let out = eval_model.forward(clouds(&device));
            let _ = out.into_data();
        }
        start.elapsed().as_secs_f64()
    };
    infer(1);
    let infer_s = infer(iterations);

    // Pairs (i, i + B/2) are positives, everything else negative.
    let half = batch / 2;
    let positive: Vec<bool> = (0..batch * batch)
        .map(|k| {
            let (i, j) = (k / batch, k % batch);
            i != j && (i % half.max(1)) == (j % half.max(1))
        })
        .collect();
    let negative: Vec<bool> = (0..batch * batch)
        .map(|k| !positive[k] && k / batch != k % batch)
        .collect();
    let mut optim = OptimizerConfig {
        kind: OptimizerKind::Adam,
        learning_rate: 1e-3,
        continual_learning_rate: None,
        weight_decay: 1e-3,
        momentum: 0.0,
    }
    .build();
    let mut train = |n: usize| {
        let start = Instant::now();
        for _ in 0..n {
            let (loss, _) = batch_hard_triplet(
                model.forward(clouds(&train_device)),
                &positive,
                &negative,
                0.2,
                false,
            );
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            model = optim.step(1e-3, model.clone(), grads);
        }
        let _ = train_device.sync();
        start.elapsed().as_secs_f64()
    };
    train(1);
    let train_s = train(iterations);
    Ok(BenchReport {
        backbone: name.to_string(),
        backend: backend.name().to_string(),
        batch,
        points,
        infer_clouds_per_s: (batch * iterations) as f64 / infer_s,
        train_clouds_per_s: (batch * iterations) as f64 / train_s,
        peak_rss_mb: peak_rss_mb(),
    })
}
