//! The ROS 2 messages a place-recognition recording carries, decoded from and encoded to CDR:
//! `sensor_msgs/msg/PointCloud2` for the scans and `nav_msgs/msg/Odometry`,
//! `geometry_msgs/msg/PoseStamped` or `tf2_msgs/msg/TFMessage` for the poses.

use super::cdr::{self, CdrError};
use super::pose::StampedPose;
use serde::{Deserialize, Serialize};

/// What a channel's schema says its messages are.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MessageKind {
    PointCloud2,
    Odometry,
    PoseStamped,
    TfMessage,
}

impl MessageKind {
    /// Recognises a schema name, in ROS 2 (`pkg/msg/Type`) or ROS 1 (`pkg/Type`) spelling.
    pub fn from_schema(name: &str) -> Option<MessageKind> {
        match name.replace("/msg/", "/").as_str() {
            "sensor_msgs/PointCloud2" => Some(MessageKind::PointCloud2),
            "nav_msgs/Odometry" => Some(MessageKind::Odometry),
            "geometry_msgs/PoseStamped" => Some(MessageKind::PoseStamped),
            "tf2_msgs/TFMessage" => Some(MessageKind::TfMessage),
            _ => None,
        }
    }

    pub fn is_pose(self) -> bool {
        self != MessageKind::PointCloud2
    }
}

/// `std_msgs/Header`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(from = "WireHeader", into = "WireHeader")]
pub struct Header {
    /// `stamp.sec · 10⁹ + stamp.nanosec`.
    pub stamp_ns: i64,
    pub frame_id: String,
}

/// `builtin_interfaces/Time`.
#[derive(Serialize, Deserialize)]
struct Time {
    sec: i32,
    nanosec: u32,
}

/// `std_msgs/Header` as it is on the wire.
#[derive(Serialize, Deserialize)]
struct WireHeader {
    stamp: Time,
    #[serde(deserialize_with = "cdr::string")]
    frame_id: String,
}

impl From<WireHeader> for Header {
    fn from(h: WireHeader) -> Header {
        Header {
            stamp_ns: h.stamp.sec as i64 * 1_000_000_000 + h.stamp.nanosec as i64,
            frame_id: h.frame_id,
        }
    }
}

impl From<Header> for WireHeader {
    fn from(h: Header) -> WireHeader {
        WireHeader {
            stamp: Time {
                sec: h.stamp_ns.div_euclid(1_000_000_000) as i32,
                nanosec: h.stamp_ns.rem_euclid(1_000_000_000) as u32,
            },
            frame_id: h.frame_id,
        }
    }
}

/// PointField datatypes.
pub mod datatype {
    pub const INT8: u8 = 1;
    pub const UINT8: u8 = 2;
    pub const INT16: u8 = 3;
    pub const UINT16: u8 = 4;
    pub const INT32: u8 = 5;
    pub const UINT32: u8 = 6;
    pub const FLOAT32: u8 = 7;
    pub const FLOAT64: u8 = 8;

    /// Bytes of one value, `None` for an unknown datatype.
    pub fn size(t: u8) -> Option<usize> {
        match t {
            INT8 | UINT8 => Some(1),
            INT16 | UINT16 => Some(2),
            INT32 | UINT32 | FLOAT32 => Some(4),
            FLOAT64 => Some(8),
            _ => None,
        }
    }
}

/// `sensor_msgs/PointField`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PointField {
    #[serde(deserialize_with = "cdr::string")]
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

/// `sensor_msgs/PointCloud2`, its data borrowed from the message.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PointCloud2<'a> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    #[serde(borrow, with = "serde_bytes")]
    pub data: &'a [u8],
    pub is_dense: bool,
}

/// A decoded scan: (x, y, z, intensity) of its finite points, and how many were not finite
/// (the NaN points of a non-dense cloud).
#[derive(Debug)]
pub struct Scan {
    pub points: Vec<[f32; 4]>,
    pub non_finite: usize,
}

