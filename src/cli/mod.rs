//! The `ccl` command line: one file per command, each a thin shell around the library.
//!
//! A flag means one thing on every command: `--protocol FILE` names a benchmark's protocol
//! file, `--json FILE` writes JSON to FILE (`-` for standard output), `--backend` picks where
//! tensors live, `--backbone` a registered network, `--variant` a variant of an experiment
//! file and `--out` where a command writes.

pub mod adapt;
pub mod bench;
pub mod bundle;
pub mod compare_transfer;
pub mod data;
pub mod eval;
pub mod export;
pub mod generate;
pub mod import;
pub mod index;
pub mod ingest;
pub mod localize;
pub mod metrics;
pub mod model;
pub mod report;
pub mod run;

use crate::backend::BackendKind;
use crate::error::Result;
use burn::tensor::Device;
use clap::{Parser, Subcommand};
use std::path::Path;

#[derive(Parser)]
#[command(
    name = "ccl",
    version,
    about = "Continual contrastive learning for LiDAR place recognition",
    after_help = "Start with `ccl run experiments/smoke.toml` (minutes); the README explains the rest."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// Generate the synthetic multi-domain benchmark in the real datasets' formats.
    Generate(generate::Args),
    /// Inspect a benchmark: counts and statistics, bird's-eye pictures.
    #[command(subcommand)]
    Data(data::Command),
    /// Train an experiment file: every variant × backbone × seed through the protocol.
    Run(run::Args),
    /// Redraw the tables and figures of a results folder (no training).
    Report(report::Args),
    /// Recall of a descriptor (Scan Context or a checkpoint) on every environment.
    Eval(eval::Args),
    /// The registered backbones and their parameters.
    #[command(subcommand)]
    Model(model::Command),
    /// Throughput and peak memory of a backbone's inference and training step.
    Bench(bench::Args),
    /// Build a place index of an environment for `ccl localize`.
    #[command(subcommand)]
    Index(index::Command),
    /// Find where scans were taken: their nearest places in an index.
    Localize(localize::Args),
    /// Read a robot recording into an environment.
    #[command(subcommand)]
    Ingest(ingest::Command),
    /// Write a MulRan-layout sequence as a robot recording, or a checkpoint as safetensors.
    #[command(subcommand)]
    Export(export::Command),
    /// Read PyTorch or safetensors weights into a checkpoint of a registered backbone.
    #[command(subcommand)]
    Import(import::Command),
    /// A results cell's step as a deployable bundle; what a bundle holds.
    #[command(subcommand)]
    Bundle(bundle::Command),
    /// Learn a new site from a robot's recording as one continual step of a bundle.
    Adapt(adapt::Args),
    /// mR@1, mIR@1, F and tracker F of a recall matrix file.
    Metrics(metrics::Args),
    /// How much of a transfer matrix's gap each realism mechanism accounts for.
    CompareTransfer(compare_transfer::Args),
}

impl Cli {
    pub fn run(self) -> anyhow::Result<()> {
        match self.command {
            Command::Generate(a) => a.run(),
            Command::Data(c) => c.run(),
            Command::Run(a) => a.run(),
            Command::Report(a) => a.run(),
            Command::Eval(a) => a.run(),
            Command::Model(c) => c.run(),
            Command::Bench(a) => a.run(),
            Command::Index(c) => c.run(),
            Command::Localize(a) => a.run(),
            Command::Ingest(c) => c.run(),
            Command::Export(c) => c.run(),
            Command::Import(c) => c.run(),
            Command::Bundle(c) => c.run(),
            Command::Adapt(a) => a.run(),
            Command::Metrics(a) => a.run(),
            Command::CompareTransfer(a) => a.run(),
        }
    }
}

/// `--backend`, on every command that computes.
#[derive(clap::Args, Clone, Copy, Debug)]
pub struct BackendArg {
    /// Where tensors live [default: $BURN_DEVICE, else flex]
    #[arg(long, value_enum)]
    pub backend: Option<BackendKind>,
}

impl BackendArg {
    pub fn kind(self) -> Result<BackendKind> {
        BackendKind::resolve(self.backend)
    }

    pub fn device(self) -> Result<Device> {
        self.kind()?.device()
    }
}

/// The registered backbones, as `--backbone` accepts them.
pub fn backbone_names() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(crate::model::REGISTRY.iter().map(|e| e.name))
}

/// Where `--json` goes: the file, atomically, or standard output for `-`.
pub fn write_json(path: &Path, text: &str) -> Result<()> {
    let text = if text.ends_with('\n') {
        text.to_string()
    } else {
        format!("{text}\n")
    };
    if path == Path::new("-") {
        print!("{text}");
        Ok(())
    } else {
        crate::fsutil::write_atomic(path, text.as_bytes())
    }
}

/// Loads a protocol's environments, printing the loaders' warnings.
fn load(
    protocol: &Path,
    parts: crate::data::environment::LoadParts,
) -> Result<Vec<crate::data::environment::Environment>> {
    let p = crate::data::protocol::Protocol::load(protocol)?;
    let envs = crate::data::environment::load_all(&p, parts)?;
    for e in &envs {
        for w in e.warnings.lines(&e.spec.name) {
            eprintln!("{w}");
        }
    }
    Ok(envs)
}
