//! `ccl adapt`: a robot's recording of a new site as one more continual step of a bundle.

use super::BackendArg;
use crate::deploy::adapt::{adapt, AdaptOptions};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The deployed model's bundle (`ccl bundle export`, or an earlier `ccl adapt`)
    #[arg(long)]
    bundle: PathBuf,
    /// The new site's drive (.mcap): PointCloud2 scans with poses, as `ccl ingest mcap` reads
    #[arg(long)]
    mcap: PathBuf,
    /// Another drive of the new site, its test set, scored before and after the step
    /// (repeatable)
    #[arg(long)]
    test_mcap: Vec<PathBuf>,
    /// The new site's name (default: the bag's file stem)
    #[arg(long)]
    site: Option<String>,
    /// Train with this method (fine-tuning, incloud, ccl, lifelongpr) instead of the bundle's
    #[arg(long)]
    method: Option<String>,
    /// Refuse a bundle of another backbone
    #[arg(long, value_parser = super::backbone_names())]
    backbone: Option<String>,
    /// The old sites' protocol, for their test splits (default: the manifest's)
    #[arg(long)]
    protocol: Option<PathBuf>,
    /// The new bundle (a folder; the input bundle is never modified)
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    topics: super::ingest::Topics,
    #[command(flatten)]
    backend: BackendArg,
}

impl Args {
    pub fn run(self) -> anyhow::Result<()> {
        let device = self.backend.device()?;
        let r = adapt(
            &AdaptOptions {
                bundle: self.bundle,
                bag: self.mcap,
                test_bags: self.test_mcap,
                site: self.site,
                method: self.method,
                backbone: self.backbone,
                protocol: self.protocol,
                out: self.out.clone(),
                streams: self.topics.into(),
                progress: true,
            },
            &device,
        )?;
        println!(
            "{}: {} trained on {} scans in {:.1} s ({:.1} clouds/s); memory {:?} of {} pairs",
            r.site,
            r.method,
            r.training_scans,
            r.train_seconds,
            r.clouds_per_second,
            r.memory,
            r.capacity
        );
        print!("{}", r.table());
        if !r.unscored.is_empty() {
            println!(
                "not scored (no test data, no remembered pairs): {}",
                r.unscored.join(", ")
            );
        }
        println!(
            "wrote {} in {:.1} s; place index {} ({} places)",
            self.out.display(),
            r.seconds,
            r.index.display(),
            r.places
        );
        Ok(())
    }
}