/// Reads one value of `datatype` at the start of `b` as f64.
fn value(b: &[u8], datatype: u8, big: bool) -> f64 {
    macro_rules! num {
        ($t:ty, $n:expr) => {{
            let a: [u8; $n] = b[..$n].try_into().unwrap();
            (if big {
                <$t>::from_be_bytes(a)
            } else {
                <$t>::from_le_bytes(a)
            }) as f64
        }};
    }
    match datatype {
        datatype::INT8 => b[0] as i8 as f64,
        datatype::UINT8 => b[0] as f64,
        datatype::INT16 => num!(i16, 2),
        datatype::UINT16 => num!(u16, 2),
        datatype::INT32 => num!(i32, 4),
        datatype::UINT32 => num!(u32, 4),
        datatype::FLOAT32 => num!(f32, 4),
        _ => num!(f64, 8),
    }
}

impl<'a> PointCloud2<'a> {
    pub fn decode(bytes: &'a [u8]) -> Result<PointCloud2<'a>, CdrError> {
        cdr::decode(bytes, "sensor_msgs/PointCloud2")
    }

    fn field(&self, name: &str) -> Option<&PointField> {
        self.fields.iter().find(|f| f.name == name)
    }

    /// Finds a field and checks that it lies inside a point; `coordinate` fields must be
    /// FLOAT32 or FLOAT64.
    fn locate(&self, name: &str, coordinate: bool) -> Result<Option<(usize, u8)>, String> {
        let Some(f) = self.field(name) else {
            return Ok(None);
        };
        let size = datatype::size(f.datatype)
            .ok_or_else(|| format!("field `{name}` has unknown datatype {}", f.datatype))?;
        if coordinate && f.datatype != datatype::FLOAT32 && f.datatype != datatype::FLOAT64 {
            return Err(format!(
                "field `{name}` has datatype {}; coordinates must be FLOAT32 (7) or FLOAT64 (8)",
                f.datatype
            ));
        }
        if f.offset as usize + size > self.point_step as usize {
            return Err(format!(
                "field `{name}` at offset {} ({size} bytes) overruns point_step {}",
                f.offset, self.point_step
            ));
        }
        Ok(Some((f.offset as usize, f.datatype)))
    }

    /// The cloud's points in any field order, offsets and padding; x, y, z are required,
    /// intensity is read when present (any numeric type) and 0 otherwise.
    pub fn points(&self) -> Result<Scan, String> {
        let mut xyz = [(0, 0); 3];
        for (k, name) in ["x", "y", "z"].into_iter().enumerate() {
            xyz[k] = self.locate(name, true)?.ok_or_else(|| {
                let names: Vec<&str> = self.fields.iter().map(|f| f.name.as_str()).collect();
                format!("no `{name}` field (fields: {})", names.join(", "))
            })?;
        }
        let intensity = self.locate("intensity", false)?;
        let (h, w) = (self.height as usize, self.width as usize);
        let (step, row) = (self.point_step as usize, self.row_step as usize);
        if h * w > 0 {
            if row < w * step {
                return Err(format!(
                    "row_step {row} is shorter than width {w} × point_step {step}"
                ));
            }
            let needed = (h - 1) * row + w * step;
            if self.data.len() < needed {
                return Err(format!(
                    "{} data bytes, {h} rows of {w} points need {needed}",
                    self.data.len()
                ));
            }
        }
        let big = self.is_bigendian;
        let mut points = Vec::with_capacity(h * w);
        let mut non_finite = 0;
        for r in 0..h {
            for c in 0..w {
                let p = &self.data[r * row + c * step..][..step];
                let get = |(offset, t): (usize, u8)| value(&p[offset..], t, big);
                let v = [get(xyz[0]), get(xyz[1]), get(xyz[2])];
                if v.iter().all(|x| x.is_finite()) {
                    let i = intensity.map_or(0.0, get);
                    points.push([v[0] as f32, v[1] as f32, v[2] as f32, i as f32]);
                } else {
                    non_finite += 1;
                }
            }
        }
        Ok(Scan { points, non_finite })
    }

    pub fn encode(&self, little: bool) -> Vec<u8> {
        cdr::encode(self, little)
    }
}

/// `geometry_msgs/Pose` (and, with the same layout, `geometry_msgs/Transform`): position or
/// translation x, y, z, then the orientation quaternion x, y, z, w.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: [f64; 3],
    pub orientation: [f64; 4],
}

