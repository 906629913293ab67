//! The PointNetVLAD benchmark layout (Oxford RobotCar and the in-house datasets).
//!
//! Each run folder holds a training split (submaps every 10 m) and a test split; each submap is a
//! `.bin` of little-endian float64 x, y, z triples already normalised into [−1, 1], named by its
//! timestamp, and listed with its centroid in a `timestamp,northing,easting` CSV.

use crate::error::{Error, IoContext, Result};
use crate::fsutil::write_atomic_with;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Which of the two published folder conventions a benchmark root follows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PnvLayout {
    Oxford,
    Inhouse,
}

/// A split of a run: its cloud folder and its CSV.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    Training,
    Test,
}

impl PnvLayout {
    pub fn folder(self, split: Split) -> &'static str {
        match (self, split) {
            (PnvLayout::Oxford, Split::Training) => "pointcloud_20m_10overlap",
            (PnvLayout::Oxford, Split::Test) => "pointcloud_20m",
            (PnvLayout::Inhouse, Split::Training) => "pointcloud_25m_10",
            (PnvLayout::Inhouse, Split::Test) => "pointcloud_25m_25",
        }
    }

    pub fn csv(self, split: Split) -> &'static str {
        match (self, split) {
            (PnvLayout::Oxford, Split::Training) => "pointcloud_locations_20m_10overlap.csv",
            (PnvLayout::Oxford, Split::Test) => "pointcloud_locations_20m.csv",
            (PnvLayout::Inhouse, Split::Training) => "pointcloud_centroids_10.csv",
            (PnvLayout::Inhouse, Split::Test) => "pointcloud_centroids_25.csv",
        }
    }

    /// The published test regions: (group, northing, easting). A group is the prefix of the
    /// run folders it applies to ("" = every run).
    pub fn published_regions(self) -> Vec<TestRegion> {
        let r = |group: &str, northing: f64, easting: f64| TestRegion {
            group: group.to_string(),
            northing,
            easting,
            half_size_m: 150.0,
        };
        match self {
            PnvLayout::Oxford => vec![
                r("", 5735712.768124, 620084.402381),
                r("", 5735611.299219, 620540.270327),
                r("", 5735237.358209, 620543.094379),
                r("", 5734749.303802, 619932.693364),
            ],
            PnvLayout::Inhouse => vec![
                r("university", 363621.292362, 142864.19756),
                r("university", 364788.795462, 143125.746609),
                r("university", 363597.507711, 144011.414174),
                r("residential", 360895.486453, 144999.915143),
                r("residential", 362357.024536, 144894.825301),
                r("residential", 361368.907155, 145209.663042),
            ],
        }
    }

    /// Groups whose every submap is a test query and which are not used for training.
    pub fn published_test_only_groups(self) -> Vec<String> {
        match self {
            PnvLayout::Oxford => vec![],
            PnvLayout::Inhouse => vec!["business".to_string()],
        }
    }
}

/// An axis-aligned square test region: queries inside, training outside.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TestRegion {
    /// Prefix of the run names the region applies to; empty for all runs.
    #[serde(default)]
    pub group: String,
    pub northing: f64,
    pub easting: f64,
    pub half_size_m: f64,
}

impl TestRegion {
    pub fn contains(&self, run: &str, northing: f64, easting: f64) -> bool {
        run.starts_with(&self.group)
            && (northing - self.northing).abs() < self.half_size_m
            && (easting - self.easting).abs() < self.half_size_m
    }
}

/// The group of a run: the part of its name before `_run` (in-house: `business_run3` →
/// `business`), or the empty group.
pub fn run_group(run: &str) -> &str {
    run.find("_run").map_or("", |i| &run[..i])
}

/// One row of a location CSV, resolved to its cloud file.
#[derive(Clone, Debug, PartialEq)]
pub struct SubmapEntry {
    pub timestamp: i64,
    pub northing: f64,
    pub easting: f64,
    pub path: PathBuf,
}

