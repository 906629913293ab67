//! Writes a drive in the raw MulRan layout as a ROS 2 MCAP bag: each scan a
//! `sensor_msgs/msg/PointCloud2` on `/os_cloud_node/points` (an Ouster driver's layout:
//! x, y, z, intensity as float32, ring as uint16, padded to 24 bytes a point), each pose a
//! `nav_msgs/msg/Odometry` on `/odom`. `ccl generate --format mcap` uses it for the synthetic
//! drives; it is also how a user looks at any MulRan-layout sequence in Foxglove.

use super::mcap::{Compression, McapWriter};
use super::messages::{
    datatype, encode_odometry, odometry_schema, point_cloud2_schema, Header, PointCloud2,
    PointField,
};
use super::pose::{matrix_to_quaternion, StampedPose};
use crate::data::mulran;
use crate::error::{Error, IoContext, Result};
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

pub const CLOUD_TOPIC: &str = "/os_cloud_node/points";
pub const POSE_TOPIC: &str = "/odom";
pub const SENSOR_FRAME: &str = "os_sensor";

const POINT_STEP: usize = 24;

fn cloud_fields() -> Vec<PointField> {
    let f = |name: &str, offset, datatype| PointField {
        name: name.into(),
        offset,
        datatype,
        count: 1,
    };
    vec![
        f("x", 0, datatype::FLOAT32),
        f("y", 4, datatype::FLOAT32),
        f("z", 8, datatype::FLOAT32),
        f("intensity", 16, datatype::FLOAT32),
        f("ring", 20, datatype::UINT16),
    ]
}

/// A raw MulRan scan's (x, y, z, intensity) bytes as PointCloud2 data, with a ring index
/// from the beam elevation standing in for the driver's.
fn cloud_data(raw: &[u8]) -> Vec<u8> {
    let mut data = vec![0u8; raw.len() / 16 * POINT_STEP];
    for (p, out) in raw.chunks_exact(16).zip(data.chunks_exact_mut(POINT_STEP)) {
        out[0..12].copy_from_slice(&p[0..12]);
        out[16..20].copy_from_slice(&p[12..16]);
        let v = |k: usize| f32::from_le_bytes(p[4 * k..4 * k + 4].try_into().unwrap());
        let elevation = v(2).atan2(v(0).hypot(v(1))).to_degrees();
        let ring = ((elevation + 16.6) / 33.2 * 63.0).round().clamp(0.0, 63.0) as u16;
        out[20..22].copy_from_slice(&ring.to_le_bytes());
    }
    data
}

/// What an export wrote.
pub struct ExportReport {
    pub scans: usize,
    pub poses: usize,
    pub bytes: u64,
}

/// Writes the sequence at `seq_dir` as a bag at `out` (atomically), `repeat` times in a row
/// (each lap shifted by the drive's duration plus one second: a way to make large bags).
pub fn export_sequence(
    seq_dir: &Path,
    out: &Path,
    compression: Compression,
    repeat: usize,
) -> Result<ExportReport> {
    let poses = mulran::read_poses(seq_dir)?;
    let scans = mulran::list_scans(seq_dir)?;
    if poses.is_empty() || scans.is_empty() {
        return Err(Error::format(seq_dir, "a sequence needs scans and poses"));
    }
    let first = poses[0].ns.min(scans[0]);
    let last = poses[poses.len() - 1].ns.max(scans[scans.len() - 1]);
    let lap = last - first + 1_000_000_000;

    let tmp = out.with_extension("mcap.partial");
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).at(parent)?;
    }
    let result = (|| {
        let file = BufWriter::with_capacity(1 << 20, File::create(&tmp).at(&tmp)?);
        let mut w = McapWriter::new(file, out, compression)?;
        let cloud_schema = w.add_schema(
            "sensor_msgs/msg/PointCloud2",
            "ros2msg",
            point_cloud2_schema().as_bytes(),
        )?;
        let pose_schema = w.add_schema(
            "nav_msgs/msg/Odometry",
            "ros2msg",
            odometry_schema().as_bytes(),
        )?;
        let cloud = w.add_channel(cloud_schema, CLOUD_TOPIC, "cdr")?;
        let odom = w.add_channel(pose_schema, POSE_TOPIC, "cdr")?;
        let (mut cloud_seq, mut pose_seq) = (0u32, 0u32);
        for k in 0..repeat.max(1) as i64 {
            let (mut i, mut j) = (0, 0);
            // Merge the two streams in time order.
            while i < poses.len() || j < scans.len() {
                let pose_next = j == scans.len() || (i < poses.len() && poses[i].ns <= scans[j]);
                if pose_next {
                    let p = &poses[i];
                    let ns = p.ns + k * lap;
                    let header = Header {
                        stamp_ns: ns,
                        frame_id: "map".into(),
                    };
                    let pose = StampedPose {
                        ns,
                        frame: SENSOR_FRAME.into(),
                        translation: p.translation,
                        rotation: matrix_to_quaternion(p.rotation),
                    };
                    w.write(odom, pose_seq, ns as u64, &encode_odometry(&header, &pose))?;
                    pose_seq += 1;
                    i += 1;
                } else {
                    let path = mulran::scan_path(seq_dir, scans[j]);
                    let raw = std::fs::read(&path).at(&path)?;
                    if raw.len() % 16 != 0 {
                        return Err(Error::format(
                            &path,
                            "not a whole number of float32 × 4 points",
                        ));
                    }
                    let ns = scans[j] + k * lap;
                    let data = cloud_data(&raw);
                    let n = (raw.len() / 16) as u32;
                    let msg = PointCloud2 {
                        header: Header {
                            stamp_ns: ns,
                            frame_id: SENSOR_FRAME.into(),
                        },
                        height: 1,
                        width: n,
                        fields: cloud_fields(),
                        is_bigendian: false,
                        point_step: POINT_STEP as u32,
                        row_step: POINT_STEP as u32 * n,
                        data: &data,
                        is_dense: false,
                    };
                    w.write(cloud, cloud_seq, ns as u64, &msg.encode(true))?;
                    cloud_seq += 1;
                    j += 1;
                }
            }
        }
        w.finish()?;
        Ok(ExportReport {
            scans: cloud_seq as usize,
            poses: pose_seq as usize,
            bytes: std::fs::metadata(&tmp).at(&tmp)?.len(),
        })
    })();
    match result {
        Ok(report) => {
            std::fs::rename(&tmp, out).at(out)?;
            Ok(report)
        }
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}