/// The start of `nav_msgs/Odometry`: what a pose needs (covariance and twist are not read).
#[derive(Deserialize)]
struct OdometryPose {
    header: Header,
    #[serde(deserialize_with = "cdr::string")]
    child_frame_id: String,
    pose: Pose,
}

/// `geometry_msgs/PoseStamped`.
#[derive(Deserialize)]
struct PoseStamped {
    header: Header,
    pose: Pose,
}

/// `geometry_msgs/TransformStamped`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    #[serde(deserialize_with = "cdr::string")]
    pub child_frame_id: String,
    pub transform: Pose,
}

/// `tf2_msgs/TFMessage`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TfMessage {
    pub transforms: Vec<TransformStamped>,
}

fn stamped(ns: i64, frame: String, pose: Pose) -> StampedPose {
    StampedPose {
        ns,
        frame,
        translation: pose.position,
        rotation: pose.orientation,
    }
}

/// The poses a message of a pose kind carries (several for a TFMessage). A pose's `frame` is
/// the frame it places: Odometry's and TF's child frame, PoseStamped's header frame.
pub fn decode_poses(kind: MessageKind, bytes: &[u8]) -> Result<Vec<StampedPose>, CdrError> {
    Ok(match kind {
        MessageKind::Odometry => {
            let m: OdometryPose = cdr::decode(bytes, "nav_msgs/Odometry")?;
            vec![stamped(m.header.stamp_ns, m.child_frame_id, m.pose)]
        }
        MessageKind::PoseStamped => {
            let m: PoseStamped = cdr::decode(bytes, "geometry_msgs/PoseStamped")?;
            vec![stamped(m.header.stamp_ns, m.header.frame_id, m.pose)]
        }
        MessageKind::TfMessage => {
            let m: TfMessage = cdr::decode(bytes, "tf2_msgs/TFMessage")?;
            m.transforms
                .into_iter()
                .map(|t| stamped(t.header.stamp_ns, t.child_frame_id, t.transform))
                .collect()
        }
        MessageKind::PointCloud2 => vec![],
    })
}

/// `nav_msgs/Odometry`, its nested messages flattened in wire order (every value a float64,
/// so no padding moves).
#[derive(Serialize)]
struct Odometry<'a> {
    header: &'a Header,
    child_frame_id: &'a str,
    pose: Pose,
    pose_covariance: [[f64; 6]; 6],
    /// `geometry_msgs/Twist`: linear, then angular velocity.
    twist: [f64; 6],
    twist_covariance: [[f64; 6]; 6],
}

/// `nav_msgs/Odometry` with zero covariance and twist.
pub fn encode_odometry(header: &Header, pose: &StampedPose) -> Vec<u8> {
    let odometry = Odometry {
        header,
        child_frame_id: &pose.frame,
        pose: Pose {
            position: pose.translation,
            orientation: pose.rotation,
        },
        pose_covariance: [[0.0; 6]; 6],
        twist: [0.0; 6],
        twist_covariance: [[0.0; 6]; 6],
    };
    cdr::encode(&odometry, true)
}

const SEPARATOR: &str =
    "================================================================================\n";

const HEADER_DEFINITIONS: &str = "MSG: std_msgs/Header\n\
builtin_interfaces/Time stamp\n\
string frame_id\n";

const TIME_DEFINITION: &str = "MSG: builtin_interfaces/Time\n\
int32 sec\n\
uint32 nanosec\n";

/// The `ros2msg` schema text of `sensor_msgs/msg/PointCloud2`, dependencies included.
pub fn point_cloud2_schema() -> String {
    [
        "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\n\
         bool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n",
        HEADER_DEFINITIONS,
        TIME_DEFINITION,
        "MSG: sensor_msgs/PointField\nuint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\n\
         uint8 UINT16=4\nuint8 INT32=5\nuint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\n\
         string name\nuint32 offset\nuint8 datatype\nuint32 count\n",
    ]
    .join(SEPARATOR)
}

