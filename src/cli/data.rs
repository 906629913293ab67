//! `ccl data`: what a benchmark holds.

use super::{load, write_json};
use crate::data::environment::LoadParts;
use crate::inspect::{birdseye::write_birdseye, summary};
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum Command {
    /// Scans, runs, tuples and point statistics per environment.
    Summary {
        /// The benchmark's protocol file
        #[arg(long)]
        protocol: PathBuf,
        /// Also write the summary as JSON to this file (`-`: standard output)
        #[arg(long, value_name = "FILE")]
        json: Option<PathBuf>,
    },
    /// Bird's-eye PNGs of a few test clouds per environment.
    Show {
        /// The benchmark's protocol file
        #[arg(long)]
        protocol: PathBuf,
        /// Folder for the pictures
        #[arg(long)]
        out: PathBuf,
        /// Clouds per environment
        #[arg(long, default_value_t = 4)]
        per_environment: usize,
    },
}

impl Command {
    pub fn run(self) -> anyhow::Result<()> {
        match self {
            Command::Summary { protocol, json } => {
                let envs = load(&protocol, LoadParts::ALL)?;
                let rows: Vec<_> = envs.iter().map(summary::summarise).collect();
                print!("{}", summary::table(&rows));
                if let Some(path) = json {
                    let text =
                        serde_json::to_string_pretty(&serde_json::json!({ "environments": rows }))?;
                    write_json(&path, &text)?;
                }
            }
            Command::Show {
                protocol,
                out,
                per_environment,
            } => {
                let envs = load(&protocol, LoadParts::TEST)?;
                for p in write_birdseye(&out, &envs, per_environment)? {
                    println!("wrote {}", p.display());
                }
            }
        }
        Ok(())
    }
}
