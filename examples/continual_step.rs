//! ccl as a library: the smoke benchmark loaded, a CCL learner built from its parts, one
//! continual step trained, and the recall of the trained model on every environment.
//!
//! `cargo run --release --example continual_step [-- DATA_DIR]` (default `data/smoke`,
//! generated there when missing; about a minute on 2 cores).

use burn::module::Module;
use burn::tensor::Device;
use ccl::data::environment::{load_all, HeldOut, LoadParts};
use ccl::data::protocol::Protocol;
use ccl::eval::learned::evaluate_held_out;
use ccl::learn::config::TrainingConfig;
use ccl::learn::learner::{init_backbone, ContinualLearner};
use ccl::learn::memory::MemoryBank;
use ccl::learn::strategy::method;
use ccl::learn::stream::Stream;
use ccl::model::{backbone, encoder::Encoder};
use ccl::sim::{generate, GenerateOptions, Preset, Realism};
use std::path::Path;

/// The step's settings: a few epochs of Adam, the contrastive objective's pool and queue.
const TRAINING: &str = r#"
epochs = 2
pairs_per_batch = 8
[optimizer]
kind = "adam"
learning_rate = 1e-3
weight_decay = 1e-3
[contrastive]
negatives = 100
"#;

pub fn run(data: &Path) -> ccl::Result<Vec<f64>> {
    // The benchmark: generated once, then loaded like any real dataset in its formats.
    if !data.join("protocol.toml").is_file() {
        generate(&GenerateOptions {
            preset: Preset::Smoke,
            out: data.to_path_buf(),
            seed: 1,
            points: 4096,
            progress: false,
            realism: Realism::full(),
        })?;
    }
    let protocol = Protocol::load(&data.join("protocol.toml"))?;
    let envs = load_all(&protocol, LoadParts::ALL)?;
    let stream = Stream::new(&envs);

    // The learner: a backbone from the registry, CCL's parts, the settings above.
    let device = Device::flex().autodiff();
    let entry = backbone("pointnetvlad-small")?;
    let strategy = method("ccl").map_err(ccl::Error::Invalid)?;
    let student = Encoder::new(
        init_backbone(entry, &device, 1),
        strategy.projector,
        &device,
    );
    let config: TrainingConfig = toml::from_str(TRAINING).expect("valid settings");
    let mut learner = ContinualLearner::new(student, strategy, config, entry.points, &device);

    // One step: the first environment's training pairs (no memory yet), then its recall.
    let set = stream.training_set(0, &MemoryBank::new(64));
    let log = learner.train_step(&set, 0, 1, true)?;
    println!(
        "trained on {} in {:.1} s, final loss {:.3}",
        set.name,
        log.seconds,
        log.losses.last().copied().unwrap_or(f64::NAN)
    );
    let model = learner.student.valid();
    let recalls = evaluate_held_out(
        &model,
        entry.points,
        &envs,
        HeldOut::Test,
        64,
        &Device::flex(),
    );
    for r in &recalls.recalls {
        println!("{:<10} R@1 {:5.1}", r.name, r.recall_at_1);
    }
    Ok(recalls.recalls.iter().map(|r| r.recall_at_1).collect())
}

#[allow(dead_code)] // the test suite calls `run` alone
fn main() -> ccl::Result<()> {
    let data = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "data/smoke".into());
    // As the `ccl` binary does: flex's work and ccl's own products share rayon's threads.
    ccl::backend::gemm_on_calling_threads();
    ccl::backend::run_on_pool(|| run(Path::new(&data))).map(|_| ())
}
