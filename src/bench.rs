//! `ccl bench`: inference and training throughput of a backbone on a backend, and the process's
//! peak memory. Speed is measured here, never asserted in tests.
//!
//! Every timed batch is timed on its own too, and the median batch's rate is reported beside
//! the mean: on a virtual machine a batch that first touches fresh memory can stall while the
//! kernel zeroes pages for it, so a mean over a few batches says as much about the host as
//! about the code (docs/speed.md).
//!
//! The work is counted too: the multiply-adds of every product ccl's operations run, from
//! their shapes and kernel maps ([`profile::product`]), per phase, against the machine's own
//! matrix-product rate measured in the same run through the same kernel library, so a rate
//! says how far a phase is from what the machine could do.

use crate::backend::BackendKind;
use crate::data::tuples::Tuples;
use crate::error::Error;
use crate::error::Result;
use crate::learn::config::TrainingConfig;
use crate::learn::dataset::TrainingSet;
use crate::learn::learner::{init_backbone, ContinualLearner};
use crate::learn::strategy::{method, Memory, Strategy};
use crate::model::backbone;
use crate::model::encoder::Encoder;
use crate::model::Network;
use crate::ops::sparse::quantize;
use crate::profile::{self, Profile};
use crate::rng::stream;
use crate::stats::median;
use burn::module::Module;
use burn::tensor::{Tensor, TensorData};
use rand::Rng;
use serde::Serialize;
use std::time::Instant;

#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    /// The machine it ran on ([`machine`]): speed depends on the CPU more than on the code.
    pub machine: String,
    pub backbone: String,
    pub backend: String,
    pub batch: usize,
    pub points: usize,
    pub infer_clouds_per_s: f64,
    /// Clouds per second of the median inference pass.
    pub infer_median_clouds_per_s: f64,
    /// Occupied voxels per cloud, for sparse-convolution backbones (voxels/s = this × clouds/s).
    pub voxels_per_cloud: Option<f64>,
    /// The method the training step ran (`fine-tuning`, `incloud`, `ccl`).
    pub variant: String,
    /// Clouds per second through the trained encoder in a training step (memory clouds
    /// included; key and teacher passes are part of the cost).
    pub train_clouds_per_s: f64,
    /// The same, of the median training batch.
    pub train_median_clouds_per_s: f64,
    /// The slowest training batch's time over the median one's: how much the mean is stalls.
    pub train_slowest_over_median: f64,
    /// Clouds of the new environment per second: the rate at which a step gets through its data.
    pub new_clouds_per_s: f64,
    pub peak_rss_mb: f64,
    /// Whether ccl's fused flex operations ran (BatchNorm + ReLU, the 1×1 and sparse
    /// convolutions, NetVLAD's softmax and weighted sums; `--unfused` turns them off). Files
    /// written before the sparse one name it `fused_norm`.
    pub fused: bool,
    /// The machine's f32 matrix-product rate, GFLOP/s: [`MATMUL_SIDE`]² products through
    /// [`crate::ops::flex_op::gemm`] (the kernels of ccl's fused operations), one block of rows
    /// per thread.
    pub matmul_gflops: f64,
    /// Work and rate of inference, of each phase of the training step and of the whole step.
    pub work: Vec<PhaseWork>,
    /// The products of one inference pass, layer by layer in call order: each layer's
    /// multiply-adds from its actual kernel map (sparse) or shapes (dense).
    pub layers: Vec<profile::Product>,
    /// Where the timed inference passes and training step went, by phase and operation
    /// (`--profile`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub profile: Option<Profile>,
}

/// How much one phase computed and how fast.
#[derive(Clone, Debug, Serialize)]
pub struct PhaseWork {
    pub phase: String,
    /// Multiply-adds per cloud through the encoder, in millions.
    pub mmacs_per_cloud: f64,
    pub ms_per_batch: f64,
    /// Two floating-point operations per multiply-add, per second, in billions.
    pub gflops: f64,
    /// `gflops` as a share of [`BenchReport::matmul_gflops`].
    pub of_matmul: f64,
    /// Whether every product of the phase was counted: the backward is counted where ccl's
    /// fused flex operations run it, so off them its work is missing from the count.
    pub complete: bool,
}