/// The `ros2msg` schema text of `nav_msgs/msg/Odometry`, dependencies included.
pub fn odometry_schema() -> String {
    [
        "std_msgs/Header header\nstring child_frame_id\n\
         geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n",
        HEADER_DEFINITIONS,
        TIME_DEFINITION,
        "MSG: geometry_msgs/PoseWithCovariance\nPose pose\nfloat64[36] covariance\n",
        "MSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n",
        "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n",
        "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
        "MSG: geometry_msgs/TwistWithCovariance\nTwist twist\nfloat64[36] covariance\n",
        "MSG: geometry_msgs/Twist\nVector3 linear\nVector3 angular\n",
        "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n",
    ]
    .join(SEPARATOR)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud<'a>(fields: Vec<PointField>, step: u32, data: &'a [u8], n: u32) -> PointCloud2<'a> {
        PointCloud2 {
            header: Header {
                stamp_ns: 1_700_000_000_123_456_789,
                frame_id: "os_sensor".into(),
            },
            height: 1,
            width: n,
            fields,
            is_bigendian: false,
            point_step: step,
            row_step: step * n,
            data,
            is_dense: false,
        }
    }

    fn field(name: &str, offset: u32, datatype: u8) -> PointField {
        PointField {
            name: name.into(),
            offset,
            datatype,
            count: 1,
        }
    }

    #[test]
    fn float64_fields_in_any_order_with_padding_and_nan_points() {
        // point_step 40: z, pad, x, y as float64 (out of order), intensity as u16 at 32.
        let mut data = vec![];
        for (i, p) in [[1.0, 2.0, 3.0], [f64::NAN, 0.0, 0.0], [4.0, 5.0, 6.0]]
            .iter()
            .enumerate()
        {
            let mut b = vec![0u8; 40];
            b[0..8].copy_from_slice(&p[2].to_le_bytes());
            b[16..24].copy_from_slice(&p[0].to_le_bytes());
            b[24..32].copy_from_slice(&p[1].to_le_bytes());
            b[32..34].copy_from_slice(&(100 * i as u16).to_le_bytes());
            data.extend(b);
        }
        let fields = vec![
            field("z", 0, datatype::FLOAT64),
            field("x", 16, datatype::FLOAT64),
            field("y", 24, datatype::FLOAT64),
            field("intensity", 32, datatype::UINT16),
        ];
        let msg = cloud(fields, 40, &data, 3);
        for little in [true, false] {
            let bytes = msg.encode(little);
            let back = PointCloud2::decode(&bytes).unwrap();
            assert_eq!(back.header, msg.header);
            let scan = back.points().unwrap();
            assert_eq!(scan.non_finite, 1);
            assert_eq!(
                scan.points,
                vec![[1.0, 2.0, 3.0, 0.0], [4.0, 5.0, 6.0, 200.0]]
            );
        }
    }

    #[test]
    fn big_endian_data_and_row_padding() {
        // Two rows of one float32 point each, row_step 16 (4 bytes of row padding).
        let mut data = vec![0u8; 32];
        for (r, v) in [[1.0f32, 2.0, 3.0], [7.0, 8.0, 9.0]].iter().enumerate() {
            for k in 0..3 {
                data[r * 16 + 4 * k..][..4].copy_from_slice(&v[k].to_be_bytes());
            }
        }
        let mut msg = cloud(
            vec![
                field("x", 0, datatype::FLOAT32),
                field("y", 4, datatype::FLOAT32),
                field("z", 8, datatype::FLOAT32),
            ],
            12,
            &data,
            1,
        );
        msg.height = 2;
        msg.row_step = 16;
        msg.is_bigendian = true;
        let bytes = msg.encode(true);
        let scan = PointCloud2::decode(&bytes).unwrap().points().unwrap();
        assert_eq!(
            scan.points,
            vec![[1.0, 2.0, 3.0, 0.0], [7.0, 8.0, 9.0, 0.0]]
        );
    }

    #[test]
    fn clouds_without_coordinates_or_with_bad_layouts_are_errors() {
        let data = vec![0u8; 24];
        // x, y, z at 0, 4, `z_at` with x's datatype `x_type`, point_step 12; `points` points.
        let xyz = |x_type, z_at, points| {
            let mut fields = vec![field("x", 0, x_type), field("y", 4, datatype::FLOAT32)];
            if let Some(z) = z_at {
                fields.push(field("z", z, datatype::FLOAT32));
            }
            cloud(fields, 12, &data, points).points().unwrap_err()
        };
        let e = xyz(datatype::FLOAT32, None, 2);
        assert!(e.contains("no `z` field"), "{e}");
        assert!(xyz(datatype::INT32, Some(8), 2).contains("FLOAT32"));
        assert!(xyz(datatype::FLOAT32, Some(10), 2).contains("overruns"));
        assert!(xyz(datatype::FLOAT32, Some(8), 3).contains("data bytes"));
    }

    #[test]
    fn odometry_round_trip_and_tf_messages() {
        let pose = StampedPose {
            ns: 5_000_000_001,
            frame: "base_link".into(),
            translation: [1.0, -2.0, 0.5],
            rotation: [0.0, 0.0, 0.6, 0.8],
        };
        let header = Header {
            stamp_ns: pose.ns,
            frame_id: "map".into(),
        };
        let bytes = encode_odometry(&header, &pose);
        assert_eq!(
            decode_poses(MessageKind::Odometry, &bytes).unwrap(),
            vec![pose.clone()]
        );
        // A TFMessage with two transforms, big-endian.
        let transforms = [("odom", 1.0), ("base_link", 2.0)]
            .map(|(child, x)| TransformStamped {
                header: header.clone(),
                child_frame_id: child.into(),
                transform: Pose {
                    position: [x, 0.0, 0.0],
                    orientation: [0.0, 0.0, 0.0, 1.0],
                },
            })
            .to_vec();
        let bytes = cdr::encode(&TfMessage { transforms }, false);
        let tf = decode_poses(MessageKind::TfMessage, &bytes).unwrap();
        assert_eq!(tf.len(), 2);
        assert_eq!(tf[1].frame, "base_link");
        assert_eq!(tf[1].translation, [2.0, 0.0, 0.0]);
        assert_eq!(tf[1].ns, pose.ns);
    }

    proptest::proptest! {
        /// Flipped bits and truncations of valid messages decode to errors or to some
        /// message, never to a panic.
        #[test]
        fn corrupted_messages_never_panic(
            flips in proptest::collection::vec((0usize..10_000, 0u8..8), 1..6),
            cut in 0usize..10_000,
        ) {
            let data: Vec<u8> = (0..48).collect();
            let fields = vec![
                field("x", 0, datatype::FLOAT32),
                field("y", 4, datatype::FLOAT32),
                field("z", 8, datatype::FLOAT32),
            ];
            let cloud = cloud(fields, 12, &data, 4).encode(true);
            let pose = StampedPose {
                ns: 7,
                frame: "base_link".into(),
                translation: [1.0, 2.0, 3.0],
                rotation: [0.0, 0.0, 0.0, 1.0],
            };
            let header = Header { stamp_ns: 7, frame_id: "map".into() };
            let odometry = encode_odometry(&header, &pose);
            for original in [cloud, odometry] {
                let mut bytes = original.clone();
                for (at, bit) in &flips {
                    let n = bytes.len();
                    bytes[at % n] ^= 1 << bit;
                }
                bytes.truncate(cut % (original.len() + 1));
                if let Ok(msg) = PointCloud2::decode(&bytes) {
                    let _ = msg.points();
                }
                for kind in [MessageKind::Odometry, MessageKind::PoseStamped, MessageKind::TfMessage] {
                    let _ = decode_poses(kind, &bytes);
                }
            }
        }
    }

    #[test]
    fn schema_names_in_both_spellings() {
        assert_eq!(
            MessageKind::from_schema("sensor_msgs/msg/PointCloud2"),
            Some(MessageKind::PointCloud2)
        );
        assert_eq!(
            MessageKind::from_schema("nav_msgs/Odometry"),
            Some(MessageKind::Odometry)
        );
        assert_eq!(MessageKind::from_schema("std_msgs/msg/String"), None);
        assert!(point_cloud2_schema().contains("MSG: sensor_msgs/PointField"));
    }
}
