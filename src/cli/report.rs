//! `ccl report`: a results folder's tables and figures, redrawn from its cells.

use super::BackendArg;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// A results folder written by `ccl run`
    results: PathBuf,
    /// Skip the t-SNE plots (they describe test clouds with the saved checkpoints)
    #[arg(long)]
    no_tsne: bool,
    #[command(flatten)]
    backend: BackendArg,
}

impl Args {
    pub fn run(self) -> anyhow::Result<()> {
        let device = self.backend.device()?;
        let outcome = crate::experiment::figures::report(&self.results, &device, !self.no_tsne)?;
        for f in &outcome.files {
            println!("wrote {}", f.display());
        }
        for m in &outcome.missing_cells {
            eprintln!("missing cell: {m}");
        }
        for m in &outcome.skipped {
            eprintln!("skipped: {m}");
        }
        Ok(())
    }
}
