//! `ccl export`: a benchmark's drive as a robot recording; a checkpoint's weights as
//! safetensors for PyTorch.

use crate::model::{checkpoint, weights};
use crate::ros::export_sequence;
use crate::ros::mcap::Compression;
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum Command {
    /// A MulRan-layout sequence folder as a ROS 2 bag (PointCloud2 + Odometry).
    Mcap {
        /// The sequence folder (`<root>/<sequence>`, holding Ouster/ and global_pose.csv)
        sequence: PathBuf,
        /// The bag to write (.mcap)
        #[arg(long)]
        out: PathBuf,
        /// Chunk compression
        #[arg(long, value_enum, default_value = "zstd")]
        compression: Compression,
        /// Write the drive this many times in a row (for large test bags)
        #[arg(long, default_value_t = 1)]
        repeat: usize,
    },
    /// A checkpoint's weights as safetensors, under PyTorch's names and layouts
    /// (docs/datasets.md shows loading them in Python).
    Safetensors {
        /// The checkpoint (`.bpk`, with its `.json` sidecar naming the backbone)
        checkpoint: PathBuf,
        /// The file to write (.safetensors)
        #[arg(long)]
        out: PathBuf,
    },
}

impl Command {
    pub fn run(self) -> anyhow::Result<()> {
        let (sequence, out, compression, repeat) = match self {
            Command::Mcap {
                sequence,
                out,
                compression,
                repeat,
            } => (sequence, out, compression, repeat),
            Command::Safetensors {
                checkpoint: path,
                out,
            } => {
                let name = checkpoint::meta(&path)?.backbone;
                let model = checkpoint::load(&path, &name, &burn::tensor::Device::flex())?;
                weights::export_safetensors(&model, &name, &out)?;
                println!("wrote {}: backbone {name}", out.display());
                return Ok(());
            }
        };
        let start = std::time::Instant::now();
        let r = export_sequence(&sequence, &out, compression, repeat)?;
        println!(
            "wrote {}: {} scans, {} poses, {:.1} MB in {:.1} s",
            out.display(),
            r.scans,
            r.poses,
            r.bytes as f64 / 1e6,
            start.elapsed().as_secs_f64()
        );
        Ok(())
    }
}
