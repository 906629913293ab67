//! `ccl bench`: how fast a backbone describes and trains, how much work that is against the
//! machine's matmul rate, and its peak memory.

use super::{write_json, BackendArg};

#[derive(clap::Args)]
pub struct Args {
    /// A registered backbone
    #[arg(long, default_value = "pointnetvlad-small", value_parser = super::backbone_names())]
    backbone: String,
    #[command(flatten)]
    backend: BackendArg,
    /// Clouds per batch (pairs × 2)
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Timed batches of inference and of training, after warm-up batches of each
    #[arg(long, default_value_t = 5)]
    iterations: usize,
    /// The method whose training step is timed
    #[arg(long, default_value = "fine-tuning", value_parser = methods())]
    method: String,
    /// Time Burn's compositions instead of ccl's fused flex operations (BatchNorm + ReLU, the
    /// 1×1 and sparse convolutions, NetVLAD's softmax and weighted sums)
    #[arg(long)]
    unfused: bool,
    /// Print where the timed inference passes and training step go, by phase (forward and
    /// loss, backward, optimiser step) and by ccl's own operations within each, with each
    /// operation's GFLOP/s and a ranking by time per unit of work
    #[arg(long)]
    profile: bool,
    /// Also write the measurement as JSON to this file (`-`: standard output)
    #[arg(long, value_name = "FILE")]
    json: Option<std::path::PathBuf>,
}

impl Args {
    pub fn run(self) -> anyhow::Result<()> {
        crate::ops::flex_op::set_fused(!self.unfused);
        let r = crate::bench::bench(
            &self.backbone,
            self.backend.kind()?,
            self.batch,
            self.iterations,
            &self.method,
            self.profile,
        )?;
        println!(
            "{} on {}: batch {} × {} points: inference {:.1} clouds/s; {} training {:.1} clouds/s ({:.1} of the new environment); peak RSS {:.0} MB",
            r.backbone, r.backend, r.batch, r.points, r.infer_clouds_per_s, r.variant, r.train_clouds_per_s, r.new_clouds_per_s, r.peak_rss_mb
        );
        println!(
            "median batch: inference {:.1} clouds/s, training {:.1} clouds/s (the slowest training batch took {:.2}× the median)",
            r.infer_median_clouds_per_s, r.train_median_clouds_per_s, r.train_slowest_over_median
        );
        if let Some(v) = r.voxels_per_cloud {
            println!(
                "{v:.0} voxels per cloud: inference {:.0} voxels/s, training {:.0} voxels/s",
                v * r.infer_clouds_per_s,
                v * r.train_clouds_per_s
            );
        }
        println!(
            "this machine's matmul rate: {:.1} GFLOP/s ({n}² × {n}², {} threads)",
            r.matmul_gflops,
            rayon::current_num_threads(),
            n = crate::bench::MATMUL_SIDE
        );
        for w in &r.work {
            println!(
                "  {:<16} {:>8.1} M multiply-adds per cloud, {:>7.1} ms per batch, {:>6.1} GFLOP/s: {:>3.0} % of the matmul rate{}",
                w.phase,
                w.mmacs_per_cloud,
                w.ms_per_batch,
                w.gflops,
                100.0 * w.of_matmul,
                if w.complete { "" } else { " (backward not counted off flex's fused operations)" }
            );
        }
        if let Some(p) = &r.profile {
            print!("{}", p.table(r.matmul_gflops));
            print!("{}", p.ranking(r.matmul_gflops));
        }
        if let Some(path) = &self.json {
            write_json(path, &serde_json::to_string_pretty(&r)?)?;
        }
        Ok(())
    }
}

fn methods() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(
        crate::learn::strategy::METHODS.iter().map(|(n, _)| *n),
    )
}
