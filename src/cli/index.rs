//! `ccl index`: an environment's test scans as a place index.

use super::BackendArg;
use crate::localize::{BuildOptions, PlaceIndex};
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum Command {
    /// Describe an environment's test scans (its evaluation database) with a checkpoint.
    Build {
        /// A checkpoint written by `ccl run`
        #[arg(long)]
        checkpoint: PathBuf,
        /// The benchmark's protocol file
        #[arg(long)]
        protocol: PathBuf,
        /// The environment of the protocol to index
        #[arg(long)]
        environment: String,
        /// Index only this run or sequence (repeatable; default: every test run)
        #[arg(long = "run")]
        runs: Vec<String>,
        /// The index file to write
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        backend: BackendArg,
    },
}

impl Command {
    pub fn run(self) -> anyhow::Result<()> {
        let Command::Build {
            checkpoint,
            protocol,
            environment,
            runs,
            out,
            backend,
        } = self;
        let start = std::time::Instant::now();
        let index = PlaceIndex::build(
            &BuildOptions {
                checkpoint: &checkpoint,
                protocol: &protocol,
                environment: &environment,
                runs: &runs,
            },
            &backend.device()?,
        )?;
        index.save(&out)?;
        println!(
            "indexed {} places of `{environment}` in {:.1} s: {}",
            index.header.places.len(),
            start.elapsed().as_secs_f64(),
            out.display()
        );
        Ok(())
    }
}