/// Reads a run's location CSV for `split` and checks that every listed cloud exists.
pub fn read_locations(
    root: &Path,
    run: &str,
    layout: PnvLayout,
    split: Split,
) -> Result<Vec<SubmapEntry>> {
    let csv_path = root.join(run).join(layout.csv(split));
    let folder = root.join(run).join(layout.folder(split));
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(&csv_path)
        .map_err(|e| Error::csv(&csv_path, e))?;
    let headers = reader
        .headers()
        .map_err(|e| Error::csv(&csv_path, e))?
        .clone();
    let column = |name: &str| {
        headers.iter().position(|h| h == name).ok_or_else(|| {
            Error::format(
                &csv_path,
                format!(
                    "missing column `{name}` (expected timestamp,northing,easting; found {})",
                    headers.iter().collect::<Vec<_>>().join(",")
                ),
            )
        })
    };
    let (ct, cn, ce) = (
        column("timestamp")?,
        column("northing")?,
        column("easting")?,
    );
    let mut out = vec![];
    for (line, record) in reader.records().enumerate() {
        let record = record.map_err(|e| Error::csv(&csv_path, e))?;
        let field = |c: usize| record.get(c).unwrap_or("");
        let row = line + 2;
        let timestamp: i64 = field(ct).parse().map_err(|_| {
            Error::format(
                &csv_path,
                format!("line {row}: timestamp `{}` is not an integer", field(ct)),
            )
        })?;
        let number = |c: usize, what: &str| -> Result<f64> {
            let v: f64 = field(c).parse().map_err(|_| {
                Error::format(
                    &csv_path,
                    format!("line {row}: {what} `{}` is not a number", field(c)),
                )
            })?;
            if !v.is_finite() {
                return Err(Error::format(
                    &csv_path,
                    format!("line {row}: {what} is not finite"),
                ));
            }
            Ok(v)
        };
        let (northing, easting) = (number(cn, "northing")?, number(ce, "easting")?);
        let path = folder.join(format!("{timestamp}.bin"));
        if !path.is_file() {
            return Err(Error::format(
                &csv_path,
                format!(
                    "line {row}: timestamp {timestamp} has no cloud file {}",
                    path.display()
                ),
            ));
        }
        out.push(SubmapEntry {
            timestamp,
            northing,
            easting,
            path,
        });
    }
    Ok(out)
}

/// Reads a submap: exactly `points` float64 triples, all finite.
pub fn read_submap(path: &Path, points: usize) -> Result<Vec<[f32; 3]>> {
    let bytes = std::fs::read(path).at(path)?;
    let expected = points * 24;
    if bytes.len() != expected {
        return Err(Error::format(
            path,
            format!(
                "{} bytes, expected {expected} ({points} points × 3 float64){}",
                bytes.len(),
                if bytes.len() % 24 == 0 && !bytes.is_empty() {
                    format!("; the file holds {} points", bytes.len() / 24)
                } else {
                    String::new()
                }
            ),
        ));
    }
    let mut cloud = Vec::with_capacity(points);
    for (i, c) in bytes.chunks_exact(24).enumerate() {
        let v = |k: usize| f64::from_le_bytes(c[k * 8..k * 8 + 8].try_into().unwrap());
        let p = [v(0), v(1), v(2)];
        if p.iter().any(|x| !x.is_finite()) {
            return Err(Error::format(
                path,
                format!("point {i} has a non-finite coordinate"),
            ));
        }
        cloud.push([p[0] as f32, p[1] as f32, p[2] as f32]);
    }
    Ok(cloud)
}

/// Writes a submap as little-endian float64 triples (atomically).
pub fn write_submap(path: &Path, cloud: &[[f32; 3]]) -> Result<()> {
    write_atomic_with(path, |w| {
        for p in cloud {
            for v in p {
                w.write_all(&(*v as f64).to_le_bytes())?;
            }
        }
        Ok(())
    })
}

/// Writes a location CSV (atomically).
pub fn write_locations(path: &Path, rows: &[(i64, f64, f64)]) -> Result<()> {
    write_atomic_with(path, |w| {
        writeln!(w, "timestamp,northing,easting")?;
        for (t, n, e) in rows {
            writeln!(w, "{t},{n:.6},{e:.6}")?;
        }
        Ok(())
    })
}

/// The run folders of a benchmark root, sorted (as the published scripts list them).
pub fn list_runs(root: &Path) -> Result<Vec<String>> {
    let mut runs = vec![];
    for entry in std::fs::read_dir(root).at(root)? {
        let entry = entry.at(root)?;
        if entry.file_type().at(root)?.is_dir() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if !name.starts_with('.') {
                runs.push(name);
            }
        }
    }
    runs.sort();
    Ok(runs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn groups_come_from_the_run_prefix() {
        assert_eq!(run_group("business_run3"), "business");
        assert_eq!(run_group("2014-05-19-13-20-57"), "");
    }

    #[test]
    fn regions_apply_to_their_group_only() {
        let r = &PnvLayout::Inhouse.published_regions()[0];
        assert!(r.contains("university_run1", r.northing + 100.0, r.easting - 100.0));
        assert!(!r.contains("residential_run1", r.northing, r.easting));
        assert!(!r.contains("university_run1", r.northing + 151.0, r.easting));
    }
}