/// The side of the square products that measure the machine's matmul rate.
pub const MATMUL_SIDE: usize = 2048;

/// The machine's f32 matmul rate in GFLOP/s: the median of three [`MATMUL_SIDE`]² products
/// after a warm-up, through the kernel of ccl's fused operations, every rayon thread taking
/// an equal block of the output's rows.
pub fn matmul_gflops() -> f64 {
    use crate::ops::flex_op::{gemm, Matrix};
    use rayon::prelude::*;
    let n = MATMUL_SIDE;
    let a: Vec<f32> = (0..n * n).map(|i| (i % 7) as f32 * 0.1).collect();
    let b: Vec<f32> = (0..n * n).map(|i| (i % 5) as f32 * 0.1).collect();
    let mut c = vec![0.0f32; n * n];
    let rows = n.div_ceil(rayon::current_num_threads());
    let mut once = || {
        let start = Instant::now();
        c.par_chunks_mut(rows * n).enumerate().for_each(|(i, c)| {
            let m = c.len() / n;
            let a = Matrix::row_major(&a[i * rows * n..(i * rows + m) * n], n);
            gemm(a, Matrix::row_major(&b, n), c, (m, n, n), false);
        });
        start.elapsed().as_secs_f64()
    };
    once();
    let times: Vec<f64> = (0..3).map(|_| once()).collect();
    2.0 * (n as f64).powi(3) / median(&times).expect("three products") / 1e9
}

/// Inference's and the training step's work, phase by phase and for the whole step.
fn work(
    measured: &Profile,
    matmul: f64,
    (batch, clouds_per_batch): (usize, f64),
    backward_counted: bool,
) -> Vec<PhaseWork> {
    let row = |phase: &str, (macs, seconds): (f64, f64), clouds: f64, complete: bool| {
        let gflops = 2.0 * macs / seconds.max(f64::MIN_POSITIVE) / 1e9;
        PhaseWork {
            phase: phase.to_string(),
            mmacs_per_cloud: macs / clouds / 1e6,
            ms_per_batch: 1000.0 * seconds,
            gflops,
            of_matmul: gflops / matmul,
            complete,
        }
    };
    let mut out = vec![];
    if let Some(w) = measured.phase_work(profile::INFERENCE) {
        out.push(row(profile::INFERENCE, w, batch as f64, true));
    }
    let mut step = (0.0, 0.0);
    let [_, backward, _] = profile::TRAINING;
    for phase in profile::TRAINING {
        if let Some(w) = measured.phase_work(phase) {
            let complete = backward_counted || phase != backward;
            out.push(row(phase, w, clouds_per_batch, complete));
            step = (step.0 + w.0, step.1 + w.1);
        }
    }
    out.push(row(
        "training step",
        step,
        clouds_per_batch,
        backward_counted,
    ));
    out
}

/// The CPU as `/proc/cpuinfo` names it, the threads rayon runs on, and whether the CPU has
/// AVX-512 (the kernels ccl's products run, chosen at run time, and so ccl's speed against
/// PyTorch, depend on it).
pub fn machine() -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    #[cfg(target_arch = "x86_64")]
    let avx512 = std::is_x86_feature_detected!("avx512f");
    #[cfg(not(target_arch = "x86_64"))]
    let avx512 = false;
    format!(
        "{model}, {} threads, {}",
        rayon::current_num_threads(),
        if avx512 { "AVX-512" } else { "no AVX-512" }
    )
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

