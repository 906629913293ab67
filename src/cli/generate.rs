//! `ccl generate`: the synthetic benchmark.

use crate::ros::export_sequence;
use crate::ros::mcap::Compression;
use crate::sim::{generate, GenerateOptions, Mechanism, Preset, Realism};
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    /// Size of the benchmark: smoke (tests, seconds), demo (the experiments) or full (the
    /// paper's proportions, many GB)
    #[arg(long, value_enum, default_value = "demo")]
    preset: Preset,
    /// Folder to write (replaced atomically); its protocol.toml names the environments
    #[arg(long)]
    out: PathBuf,
    /// Seed of every random decision; the same seed gives byte-identical output
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Points per preprocessed cloud
    #[arg(long, default_value_t = 4096)]
    points: usize,
    /// `mcap` also writes every MulRan-layout drive as a ROS 2 bag under <out>/bags
    #[arg(long, value_enum, default_value = "native")]
    format: Format,
    /// Switch a realism mechanism off (repeatable), for the benchmark ablation
    #[arg(long = "without", value_enum)]
    without: Vec<Mechanism>,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum Format {
    /// The real datasets' formats.
    Native,
    /// The real datasets' formats plus a ROS 2 MCAP bag per MulRan-layout drive.
    Mcap,
}

impl Args {
    pub fn run(self) -> anyhow::Result<()> {
        let report = generate(&GenerateOptions {
            preset: self.preset,
            out: self.out.clone(),
            seed: self.seed,
            points: self.points,
            progress: true,
            realism: Realism::without(&self.without),
        })?;
        for (name, n) in &report.environments {
            println!("{name:<10} {n:>6} clouds");
        }
        println!(
            "generated {} in {:.1} s: {:.1} M rays, {:.2} M rays/s",
            self.out.join("protocol.toml").display(),
            report.seconds,
            report.rays as f64 / 1e6,
            report.rays_per_second() / 1e6
        );
        if let Format::Mcap = self.format {
            for bag in export_bags(&self.out)? {
                println!("wrote {}", bag.display());
            }
        }
        Ok(())
    }
}

/// Every MulRan-layout drive of a generated benchmark as `<out>/bags/<sequence>.mcap`.
fn export_bags(out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let protocol = crate::data::protocol::Protocol::load(&out.join("protocol.toml"))?;
    let mut bags = vec![];
    for env in &protocol.environments {
        let sequences = env
            .training_sequences
            .iter()
            .chain(&env.test_sequences)
            .flatten();
        for seq in sequences {
            let bag = out.join("bags").join(format!("{seq}.mcap"));
            export_sequence(&protocol.root(env).join(seq), &bag, Compression::Zstd, 1)?;
            bags.push(bag);
        }
    }
    Ok(bags)
}
