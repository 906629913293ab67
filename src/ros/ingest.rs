//! `ccl ingest mcap`: a ROS 2 recording becomes one sequence of an environment in the raw
//! MulRan layout (`<seq>/Ouster/<ns>.bin`, `<seq>/global_pose.csv`) with its protocol entry,
//! so it goes through the same preprocessing, tuples and evaluation as every other
//! environment, and can be the next step of a continual run.
//!
//! One pass over the bag writes each PointCloud2 to a staging folder and keeps the pose
//! stream in memory (a few doubles per pose); scans outside the pose stream are dropped and
//! counted. The staging folder is renamed into place only when everything succeeded.

use super::mcap::{McapReader, Record};
use super::messages::{decode_poses, MessageKind, PointCloud2};
use super::pose::{pose_at, StampedPose};
use super::topics::{bag_topics, choose, cloud_topic};
use crate::data::mulran::{self, Pose};
use crate::data::protocol::{EnvironmentSpec, Format, Protocol};
use crate::error::{Error, IoContext, Result};
use crate::fsutil::{hidden_sibling, relative_path, write_atomic, RemovedOnDrop};
use indicatif::{ProgressBar, ProgressStyle};
use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What to ingest, and where.
#[derive(Clone, Debug, Default)]
pub struct IngestOptions {
    pub bag: PathBuf,
    /// The environment folder; its `protocol.toml` is created or extended.
    pub out: PathBuf,
    /// Sequence name (default: the bag's file stem).
    pub sequence: Option<String>,
    pub streams: Streams,
    /// Make this a test sequence of the environment (default: a training sequence).
    pub test: bool,
    /// A protocol whose environments come before this one in `protocol.toml`.
    pub after: Option<PathBuf>,
    pub progress: bool,
}

/// Which of a bag's streams are the scans and the poses; each is found in the bag when not
/// named (and refused as ambiguous when the bag has several).
#[derive(Clone, Debug, Default)]
pub struct Streams {
    pub cloud_topic: Option<String>,
    pub pose_topic: Option<String>,
    /// The frame whose poses place the scans (default: the clouds' `frame_id`, or the pose
    /// stream's only frame).
    pub frame: Option<String>,
}

/// What an ingest did.
#[derive(Clone, Debug)]
pub struct IngestReport {
    pub sequence: String,
    pub cloud_topic: String,
    pub pose_topic: String,
    pub frame: String,
    pub scans: usize,
    /// Scans whose time lies outside the pose stream.
    pub outside_poses: usize,
    pub non_finite_points: usize,
    pub poses: usize,
    pub bytes: u64,
    pub seconds: f64,
    pub protocol: PathBuf,
}

impl IngestReport {
    pub fn scans_per_second(&self) -> f64 {
        self.scans as f64 / self.seconds.max(1e-9)
    }

    pub fn megabytes_per_second(&self) -> f64 {
        self.bytes as f64 / 1e6 / self.seconds.max(1e-9)
    }
}