/// Training steps run before the timed ones. The process's footprint grows over the first few
/// (every batch's buffers have other sizes), and memory the process touches for the first time
/// is zeroed by the kernel as it faults in: after one warm-up step, minkloc3d-small's next four
/// steps spent some 15 % of their time in those faults (their 1×1 products ran 4–7× slower
/// than in inference); after three, those products run at inference's rate.
const WARM_UP_STEPS: usize = 3;

/// Times `iterations` inference batches and training steps (after warm-up passes and
/// [`WARM_UP_STEPS`] steps).
pub fn bench(
    name: &str,
    backend: BackendKind,
    batch: usize,
    iterations: usize,
    variant: &str,
    profiled: bool,
) -> Result<BenchReport> {
    if iterations == 0 {
        return Err(Error::Invalid(
            "--iterations must be at least 1: nothing would be timed".into(),
        ));
    }
    let entry = backbone(name)?;
    let device = backend.device()?;
    let train_device = device.clone().autodiff();
    let points = entry.points;
    // A batch of its own for every inference pass: passes over one batch share its voxel
    // coordinates and kernel maps.
    let mut rng = stream(7, &[1]);
    let batches: Vec<Vec<Vec<[f32; 3]>>> = (0..iterations + 2)
        .map(|_| (0..batch).map(|_| scene(points, &mut rng)).collect())
        .collect();
    let clouds = |k: usize, dev| {
        let data: Vec<f32> = batches[k].iter().flatten().flatten().copied().collect();
        Tensor::<3>::from_data(TensorData::new(data, [batch, points, 3]), dev)
    };

    let model = init_backbone(entry, &train_device, 1);
    let voxels_per_cloud = match model.voxel() {
        Some(voxel) => {
            let refs: Vec<&[[f32; 3]]> = batches[0].iter().map(Vec::as_slice).collect();
            Some(quantize(&refs, voxel, &device)?.coords().len() as f64 / batch as f64)
        }
        None => None,
    };
    let eval_model = model.valid();
    // The time of each inference pass over the batches `passes`.
    let infer = |passes: std::ops::Range<usize>| -> Vec<f64> {
        passes
            .map(|k| {
                let start = Instant::now();
                profile::phase(profile::INFERENCE, || {
                    let out = eval_model.forward(clouds(k, &device));
                    let _ = out.into_data();
                });
                start.elapsed().as_secs_f64()
            })
            .collect()
    };
    infer(0..1);
    // One more pass alone lists every layer's products.
    profile::enable(true);
    infer(1..2);
    let layers = profile::take().first_batch_products(profile::INFERENCE);
    // The timers stay on in the timed parts: the work per phase needs them, and they cost an
    // atomic load and a lock per operation, microseconds against batches of milliseconds.
    let infer_s = infer(2..iterations + 2);
    let inference = profile::take();
    profile::enable(false);

    // A continual step (step 2, so the teacher and the key pass exist) on a synthetic set:
    // pairs of clouds 1 m apart, 1 km from every other pair, and a memory of such pairs.
    let strategy = method(variant).map_err(Error::Invalid)?;
    let pairs = (batch / 2).max(2);
    let config: TrainingConfig = toml::from_str(&format!(
        "pairs_per_batch = {pairs}\nepochs = 1\naugment = false\n[optimizer]\nkind = \"adam\"\nlearning_rate = 1e-3\nweight_decay = 1e-3\n[contrastive]\nnegatives = {n}\ncontinual_negatives = {n}",
        n = 2 * pairs
    ))
    .expect("bench configuration parses");
    let mut learner = ContinualLearner::new(
        Encoder::new(model, strategy.projector, &train_device),
        strategy,
        config.clone(),
        points,
        &train_device,
    );
    learner.train_step(
        &synthetic_set(pairs * WARM_UP_STEPS, points, config.memory.pairs, strategy),
        1,
        7,
        false,
    )?;
    profile::enable(true);
    let log = learner.train_step(
        &synthetic_set(pairs * iterations, points, config.memory.pairs, strategy),
        1,
        7,
        false,
    );
    profile::enable(false);
    let (log, mut measured) = (log?, profile::take());
    measured.rows.splice(0..0, inference.rows);
    let matmul = matmul_gflops();
    let fused = crate::ops::flex_op::fused();
    let backward_counted = fused && backend == BackendKind::Flex;
    // Both are timed at least once: `iterations` ≥ 1, and a step without batches is an error.
    let median_batch = median(&log.batch_seconds).expect("timed training batches");
    let clouds_per_batch = log.clouds as f64 / log.batch_seconds.len() as f64;
    Ok(BenchReport {
        machine: machine(),
        backbone: name.to_string(),
        backend: backend.name().to_string(),
        batch,
        points,
        infer_clouds_per_s: (batch * iterations) as f64 / infer_s.iter().sum::<f64>(),
        infer_median_clouds_per_s: batch as f64 / median(&infer_s).expect("timed passes"),
        voxels_per_cloud,
        variant: variant.to_string(),
        train_clouds_per_s: log.clouds_per_second(),
        train_median_clouds_per_s: clouds_per_batch / median_batch,
        train_slowest_over_median: log.batch_seconds.iter().copied().fold(0.0, f64::max)
            / median_batch,
        new_clouds_per_s: log.current_clouds as f64 / log.seconds,
        peak_rss_mb: peak_rss_mb(),
        fused,
        matmul_gflops: matmul,
        work: work(
            &measured,
            matmul,
            (batch, clouds_per_batch),
            backward_counted,
        ),
        layers,
        profile: profiled.then_some(measured),
    })
}

