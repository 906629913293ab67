//! `ccl run`: every (variant, backbone, seed) cell through the continual protocol, step by
//! step, with a checkpoint and a recall row after each step, resumable from the last finished
//! step of every cell.

use super::config::{Experiment, Variant};
use super::report::{write_reports, CellResult};
use crate::backend::BackendKind;
use crate::data::environment::{load_all, Environment, LoadParts};
use crate::data::protocol::Protocol;
use crate::data::tuples::Tuples;
use crate::error::{Error, IoContext, Result};
use crate::eval::learned::evaluate_backbone;
use crate::eval::metrics::{forgetting, mean_recall};
use crate::fsutil::write_atomic;
use crate::learn::trainer::{init_backbone, train_step, StepData};
use crate::model::{backbone, checkpoint};
use crate::sim::{generate, GenerateOptions, Preset};
use burn::module::Module;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// How to run an experiment file.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Use this synthetic preset instead of the experiment's benchmark.
    pub preset: Option<Preset>,
    pub backend: BackendKind,
    /// Output folder (default `results/<name>`).
    pub out: Option<PathBuf>,
    /// Where presets are generated (default `data`).
    pub data_root: PathBuf,
    pub progress: bool,
}

/// The recall row written after each finished step of a cell.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StepRecord {
    pub step: usize,
    pub environment: String,
    pub recall_at_1: Vec<f64>,
    pub recall_at_1_percent: Vec<Option<f64>>,
    pub train_seconds: f64,
    pub clouds_per_second: f64,
    pub final_loss: f64,
}

/// Resolves the protocol an experiment runs on, generating a preset's benchmark when missing.
pub fn resolve_protocol(exp: &Experiment, opts: &RunOptions) -> Result<PathBuf> {
    if let Some(preset) = opts.preset.or(if exp.protocol.is_none() {
        exp.preset
    } else {
        None
    }) {
        let name = format!("{preset:?}").to_lowercase();
        let dir = opts.data_root.join(&name);
        let path = dir.join("protocol.toml");
        if !path.is_file() {
            eprintln!("generating the {name} benchmark under {}", dir.display());
            generate(&GenerateOptions {
                preset,
                out: dir,
                seed: 1,
                points: 4096,
                progress: opts.progress,
            })?;
        }
        return Ok(path);
    }
    Ok(exp.protocol.clone().expect("validated: protocol or preset"))
}

struct Log(PathBuf);

impl Log {
    fn line(&self, text: &str) {
        println!("{text}");
        if let Ok(mut f) = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.0)
        {
            let _ = writeln!(f, "{text}");
        }
    }
}

/// Runs (or resumes) an experiment; returns its output folder and cells.
pub fn run(experiment: &Path, opts: &RunOptions) -> Result<(PathBuf, Vec<CellResult>)> {
    let exp = Experiment::load(experiment)?;
    let protocol_path = resolve_protocol(&exp, opts)?;
    let protocol = Protocol::load(&protocol_path)?;
    let out = opts
        .out
        .clone()
        .unwrap_or_else(|| Path::new("results").join(&exp.name));
    std::fs::create_dir_all(&out).at(&out)?;
    let resolved = resolved_config(&exp, &protocol_path, opts.backend);
    let config_path = out.join("config.toml");
    if config_path.is_file() {
        let previous = std::fs::read_to_string(&config_path).at(&config_path)?;
        if previous != resolved {
            return Err(Error::config(
                &config_path,
                "the experiment, its benchmark or the backend changed since these results were made; \
                 use another --out or remove the folder to start over",
            ));
        }
    } else {
        write_atomic(&config_path, resolved.as_bytes())?;
    }
    let log = Log(out.join("log.txt"));
    let device = opts.backend.device()?;
    let train_device = device.clone().autodiff();
    let start = Instant::now();
    let envs = load_all(&protocol, LoadParts::ALL)?;
    for e in &envs {
        for w in e.warnings.lines(&e.spec.name) {
            log.line(&w);
        }
    }
    let tuples: Vec<Tuples> = envs
        .iter()
        .map(|e| {
            Tuples::build(
                &e.training.positions(),
                e.spec.positive_m,
                e.spec.non_negative_m(),
            )
        })
        .collect();
    log.line(&format!(
        "experiment {} on {} ({} environments), backend {}",
        exp.name,
        protocol_path.display(),
        envs.len(),
        opts.backend.name()
    ));
    let mut cells = vec![];
    for variant in &exp.variants {
        for name in &exp.backbones {
            for &seed in &exp.seeds {
                let ctx = CellContext {
                    exp: &exp,
                    variant,
                    backbone: name,
                    seed,
                    envs: &envs,
                    tuples: &tuples,
                    device: &device,
                    train_device: &train_device,
                    dir: out
                        .join("cells")
                        .join(format!("{}__{}__s{}", variant.name, name, seed)),
                    log: &log,
                    progress: opts.progress,
                };
                cells.push(run_cell(&ctx)?);
                write_reports(&out, &exp, &cells)?;
            }
        }
    }
    log.line(&format!(
        "finished in {:.1} s; results in {}",
        start.elapsed().as_secs_f64(),
        out.display()
    ));
    Ok((out, cells))
}

