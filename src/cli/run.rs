//! `ccl run`: an experiment file trained, resumably, into a results folder.

use super::BackendArg;
use crate::experiment::config::Experiment;
use crate::experiment::runner::{self, RunOptions};
use crate::experiment::shard::Shard;
use crate::fsutil::FolderLock;
use crate::sim::Preset;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// An experiment file (experiments/*.toml)
    experiment: PathBuf,
    /// Run on this synthetic preset instead of the experiment's benchmark
    #[arg(long, value_enum, conflicts_with = "protocol")]
    preset: Option<Preset>,
    /// Run on this protocol file instead of the experiment's benchmark
    #[arg(long)]
    protocol: Option<PathBuf>,
    #[command(flatten)]
    backend: BackendArg,
    /// Results folder [default: runs/<the file's path under experiments/>]; the committed
    /// reference results are made with `--out results/<the same path>`
    #[arg(long)]
    out: Option<PathBuf>,
    /// Train only this backbone of the experiment (repeatable; optional backbones train only
    /// when named)
    #[arg(long = "backbone", value_parser = super::backbone_names())]
    backbones: Vec<String>,
    /// Train only this seed of the experiment (repeatable)
    #[arg(long = "seed")]
    seeds: Vec<u64>,
    /// Train only this variant of the experiment, by its name in the file (repeatable)
    #[arg(long = "variant")]
    variants: Vec<String>,
    /// Train only the K-th of N disjoint parts of the cells (e.g. a scheduler's array task);
    /// shards may share one results folder
    #[arg(long, value_name = "K/N")]
    shard: Option<Shard>,
    /// Also write each step's trained backbone as safetensors beside its checkpoint, under
    /// PyTorch's names and layouts (`ccl export safetensors` converts any checkpoint later)
    #[arg(long)]
    safetensors: bool,
}

impl Args {
    pub fn run(self) -> anyhow::Result<()> {
        let opts = RunOptions {
            backbones: self.backbones,
            seeds: self.seeds,
            variants: self.variants,
            preset: self.preset,
            protocol: self.protocol,
            backend: self.backend.kind()?,
            out: self.out,
            data_root: PathBuf::from("data"),
            progress: true,
            shard: self.shard,
            safetensors: self.safetensors,
        };
        let (dir, _) = runner::run(&self.experiment, &opts)?;
        // The figures too, so a finished run leaves its whole report.
        {
            let _turn = FolderLock::acquire(&dir)?;
            let report = crate::experiment::figures::report(&dir, &opts.backend.device()?, true)?;
            for s in &report.skipped {
                eprintln!("note: {s}");
            }
        }
        print!(
            "{}",
            std::fs::read_to_string(dir.join("table.md")).unwrap_or_default()
        );
        let exp = Experiment::load(&self.experiment)?;
        let reference = runner::reference_folder(&self.experiment, &exp);
        if let Some(table) = crate::experiment::reference::beside(&dir, &reference)? {
            print!("\n{table}");
        }
        println!("report: {}", dir.join("report.md").display());
        Ok(())
    }
}