/// `pairs` current pairs and a full memory, as one training set of random clouds.
fn synthetic_set(
    pairs: usize,
    points: usize,
    memory_pairs: usize,
    strategy: Strategy,
) -> TrainingSet {
    let memory_pairs = if strategy.memory == Memory::None {
        0
    } else {
        memory_pairs
    };
    let mut rng = stream(7, &[pairs as u64, 2]);
    let mut cloud = || scene(points, &mut rng);
    let part = |n: usize| {
        let positions: Vec<[f64; 2]> = (0..2 * n)
            .map(|i| [(i / 2) as f64 * 1000.0, (i % 2) as f64])
            .collect();
        Tuples::build(&positions, 10.0, 50.0)
    };
    let clouds: Vec<_> = (0..2 * (pairs + memory_pairs)).map(|_| cloud()).collect();
    let current = 2 * pairs;
    TrainingSet {
        name: "bench".into(),
        clouds: std::sync::Arc::new(clouds),
        tuples: Tuples::concat(&[part(pairs), part(memory_pairs)]),
        current,
        memory_pairs: (0..memory_pairs)
            .map(|k| [current + 2 * k, current + 2 * k + 1])
            .collect(),
    }
}

/// A cloud shaped like a normalised LiDAR scan, so sparse backbones see realistic voxel
/// neighbourhoods: 40 % of the points on a ground plane, the rest on six random vertical walls.
pub fn scene(points: usize, rng: &mut impl Rng) -> Vec<[f32; 3]> {
    let walls: Vec<[f32; 4]> = (0..6)
        .map(|_| {
            let angle = rng.gen_range(0.0..std::f32::consts::PI);
            [
                angle.cos(),
                angle.sin(),
                rng.gen_range(-0.8..0.8),
                rng.gen_range(0.2..0.9),
            ]
        })
        .collect();
    (0..points)
        .map(|i| {
            let (u, v) = (rng.gen_range(-1.0f32..1.0), rng.gen_range(-1.0f32..1.0));
            if i % 5 < 2 {
                return [u, v, -0.3];
            }
            // A wall: offset o along its normal (n_x, n_y), half-length h, heights −0.3 … 0.5.
            let [nx, ny, o, h] = walls[i % walls.len()];
            let t = u * h;
            [o * nx - t * ny, o * ny + t * nx, -0.3 + 0.4 * (v + 1.0)]
        })
        .collect()
}