fn bar(progress: bool, bytes: u64) -> ProgressBar {
    if !progress {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(bytes);
    bar.set_style(
        ProgressStyle::with_template(
            "ingest [{bar:30}] {bytes}/{total_bytes} {bytes_per_sec} ETA {eta} {msg}",
        )
        .unwrap()
        .progress_chars("=> "),
    );
    bar
}

/// Ingests `opts.bag` into `opts.out`.
pub fn ingest(opts: &IngestOptions) -> Result<IngestReport> {
    let start = Instant::now();
    let bag = opts.bag.as_path();
    let sequence = match &opts.sequence {
        Some(s) => s.clone(),
        None => bag
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .filter(|s| !s.is_empty())
            .ok_or_else(|| Error::Invalid(format!("{}: no file name", bag.display())))?,
    };
    if sequence.contains(['/', '\\']) || sequence.starts_with('.') {
        return Err(Error::Invalid(format!(
            "--sequence `{sequence}` must be a plain folder name"
        )));
    }
    let seq_dir = opts.out.join(&sequence);
    if seq_dir.exists() {
        return Err(Error::Invalid(format!(
            "{} already exists; remove it or pick another --sequence",
            seq_dir.display()
        )));
    }

    let mut reader = McapReader::open(bag)?;
    let topics = bag_topics(&mut reader, bag)?;
    let cloud = cloud_topic(bag, &topics, opts.streams.cloud_topic.as_deref())?;
    let pose = choose(
        bag,
        &topics,
        opts.streams.pose_topic.as_deref(),
        "pose (nav_msgs/msg/Odometry, geometry_msgs/msg/PoseStamped, tf2_msgs/msg/TFMessage)",
        "--pose-topic",
        |t| t.kind.is_some_and(MessageKind::is_pose) && t.channel.topic != "/tf_static",
    )?;
    let pose_kind = pose.kind.expect("chosen for its kind");
    reader.only_channels(HashSet::from([cloud.channel.id, pose.channel.id]));

    std::fs::create_dir_all(&opts.out).at(&opts.out)?;
    // Removed unless the ingest succeeded (then it was renamed into place).
    let staging = RemovedOnDrop(hidden_sibling(
        &seq_dir,
        &format!("ingest{}", std::process::id()),
    ));
    let scan_dir = staging.0.join("Ouster");
    std::fs::create_dir_all(&scan_dir).at(&scan_dir)?;

    let progress = bar(opts.progress, reader.size());
    let mut scans: BTreeMap<i64, String> = BTreeMap::new();
    let mut poses: Vec<StampedPose> = vec![];
    let mut non_finite = 0;
    let mut count = 0u64;
    while let Some(record) = reader.next_record()? {
        let Record::Message(m) = record else { continue };
        count += 1;
        if count.is_multiple_of(64) {
            progress.set_position(reader.position());
            progress.set_message(format!("{} scans", scans.len()));
        }
        let fail = |topic: &str, e: String| {
            Error::format(
                bag,
                format!(
                    "topic `{topic}`, message {} (log time {}): {e}",
                    m.sequence, m.log_time
                ),
            )
        };
        if m.channel == cloud.channel.id {
            let msg = PointCloud2::decode(&m.data)
                .map_err(|e| fail(&cloud.channel.topic, e.to_string()))?;
            let scan = msg.points().map_err(|e| fail(&cloud.channel.topic, e))?;
            non_finite += scan.non_finite;
            let ns = if msg.header.stamp_ns != 0 {
                msg.header.stamp_ns
            } else {
                m.log_time as i64
            };
            if scans.insert(ns, msg.header.frame_id.clone()).is_none() {
                // Plain writes: the staging folder as a whole is renamed into place.
                let path = mulran::scan_path(&staging.0, ns);
                std::fs::write(&path, mulran::scan_bytes(&scan.points)).at(&path)?;
            }
        } else if m.channel == pose.channel.id {
            let decoded = decode_poses(pose_kind, &m.data)
                .map_err(|e| fail(&pose.channel.topic, e.to_string()))?;
            poses.extend(decoded);
        }
    }
    progress.finish_and_clear();
    let bytes = reader.position();

    if scans.is_empty() {
        return Err(Error::format(
            bag,
            format!("topic `{}` has no messages", cloud.channel.topic),
        ));
    }
    let frame = pick_frame(
        bag,
        &pose.channel.topic,
        &poses,
        &scans,
        opts.streams.frame.as_deref(),
    )?;
    poses.retain(|p| p.frame == frame);
    poses.sort_by_key(|p| p.ns);
    poses.dedup_by_key(|p| p.ns);
    let (first, last) = (*scans.keys().next().unwrap(), *scans.keys().last().unwrap());
    let mut outside = 0;
    for &ns in scans.keys() {
        if pose_at(&poses, ns).is_none() {
            outside += 1;
            let path = mulran::scan_path(&staging.0, ns);
            std::fs::remove_file(&path).at(&path)?;
        }
    }
    if outside == scans.len() {
        let covered = match (poses.first(), poses.last()) {
            (Some(a), Some(b)) => format!(
                "covers {:.3} s to {:.3} s",
                a.ns as f64 / 1e9,
                b.ns as f64 / 1e9
            ),
            _ => "has no messages".to_string(),
        };
        return Err(Error::format(
            bag,
            format!(
                "pose topic `{}` (frame `{frame}`) {covered}: no pose in the scans' time range {:.3} s to {:.3} s",
                pose.channel.topic,
                first as f64 / 1e9,
                last as f64 / 1e9
            ),
        ));
    }
    let rows: Vec<Pose> = poses.iter().map(StampedPose::to_pose).collect();
    mulran::write_poses(&staging.0.join("global_pose.csv"), &rows)?;

    let protocol = update_protocol(opts, &sequence)?;
    std::fs::rename(&staging.0, &seq_dir).at(&seq_dir)?;
    std::mem::forget(staging);
    write_atomic(&protocol.path, protocol.to_toml().as_bytes())?;

    Ok(IngestReport {
        sequence,
        cloud_topic: cloud.channel.topic,
        pose_topic: pose.channel.topic,
        frame,
        scans: scans.len() - outside,
        outside_poses: outside,
        non_finite_points: non_finite,
        poses: rows.len(),
        bytes,
        seconds: start.elapsed().as_secs_f64(),
        protocol: protocol.path,
    })
}

/// The frame whose poses place the scans: `--frame`, else the clouds' frame when the pose
/// stream has it, else the pose stream's only frame.
fn pick_frame(
    bag: &Path,
    topic: &str,
    poses: &[StampedPose],
    scans: &BTreeMap<i64, String>,
    wanted: Option<&str>,
) -> Result<String> {
    let frames: BTreeSet<&str> = poses.iter().map(|p| p.frame.as_str()).collect();
    if let Some(f) = wanted {
        if frames.contains(f) {
            return Ok(f.to_string());
        }
        return Err(Error::format(
            bag,
            format!(
                "pose topic `{topic}` has no frame `{f}` (frames: {})",
                frames.into_iter().collect::<Vec<_>>().join(", ")
            ),
        ));
    }
    let cloud_frames: BTreeSet<&str> = scans.values().map(String::as_str).collect();
    if let [only] = cloud_frames
        .iter()
        .filter(|f| frames.contains(**f))
        .collect::<Vec<_>>()[..]
    {
        return Ok(only.to_string());
    }
    match frames.len() {
        0 => Err(Error::format(
            bag,
            format!("pose topic `{topic}` has no messages"),
        )),
        1 => Ok(frames.into_iter().next().unwrap().to_string()),
        _ => Err(Error::format(
            bag,
            format!(
                "pose topic `{topic}` places several frames, pick one with --frame: {}",
                frames.into_iter().collect::<Vec<_>>().join(", ")
            ),
        )),
    }
}

/// The environment's protocol with `sequence` added (created when there is none yet).
fn update_protocol(opts: &IngestOptions, sequence: &str) -> Result<Protocol> {
    let path = opts.out.join("protocol.toml");
    let name = opts
        .out
        .canonicalize()
        .at(&opts.out)?
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "site".into());
    let mut protocol = if path.exists() {
        Protocol::load(&path)?
    } else {
        Protocol {
            name: name.clone(),
            points: 4096,
            benchmark: None,
            environments: vec![],
            base_dir: opts.out.clone(),
            path: path.clone(),
        }
    };
    let mut ours = match protocol
        .environments
        .iter()
        .position(|e| e.root == Path::new(".") && e.format == Format::Mulran)
    {
        Some(i) => protocol.environments.remove(i),
        // A recorded site is scored like MulRan: 10 m correct, 20 m non-negative, last 90 s out.
        None => EnvironmentSpec::new(&name, Format::Mulran, "."),
    };
    let training = ours.training_sequences.get_or_insert_with(Vec::new);
    let test_is_fallback = ours.test_sequences.as_ref() == Some(training);
    let seq = sequence.to_string();
    if opts.test {
        if test_is_fallback {
            ours.test_sequences = Some(vec![]);
        }
        ours.test_sequences.get_or_insert_with(Vec::new).push(seq);
    } else {
        training.push(seq);
        if test_is_fallback || ours.test_sequences.as_ref().is_none_or(Vec::is_empty) {
            ours.test_sequences = ours.training_sequences.clone();
        }
    }
    if ours.training_sequences.as_ref().is_none_or(Vec::is_empty) {
        return Err(Error::Invalid(format!(
            "{}: ingest a training sequence (without --test) first",
            path.display()
        )));
    }
    if let Some(after) = &opts.after {
        let before = Protocol::load(after)?;
        let base = opts.out.canonicalize().at(&opts.out)?;
        protocol.environments = before
            .environments
            .iter()
            .map(|e| {
                // Paths in a protocol are relative to its folder: rebase them onto ours.
                let rebase = |p: &Path| {
                    let p = before.base_dir.join(p);
                    relative_path(&p.canonicalize().unwrap_or(p), &base)
                };
                EnvironmentSpec {
                    root: rebase(&e.root),
                    cache_dir: e.cache_dir.as_deref().map(rebase),
                    ..e.clone()
                }
            })
            .collect();
        protocol.points = before.points;
        if protocol.environments.iter().any(|e| e.name == ours.name) {
            return Err(Error::config(
                after,
                format!("already has an environment `{}`", ours.name),
            ));
        }
    }
    protocol.environments.push(ours);
    // Validate what will be written.
    Protocol::parse(&protocol.to_toml(), &path)
}
