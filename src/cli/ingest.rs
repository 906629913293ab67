//! `ccl ingest`: a robot's recording becomes an environment.

use crate::ros::{ingest, IngestOptions, Streams};
use std::path::PathBuf;

/// Which of a bag's streams are the scans and the poses, on every command that reads a bag
/// into an environment.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct Topics {
    /// The PointCloud2 topic (needed when the bag has several)
    #[arg(long)]
    pub cloud_topic: Option<String>,
    /// The Odometry, PoseStamped or TFMessage topic (needed when the bag has several)
    #[arg(long)]
    pub pose_topic: Option<String>,
    /// The frame whose poses place the scans (default: the clouds' frame_id)
    #[arg(long)]
    pub frame: Option<String>,
}

impl From<Topics> for Streams {
    fn from(t: Topics) -> Streams {
        Streams {
            cloud_topic: t.cloud_topic,
            pose_topic: t.pose_topic,
            frame: t.frame,
        }
    }
}

#[derive(clap::Subcommand)]
pub enum Command {
    /// A ROS 2 bag (MCAP): PointCloud2 scans with Odometry, PoseStamped or TF poses become one
    /// sequence of the environment in OUT (raw MulRan layout) and its protocol.toml.
    Mcap {
        /// The bag (.mcap)
        bag: PathBuf,
        /// The environment's folder (created, or extended by another drive)
        #[arg(long)]
        out: PathBuf,
        /// Sequence name (default: the bag's file stem)
        #[arg(long)]
        sequence: Option<String>,
        #[command(flatten)]
        topics: Topics,
        /// Add the drive as a test sequence (default: a training sequence)
        #[arg(long)]
        test: bool,
        /// A protocol file whose environments come first in OUT/protocol.toml, so that a
        /// continual run visits them and then this site
        #[arg(long, value_name = "PROTOCOL")]
        after: Option<PathBuf>,
    },
}

impl Command {
    pub fn run(self) -> anyhow::Result<()> {
        let Command::Mcap {
            bag,
            out,
            sequence,
            topics,
            test,
            after,
        } = self;
        let r = ingest(&IngestOptions {
            bag,
            out,
            sequence,
            streams: topics.into(),
            test,
            after,
            progress: true,
        })?;
        println!(
            "{}: {} scans ({} outside the pose stream skipped, {} non-finite points dropped) and {} poses of frame `{}` from {} and {}",
            r.sequence,
            r.scans,
            r.outside_poses,
            r.non_finite_points,
            r.poses,
            r.frame,
            r.cloud_topic,
            r.pose_topic
        );
        println!(
            "read {:.1} MB in {:.1} s: {:.1} scans/s, {:.1} MB/s; protocol {}",
            r.bytes as f64 / 1e6,
            r.seconds,
            r.scans_per_second(),
            r.megabytes_per_second(),
            r.protocol.display()
        );
        Ok(())
    }
}