fn resolved_config(exp: &Experiment, protocol: &Path, backend: BackendKind) -> String {
    let mut e = exp.clone();
    e.preset = None;
    e.protocol = Some(protocol.to_path_buf());
    format!(
        "# Resolved configuration of this results folder; a rerun must match it to resume.\nbackend = \"{}\"\n\n{}",
        backend.name(),
        toml::to_string_pretty(&e).expect("experiment serialises")
    )
}

struct CellContext<'a> {
    exp: &'a Experiment,
    variant: &'a Variant,
    backbone: &'a str,
    seed: u64,
    envs: &'a [Environment],
    tuples: &'a [Tuples],
    device: &'a Device,
    train_device: &'a Device,
    dir: PathBuf,
    log: &'a Log,
    progress: bool,
}

fn step_paths(dir: &Path, k: usize) -> (PathBuf, PathBuf) {
    (
        dir.join(format!("step{k}.bpk")),
        dir.join(format!("row{k}.json")),
    )
}

fn read_record(path: &Path) -> Result<StepRecord> {
    let text = std::fs::read_to_string(path).at(path)?;
    serde_json::from_str(&text).map_err(|e| Error::format(path, e.to_string()))
}

fn run_cell(c: &CellContext) -> Result<CellResult> {
    let entry = backbone(c.backbone)?;
    std::fs::create_dir_all(&c.dir).at(&c.dir)?;
    let t = c.envs.len();
    let mut records = vec![];
    while records.len() < t {
        let (ckpt, row) = step_paths(&c.dir, records.len());
        if !(ckpt.is_file() && row.is_file()) {
            break;
        }
        records.push(read_record(&row)?);
    }
    let label = format!("{} / {} / seed {}", c.variant.name, c.backbone, c.seed);
    let mut model = match records.len() {
        0 => init_backbone(entry, c.train_device, c.seed),
        k => {
            c.log.line(&format!("{label}: resuming after step {k}"));
            checkpoint::load(&step_paths(&c.dir, k - 1).0, c.backbone, c.train_device)?
        }
    };
    for k in records.len()..t {
        let env = &c.envs[k];
        let data = StepData {
            name: &env.spec.name,
            set: &env.training,
            tuples: &c.tuples[k],
            points: entry.points,
        };
        let (trained, train_log) = train_step(
            model,
            c.train_device,
            &data,
            &c.exp.training,
            k,
            c.seed,
            c.progress,
        )?;
        let (ckpt, row) = step_paths(&c.dir, k);
        checkpoint::save(&trained, c.backbone, &ckpt)?;
        // Continue from the saved checkpoint, so an interrupted and resumed run is identical.
        drop(trained);
        model = checkpoint::load(&ckpt, c.backbone, c.train_device)?;
        let recalls = evaluate_backbone(
            &model.valid(),
            entry.points,
            c.envs,
            c.exp.eval_batch,
            c.device,
        )
        .recalls;
        let record = StepRecord {
            step: k,
            environment: env.spec.name.clone(),
            recall_at_1: recalls.iter().map(|r| r.recall_at_1).collect(),
            recall_at_1_percent: recalls.iter().map(|r| r.recall_at_1_percent).collect(),
            train_seconds: train_log.seconds,
            clouds_per_second: train_log.clouds_per_second(),
            final_loss: train_log.losses.last().copied().unwrap_or(0.0),
        };
        write_atomic(
            &row,
            serde_json::to_string_pretty(&record).unwrap().as_bytes(),
        )?;
        c.log.line(&format!(
            "{label}: step {} ({}) trained in {:.1} s at {:.1} clouds/s, final loss {:.4}; R@1 {}",
            k + 1,
            env.spec.name,
            record.train_seconds,
            record.clouds_per_second,
            record.final_loss,
            record
                .recall_at_1
                .iter()
                .map(|v| format!("{v:.1}"))
                .collect::<Vec<_>>()
                .join(" ")
        ));
        records.push(record);
    }
    let matrix: Vec<Vec<f64>> = records.iter().map(|r| r.recall_at_1.clone()).collect();
    Ok(CellResult {
        variant: c.variant.name.clone(),
        backbone: c.backbone.to_string(),
        seed: c.seed,
        environments: c.envs.iter().map(|e| e.spec.name.clone()).collect(),
        mean_recall_at_1: mean_recall(&matrix),
        forgetting: forgetting(&matrix),
        recall_at_1_percent: records
            .iter()
            .map(|r| r.recall_at_1_percent.clone())
            .collect(),
        recall_matrix: matrix,
        train_seconds: records.iter().map(|r| r.train_seconds).sum(),
    })
}
