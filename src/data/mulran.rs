//! The raw MulRan layout (DCC, Riverside): `<seq>/Ouster/<ns>.bin` scans of little-endian
//! float32 (x, y, z, intensity) in the sensor frame, and `<seq>/global_pose.csv` with rows of
//! a nanosecond timestamp followed by a row-major 3×4 [R | t] (no header).

use crate::error::{Error, IoContext, Result};
use crate::fsutil::{write_atomic, write_atomic_with};
use std::io::Write;
use std::path::{Path, PathBuf};

/// A timestamped pose from `global_pose.csv` (rotation row-major, translation).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub ns: i64,
    pub rotation: [f64; 9],
    pub translation: [f64; 3],
}

/// A raw scan read from disk: its points with non-finite ones removed, and how many those were.
pub struct RawScan {
    pub points: Vec<[f32; 3]>,
    pub non_finite: usize,
}

pub fn scan_path(seq_dir: &Path, ns: i64) -> PathBuf {
    seq_dir.join("Ouster").join(format!("{ns}.bin"))
}

/// Reads a raw Ouster scan; non-finite points (as in non-dense clouds) are dropped and counted.
pub fn read_scan(path: &Path) -> Result<RawScan> {
    let bytes = std::fs::read(path).at(path)?;
    if bytes.len() % 16 != 0 {
        return Err(Error::format(
            path,
            format!(
                "{} bytes is not a whole number of (x, y, z, intensity) float32 points",
                bytes.len()
            ),
        ));
    }
    let mut points = Vec::with_capacity(bytes.len() / 16);
    let mut non_finite = 0;
    for c in bytes.chunks_exact(16) {
        let v = |k: usize| f32::from_le_bytes(c[k * 4..k * 4 + 4].try_into().unwrap());
        let p = [v(0), v(1), v(2)];
        if p.iter().all(|x| x.is_finite()) {
            points.push(p);
        } else {
            non_finite += 1;
        }
    }
    Ok(RawScan { points, non_finite })
}

/// A scan's file content: little-endian float32 (x, y, z, intensity) per point.
pub fn scan_bytes(points: &[[f32; 4]]) -> Vec<u8> {
    points
        .iter()
        .flatten()
        .flat_map(|v| v.to_le_bytes())
        .collect()
}

pub fn write_scan(path: &Path, points: &[[f32; 4]]) -> Result<()> {
    write_atomic(path, &scan_bytes(points))
}

/// Lists the scan timestamps of a sequence, sorted.
pub fn list_scans(seq_dir: &Path) -> Result<Vec<i64>> {
    let dir = seq_dir.join("Ouster");
    let mut out = vec![];
    for entry in std::fs::read_dir(&dir).at(&dir)? {
        let entry = entry.at(&dir)?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if let Some(stem) = name.strip_suffix(".bin") {
            let ns = stem.parse().map_err(|_| {
                Error::format(entry.path(), "scan file name is not a nanosecond timestamp")
            })?;
            out.push(ns);
        }
    }
    out.sort_unstable();
    Ok(out)
}

/// Reads `global_pose.csv`, sorted by time. Split by hand rather than with the `csv` crate:
/// the file has no header and a fixed 13 columns, and the crate's record positions skip blank
/// lines, so the line numbers in its errors would be wrong.
pub fn read_poses(seq_dir: &Path) -> Result<Vec<Pose>> {
    let path = seq_dir.join("global_pose.csv");
    let text = std::fs::read_to_string(&path).at(&path)?;
    let mut poses = vec![];
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != 13 {
            return Err(Error::format(
                &path,
                format!(
                    "line {}: {} columns, expected 13 (timestamp + 3×4 pose)",
                    i + 1,
                    fields.len()
                ),
            ));
        }
        let ns: i64 = fields[0].parse().map_err(|_| {
            Error::format(
                &path,
                format!(
                    "line {}: timestamp `{}` is not an integer",
                    i + 1,
                    fields[0]
                ),
            )
        })?;
        let mut m = [0.0f64; 12];
        for (k, f) in fields[1..].iter().enumerate() {
            m[k] = f
                .parse()
                .ok()
                .filter(|v: &f64| v.is_finite())
                .ok_or_else(|| {
                    Error::format(
                        &path,
                        format!("line {}: pose value `{f}` is not a finite number", i + 1),
                    )
                })?;
        }
        poses.push(Pose {
            ns,
            rotation: [m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]],
            translation: [m[3], m[7], m[11]],
        });
    }
    poses.sort_by_key(|p| p.ns);
    Ok(poses)
}

pub fn write_poses(path: &Path, poses: &[Pose]) -> Result<()> {
    write_atomic_with(path, |w| {
        for p in poses {
            let (r, t) = (p.rotation, p.translation);
            writeln!(
                w,
                "{},{:.9},{:.9},{:.9},{:.6},{:.9},{:.9},{:.9},{:.6},{:.9},{:.9},{:.9},{:.6}",
                p.ns, r[0], r[1], r[2], t[0], r[3], r[4], r[5], t[1], r[6], r[7], r[8], t[2]
            )?;
        }
        Ok(())
    })
}

/// The position at `ns`, linearly interpolated between the bracketing poses; `None` outside
/// the pose stream.
pub fn position_at(poses: &[Pose], ns: i64) -> Option<[f64; 3]> {
    let i = poses.partition_point(|p| p.ns < ns);
    if i < poses.len() && poses[i].ns == ns {
        return Some(poses[i].translation);
    }
    if i == 0 || i == poses.len() {
        return None;
    }
    let (a, b) = (&poses[i - 1], &poses[i]);
    let f = (ns - a.ns) as f64 / (b.ns - a.ns) as f64;
    Some([
        a.translation[0] + f * (b.translation[0] - a.translation[0]),
        a.translation[1] + f * (b.translation[1] - a.translation[1]),
        a.translation[2] + f * (b.translation[2] - a.translation[2]),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolation_and_bounds() {
        let p = |ns, x| Pose {
            ns,
            rotation: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            translation: [x, 0.0, 0.0],
        };
        let poses = vec![p(100, 0.0), p(200, 10.0)];
        assert_eq!(position_at(&poses, 150), Some([5.0, 0.0, 0.0]));
        assert_eq!(position_at(&poses, 200), Some([10.0, 0.0, 0.0]));
        assert_eq!(position_at(&poses, 99), None);
        assert_eq!(position_at(&poses, 201), None);
    }
}
