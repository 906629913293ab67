//! `ccl eval`: a descriptor scored on a benchmark's test sets.

use super::{load, write_json, BackendArg};
use crate::data::environment::LoadParts;
use crate::eval::benchmark::{
    evaluate_checkpoint, evaluate_environments, recall_table, DescriptorKind,
};
use crate::eval::export::{recall_json, write_export};
use anyhow::Context;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The benchmark's protocol file
    #[arg(long)]
    protocol: PathBuf,
    /// A hand-made descriptor
    #[arg(
        long,
        value_enum,
        required_unless_present = "checkpoint",
        conflicts_with = "checkpoint"
    )]
    descriptor: Option<DescriptorKind>,
    /// A checkpoint written by `ccl run` (`cells/<cell>/step<k>.bpk`)
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[command(flatten)]
    backend: BackendArg,
    /// Also write the recalls as JSON to this file (`-`: standard output)
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
    /// Write descriptors.npy and index.csv to this folder, to re-score outside ccl
    #[arg(long, value_name = "DIR")]
    export: Option<PathBuf>,
}

impl Args {
    pub fn run(self) -> anyhow::Result<()> {
        let envs = load(&self.protocol, LoadParts::TEST)?;
        let result = match (self.descriptor, &self.checkpoint) {
            (Some(kind), _) => evaluate_environments(&envs, kind),
            (None, Some(ckpt)) => evaluate_checkpoint(&envs, ckpt, &self.backend.device()?)?,
            (None, None) => unreachable!("clap requires one of them"),
        };
        print!("{}", recall_table(&result.recalls));
        if let Some(path) = &self.json {
            write_json(path, &recall_json(&result.recalls)).context("writing --json")?;
        }
        if let Some(dir) = &self.export {
            write_export(dir, &envs, &result.descriptors).context("writing --export")?;
        }
        Ok(())
    }
}
