//! Poses from a recording's pose stream, and their interpolation at scan timestamps
//! (translation linearly, rotation by slerp).

use crate::data::mulran::Pose;

/// A pose at a time: the frame it places, its translation and unit quaternion (x, y, z, w).
#[derive(Clone, Debug, PartialEq)]
pub struct StampedPose {
    pub ns: i64,
    pub frame: String,
    pub translation: [f64; 3],
    pub rotation: [f64; 4],
}

impl StampedPose {
    /// The pose as the MulRan layout stores it (rotation as a row-major matrix).
    pub fn to_pose(&self) -> Pose {
        Pose {
            ns: self.ns,
            rotation: quaternion_to_matrix(self.rotation),
            translation: self.translation,
        }
    }
}

fn normalised(q: [f64; 4]) -> [f64; 4] {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if n > 0.0 && n.is_finite() {
        q.map(|v| v / n)
    } else {
        [0.0, 0.0, 0.0, 1.0]
    }
}

/// The row-major rotation matrix of a quaternion (x, y, z, w).
pub fn quaternion_to_matrix(q: [f64; 4]) -> [f64; 9] {
    let [x, y, z, w] = normalised(q);
    [
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - z * w),
        2.0 * (x * z + y * w),
        2.0 * (x * y + z * w),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - x * w),
        2.0 * (x * z - y * w),
        2.0 * (y * z + x * w),
        1.0 - 2.0 * (x * x + y * y),
    ]
}

/// The unit quaternion (x, y, z, w) of a row-major rotation matrix (Shepperd's method).
pub fn matrix_to_quaternion(m: [f64; 9]) -> [f64; 4] {
    let trace = m[0] + m[4] + m[8];
    let q = if trace > 0.0 {
        let s = (trace + 1.0).sqrt() * 2.0;
        [
            (m[7] - m[5]) / s,
            (m[2] - m[6]) / s,
            (m[3] - m[1]) / s,
            0.25 * s,
        ]
    } else if m[0] > m[4] && m[0] > m[8] {
        let s = (1.0 + m[0] - m[4] - m[8]).sqrt() * 2.0;
        [
            0.25 * s,
            (m[1] + m[3]) / s,
            (m[2] + m[6]) / s,
            (m[7] - m[5]) / s,
        ]
    } else if m[4] > m[8] {
        let s = (1.0 + m[4] - m[0] - m[8]).sqrt() * 2.0;
        [
            (m[1] + m[3]) / s,
            0.25 * s,
            (m[5] + m[7]) / s,
            (m[2] - m[6]) / s,
        ]
    } else {
        let s = (1.0 + m[8] - m[0] - m[4]).sqrt() * 2.0;
        [
            (m[2] + m[6]) / s,
            (m[5] + m[7]) / s,
            0.25 * s,
            (m[3] - m[1]) / s,
        ]
    };
    normalised(q)
}

fn slerp(a: [f64; 4], b: [f64; 4], t: f64) -> [f64; 4] {
    let (a, mut b) = (normalised(a), normalised(b));
    let mut dot: f64 = (0..4).map(|k| a[k] * b[k]).sum();
    if dot < 0.0 {
        b = b.map(|v| -v);
        dot = -dot;
    }
    if dot > 0.9995 {
        return normalised(std::array::from_fn(|k| a[k] + t * (b[k] - a[k])));
    }
    let theta = dot.clamp(-1.0, 1.0).acos();
    let (wa, wb) = (
        ((1.0 - t) * theta).sin() / theta.sin(),
        (t * theta).sin() / theta.sin(),
    );
    std::array::from_fn(|k| wa * a[k] + wb * b[k])
}

/// The pose at `ns` between the bracketing poses of `poses` (sorted by time); `None` outside
/// the stream.
pub fn pose_at(poses: &[StampedPose], ns: i64) -> Option<Pose> {
    let i = poses.partition_point(|p| p.ns < ns);
    if i < poses.len() && poses[i].ns == ns {
        return Some(poses[i].to_pose());
    }
    if i == 0 || i == poses.len() {
        return None;
    }
    let (a, b) = (&poses[i - 1], &poses[i]);
    let t = (ns - a.ns) as f64 / (b.ns - a.ns) as f64;
    Some(Pose {
        ns,
        rotation: quaternion_to_matrix(slerp(a.rotation, b.rotation, t)),
        translation: std::array::from_fn(|k| {
            a.translation[k] + t * (b.translation[k] - a.translation[k])
        }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn yaw(angle: f64) -> [f64; 4] {
        [0.0, 0.0, (angle / 2.0).sin(), (angle / 2.0).cos()]
    }

    #[test]
    fn quaternions_and_matrices_round_trip() {
        for q in [
            yaw(0.3),
            yaw(3.1),
            normalised([0.3, -0.5, 0.1, 0.2]),
            normalised([0.9, 0.1, 0.0, 0.01]),
        ] {
            let back = matrix_to_quaternion(quaternion_to_matrix(q));
            let sign = if back[3] * q[3] < 0.0 { -1.0 } else { 1.0 };
            for k in 0..4 {
                assert!((back[k] * sign - q[k]).abs() < 1e-9, "{q:?} → {back:?}");
            }
        }
    }

    #[test]
    fn interpolation_is_linear_in_position_and_angle() {
        let poses = vec![
            StampedPose {
                ns: 0,
                frame: String::new(),
                translation: [0.0, 0.0, 0.0],
                rotation: yaw(0.0),
            },
            StampedPose {
                ns: 100,
                frame: String::new(),
                translation: [10.0, -4.0, 2.0],
                rotation: yaw(1.0),
            },
        ];
        let p = pose_at(&poses, 25).unwrap();
        assert_eq!(p.translation, [2.5, -1.0, 0.5]);
        let angle = p.rotation[3].atan2(p.rotation[0]);
        assert!((angle - 0.25).abs() < 1e-9);
        assert!(pose_at(&poses, -1).is_none());
        assert!(pose_at(&poses, 101).is_none());
        assert_eq!(pose_at(&poses, 100).unwrap().translation, [10.0, -4.0, 2.0]);
    }
}
