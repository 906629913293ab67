//! A small ROS 2 bag written in the tests, with switches for the ways a recording goes wrong.

use ccl::ros::cdr;
use ccl::ros::mcap::{without_summary, write_options, Compression, McapWriter};
use ccl::ros::messages::{
    datatype, encode_odometry, odometry_schema, point_cloud2_schema, Header, PointCloud2,
    PointField, Pose, TfMessage, TransformStamped,
};
use ccl::ros::pose::StampedPose;
use std::io::Cursor;

/// A small bag written here: `scans` clouds of `points` points on `/points` (float32 x, y, z
/// at offsets 0, 4, 8 and intensity at 12, point_step 16) at 10 Hz from t = 1 s, and
/// odometry at 20 Hz from `pose_start` s for `pose_len` s, in chunks of `chunk` bytes.
#[derive(Clone)]
pub struct TinyBag {
    pub scans: usize,
    pub points: usize,
    pub pose_start: f64,
    pub pose_len: f64,
    pub chunk: usize,
    pub summary: bool,
    pub extra_cloud_topic: bool,
    /// Poses as TFMessages on `/tf` (child frames `base_link`, a decoy, and `lidar`)
    /// instead of Odometry.
    pub tf: bool,
}

impl Default for TinyBag {
    fn default() -> Self {
        TinyBag {
            scans: 12,
            points: 64,
            pose_start: 0.5,
            pose_len: 2.0,
            chunk: 4096,
            summary: true,
            extra_cloud_topic: false,
            tf: false,
        }
    }
}

fn tiny_cloud(ns: i64, points: usize) -> Vec<u8> {
    let mut data = vec![];
    for i in 0..points {
        let a = i as f32 * 0.1;
        for v in [a.cos() * 5.0, a.sin() * 5.0, (i % 7) as f32 * 0.1, i as f32] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    let field = |name: &str, offset| PointField {
        name: name.into(),
        offset,
        datatype: datatype::FLOAT32,
        count: 1,
    };
    PointCloud2 {
        header: Header {
            stamp_ns: ns,
            frame_id: "lidar".into(),
        },
        height: 1,
        width: points as u32,
        fields: vec![
            field("x", 0),
            field("y", 4),
            field("z", 8),
            field("intensity", 12),
        ],
        is_bigendian: false,
        point_step: 16,
        row_step: 16 * points as u32,
        data: &data,
        is_dense: true,
    }
    .encode(true)
}

/// A TFMessage placing a decoy `base_link` and then `pose.frame`.
fn tf_message(header: &Header, pose: &StampedPose) -> Vec<u8> {
    let transforms = [
        ("base_link", [9.0, 9.0, 9.0]),
        (pose.frame.as_str(), pose.translation),
    ]
    .map(|(child, t)| TransformStamped {
        header: header.clone(),
        child_frame_id: child.into(),
        transform: Pose {
            position: t,
            orientation: pose.rotation,
        },
    })
    .to_vec();
    cdr::encode(&TfMessage { transforms }, true)
}

impl TinyBag {
    pub fn bytes(&self, compression: Compression) -> Vec<u8> {
        let mut options = write_options(compression).chunk_size(Some(self.chunk as u64));
        if !self.summary {
            options = without_summary(options);
        }
        let mut w = McapWriter::with_options(Cursor::new(vec![]), "tiny.mcap", options).unwrap();
        let cs = w
            .add_schema(
                "sensor_msgs/msg/PointCloud2",
                "ros2msg",
                point_cloud2_schema().as_bytes(),
            )
            .unwrap();
        let (pose_schema, pose_topic) = if self.tf {
            ("tf2_msgs/msg/TFMessage", "/tf")
        } else {
            ("nav_msgs/msg/Odometry", "/odom")
        };
        let definition = if self.tf {
            String::new()
        } else {
            odometry_schema()
        };
        let os = w
            .add_schema(pose_schema, "ros2msg", definition.as_bytes())
            .unwrap();
        let cloud = w.add_channel(cs, "/points", "cdr").unwrap();
        let odom = w.add_channel(os, pose_topic, "cdr").unwrap();
        let extra = self
            .extra_cloud_topic
            .then(|| w.add_channel(cs, "/points_front", "cdr").unwrap());
        let mut events: Vec<(i64, bool)> = (0..self.scans)
            .map(|i| (1_000_000_000 + i as i64 * 100_000_000, true))
            .collect();
        let poses = (self.pose_len * 20.0) as i64;
        events
            .extend((0..=poses).map(|i| ((self.pose_start * 1e9) as i64 + i * 50_000_000, false)));
        events.sort();
        for (seq, (ns, is_cloud)) in events.into_iter().enumerate() {
            if is_cloud {
                let data = tiny_cloud(ns, self.points);
                w.write(cloud, seq as u32, ns as u64, &data).unwrap();
                if let Some(extra) = extra {
                    w.write(extra, seq as u32, ns as u64, &data).unwrap();
                }
            } else {
                let t = ns as f64 / 1e9;
                let pose = StampedPose {
                    ns,
                    frame: "lidar".into(),
                    translation: [t * 3.0, 1.0, 0.0],
                    rotation: [0.0, 0.0, (t / 4.0).sin(), (t / 4.0).cos()],
                };
                let header = Header {
                    stamp_ns: ns,
                    frame_id: "map".into(),
                };
                let data = if self.tf {
                    tf_message(&header, &pose)
                } else {
                    encode_odometry(&header, &pose)
                };
                w.write(odom, seq as u32, ns as u64, &data).unwrap();
            }
        }
        w.finish().unwrap().into_inner()
    }
}
