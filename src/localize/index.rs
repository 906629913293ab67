//! A place index: the descriptors of an environment's database scans under one checkpoint,
//! with where and when each scan was taken and how a new scan must be preprocessed to be
//! compared with them. One file: a magic line, a JSON header, then the descriptors as
//! little-endian f32 rows.

use crate::data::environment::{load_all, LoadParts};
use crate::data::preprocess::ScanPreprocessing;
use crate::data::protocol::{Format, Protocol};
use crate::error::{Error, IoContext, Result};
use crate::eval::knn::Descriptors;
use crate::eval::learned::describe;
use crate::fsutil::write_atomic;
use crate::model::{backbone, checkpoint, DESCRIPTOR_DIM};
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

const MAGIC: &[u8] = b"ccl-place-index 1\n";

/// One indexed place.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Place {
    /// Run or sequence name.
    pub run: String,
    /// Timestamp as the dataset stores it (µs for PNV layouts, ns for MulRan).
    pub timestamp: i64,
    /// (northing, easting) for PNV layouts; (x, y) of the global pose for MulRan.
    pub position: [f64; 2],
}

/// Everything about an index but its descriptors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IndexHeader {
    pub backbone: String,
    /// FNV-1a of the checkpoint's bytes: queries must be described by the same weights.
    pub checkpoint_fingerprint: String,
    pub checkpoint: PathBuf,
    pub environment: String,
    pub format: Format,
    /// Points per preprocessed cloud (the protocol's).
    pub points: usize,
    /// The MulRan recipe a raw scan goes through (MulRan environments).
    pub preprocessing: Option<ScanPreprocessing>,
    pub threshold_m: f64,
    pub places: Vec<Place>,
}

/// A loaded index.
pub struct PlaceIndex {
    pub header: IndexHeader,
    pub descriptors: Descriptors,
}

/// FNV-1a (64 bit) of a file, as hex.
pub fn fingerprint(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).at(path)?;
    let h = bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    });
    Ok(format!("{h:016x}"))
}

/// What to index.
pub struct BuildOptions<'a> {
    pub checkpoint: &'a Path,
    pub protocol: &'a Path,
    pub environment: &'a str,
    /// Only these runs or sequences of the test set (default: all of it).
    pub runs: &'a [String],
}

impl PlaceIndex {
    /// Describes the test scans of an environment (its evaluation database) with a checkpoint.
    pub fn build(opts: &BuildOptions, device: &Device) -> Result<PlaceIndex> {
        let protocol = Protocol::load(opts.protocol)?;
        let spec = protocol.environment(opts.environment)?.clone();
        let single = Protocol {
            environments: vec![spec.clone()],
            ..protocol.clone()
        };
        let env = load_all(&single, LoadParts::TEST)?.remove(0);
        for r in opts.runs {
            if !env.test.runs.contains(r) {
                return Err(Error::config(
                    opts.protocol,
                    format!(
                        "environment `{}` has no test run `{r}` (runs: {})",
                        spec.name,
                        env.test.runs.join(", ")
                    ),
                ));
            }
        }
        let keep: Vec<usize> = (0..env.test.len())
            .filter(|&i| {
                opts.runs.is_empty() || opts.runs.contains(&env.test.runs[env.test.scans[i].run])
            })
            .collect();
        let meta = checkpoint::meta(opts.checkpoint)?;
        let entry = backbone(&meta.backbone)?;
        let model = checkpoint::load_descriptor(opts.checkpoint, &meta.backbone, device)?;
        let clouds: Vec<_> = keep.iter().map(|&i| env.test.clouds[i].clone()).collect();
        let descriptors = describe(&model, &clouds, entry.points, 64, device);
        let places = keep
            .iter()
            .map(|&i| {
                let s = &env.test.scans[i];
                Place {
                    run: env.test.runs[s.run].clone(),
                    timestamp: s.timestamp,
                    position: s.position,
                }
            })
            .collect();
        Ok(PlaceIndex {
            header: IndexHeader {
                backbone: meta.backbone,
                checkpoint_fingerprint: fingerprint(opts.checkpoint)?,
                checkpoint: opts.checkpoint.to_path_buf(),
                environment: spec.name.clone(),
                format: spec.format,
                points: protocol.points,
                preprocessing: (spec.format == Format::Mulran).then(|| spec.preprocessing()),
                threshold_m: spec.threshold_m,
                places,
            },
            descriptors,
        })
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let header = serde_json::to_vec(&self.header).expect("index header serialises");
        let mut bytes = MAGIC.to_vec();
        bytes.extend_from_slice(&(header.len() as u64).to_le_bytes());
        bytes.extend(header);
        for v in &self.descriptors.data {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        write_atomic(path, &bytes)
    }

    pub fn load(path: &Path) -> Result<PlaceIndex> {
        let bytes = std::fs::read(path).at(path)?;
        let bad = |m: &str| Error::format(path, m.to_string());
        let rest = bytes
            .strip_prefix(MAGIC)
            .ok_or_else(|| bad("not a place index (written by `ccl index build`)"))?;
        if rest.len() < 8 {
            return Err(bad("truncated place index"));
        }
        let n = u64::from_le_bytes(rest[..8].try_into().unwrap()) as usize;
        let rest = &rest[8..];
        if n > rest.len() {
            return Err(bad("truncated place index header"));
        }
        let header: IndexHeader = serde_json::from_slice(&rest[..n])
            .map_err(|e| Error::format(path, format!("index header: {e}")))?;
        let data: Vec<f32> = rest[n..]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        if rest[n..].len() != header.places.len() * DESCRIPTOR_DIM * 4 {
            return Err(bad(&format!(
                "{} descriptor bytes for {} places of {DESCRIPTOR_DIM} floats",
                rest[n..].len(),
                header.places.len()
            )));
        }
        Ok(PlaceIndex {
            header,
            descriptors: Descriptors::new(DESCRIPTOR_DIM, data),
        })
    }

    /// Refuses a checkpoint other than the one the index was built with.
    pub fn check_checkpoint(&self, index_path: &Path, checkpoint: &Path) -> Result<()> {
        let fp = fingerprint(checkpoint)?;
        if fp != self.header.checkpoint_fingerprint {
            return Err(Error::format(
                index_path,
                format!(
                    "built with checkpoint {} (fingerprint {}), not {} (fingerprint {fp}); rebuild the index with `ccl index build`",
                    self.header.checkpoint.display(),
                    self.header.checkpoint_fingerprint,
                    checkpoint.display()
                ),
            ));
        }
        Ok(())
    }
}
