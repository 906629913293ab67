//! `ccl bundle`: a finished step of a results cell as a deployable bundle, and what a bundle
//! holds.

use crate::deploy::bundle::Bundle;
use crate::deploy::export::export_cell;
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum Command {
    /// Write step K of a results cell as a bundle: checkpoint, method, memory as clouds,
    /// recall history and a checksummed manifest (`ccl adapt` continues from it).
    Export {
        /// The cell folder (`<results>/cells/<variant>__<backbone>__s<seed>`)
        cell: PathBuf,
        /// The step, from 1 (the first environment's)
        #[arg(long)]
        step: usize,
        /// The bundle folder to write
        #[arg(long)]
        out: PathBuf,
    },
    /// Check a bundle's checksums and print its sites, method and recall history.
    Show {
        /// The bundle folder
        bundle: PathBuf,
    },
}

impl Command {
    pub fn run(self) -> anyhow::Result<()> {
        match self {
            Command::Export { cell, step, out } => {
                let (m, pairs) = export_cell(&cell, step, &out)?;
                println!(
                    "wrote {}: {} {} after {} ({} sites, {pairs} remembered pairs)",
                    out.display(),
                    m.method,
                    m.backbone,
                    m.sites.last().map_or("", |s| s.name.as_str()),
                    m.sites.len()
                );
            }
            Command::Show { bundle } => {
                let b = Bundle::open(&bundle)?;
                let m = &b.manifest;
                println!(
                    "{}: {} on {}, seed {}, benchmark {}; checksums of {} files match",
                    bundle.display(),
                    m.method,
                    m.backbone,
                    m.seed,
                    m.benchmark,
                    m.files.len()
                );
                for row in &m.history {
                    let recalls: Vec<String> = row
                        .recalls
                        .iter()
                        .map(|r| {
                            format!("{} {:.1} ({})", r.site, r.recall_at_1, r.evidence.label())
                        })
                        .collect();
                    println!("after {}: R@1 {}", row.learnt, recalls.join(", "));
                }
            }
        }
        Ok(())
    }
}
