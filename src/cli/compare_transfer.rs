//! `ccl compare-transfer`: the benchmark ablation for a learned descriptor.

use std::path::PathBuf;

/// A transfer matrix made on the full benchmark beside the same experiment's matrices on
/// benchmarks generated `--without` a mechanism, and the share of the off-diagonal drop each
/// mechanism accounts for.
#[derive(clap::Args)]
pub struct Args {
    /// Results folder of the transfer experiment on the full benchmark
    reference: PathBuf,
    /// Results folders of the same experiment on ablated benchmarks
    #[arg(required = true)]
    ablated: Vec<PathBuf>,
    /// The variant to compare (needed where a folder has several)
    #[arg(long)]
    variant: Option<String>,
    /// The backbone to compare (needed where a folder has several)
    #[arg(long, value_parser = super::backbone_names())]
    backbone: Option<String>,
    /// Also write the table to this Markdown file
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
}

impl Args {
    pub fn run(self) -> anyhow::Result<()> {
        let table = crate::experiment::transfer_ablation::compare(
            &self.reference,
            &self.ablated,
            self.variant.as_deref(),
            self.backbone.as_deref(),
        )?;
        print!("{table}");
        if let Some(out) = &self.out {
            crate::fsutil::write_atomic(out, table.as_bytes())?;
        }
        Ok(())
    }
}
