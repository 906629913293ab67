//! `ccl export`: a benchmark's drive as a robot recording.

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
}

impl Command {
    pub fn run(self) -> anyhow::Result<()> {
        let Command::Mcap {
            sequence,
            out,
            compression,
            repeat,
        } = self;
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
