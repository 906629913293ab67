//! "Where am I": a new scan, from a file in the environment's layout or from a bag, goes
//! through the environment's preprocessing and the index's checkpoint, and its nearest
//! indexed descriptors are the answer.

use super::index::{Place, PlaceIndex};
use crate::data::mulran;
use crate::data::pnv;
use crate::data::preprocess::{prepare_scan, Cloud};
use crate::data::protocol::Format;
use crate::error::{Error, Result};
use crate::eval::knn::select_best;
use crate::eval::learned::describe;
use crate::model::encoder::Encoder;
use crate::model::{backbone, checkpoint};
use crate::rng::{label, stream};
use crate::ros::mcap::{McapReader, Record};
use crate::ros::messages::PointCloud2;
use crate::ros::topics::{bag_topics, cloud_topic};
use burn::tensor::Device;
use serde::Serialize;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A scan to localise, preprocessed.
pub struct Query {
    pub name: String,
    pub timestamp: Option<i64>,
    pub cloud: Cloud,
    /// Reading, decoding and preprocessing the scan.
    pub prepare_ms: f64,
}

/// One retrieved place.
#[derive(Clone, Debug, Serialize)]
pub struct Match {
    pub rank: usize,
    /// Euclidean distance between the descriptors.
    pub distance: f32,
    #[serde(flatten)]
    pub place: Place,
}

/// The answer for one query.
#[derive(Clone, Debug, Serialize)]
pub struct Localized {
    pub query: String,
    pub timestamp: Option<i64>,
    pub matches: Vec<Match>,
    pub prepare_ms: f64,
    pub descriptor_ms: f64,
    pub search_ms: f64,
}

/// The index's model, checked against the checkpoint it was built with.
pub struct Localizer {
    pub index: PlaceIndex,
    model: Encoder,
    points: usize,
    device: Device,
}

impl Localizer {
    pub fn new(index_path: &Path, checkpoint_path: &Path, device: &Device) -> Result<Localizer> {
        let index = PlaceIndex::load(index_path)?;
        index.check_checkpoint(index_path, checkpoint_path)?;
        let model = checkpoint::load_descriptor(checkpoint_path, &index.header.backbone, device)?;
        Ok(Localizer {
            points: backbone(&index.header.backbone)?.points,
            index,
            model,
            device: device.clone(),
        })
    }

    /// The MulRan recipe on raw sensor-frame points, seeded as the loader seeds it (by
    /// sequence name and timestamp), so a scan of an indexed sequence is prepared identically.
    fn prepare_raw(
        &self,
        name: &str,
        sequence: &str,
        points: &[[f32; 3]],
        ns: i64,
    ) -> Result<Cloud> {
        let h = &self.index.header;
        let prep = h.preprocessing.unwrap_or_default();
        let mut rng = stream(0, &[label(sequence), ns as u64]);
        prepare_scan(points, h.points, &prep, &mut rng)
            .map_err(|e| Error::format(name, format!("cannot be localised: {e}")))
    }

    /// A scan file in the index environment's layout: a MulRan `<ns>.bin` (float32 × 4,
    /// sensor frame) or a PointNetVLAD submap (float64 × 3, normalised).
    pub fn query_file(&self, path: &Path) -> Result<Query> {
        let start = Instant::now();
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        let timestamp = stem.parse::<i64>().ok();
        let cloud = match self.index.header.format {
            Format::Pnv => pnv::read_submap(path, self.index.header.points)?,
            Format::Mulran => {
                let raw = mulran::read_scan(path)?;
                // `<sequence>/Ouster/<ns>.bin`
                let sequence = path
                    .parent()
                    .and_then(Path::parent)
                    .and_then(Path::file_name)
                    .and_then(|s| s.to_str())
                    .unwrap_or("");
                self.prepare_raw(
                    &path.display().to_string(),
                    sequence,
                    &raw.points,
                    timestamp.unwrap_or(0),
                )?
            }
        };
        Ok(Query {
            name: path.display().to_string(),
            timestamp,
            cloud,
            prepare_ms: start.elapsed().as_secs_f64() * 1e3,
        })
    }

    /// Answers one query: the `top` nearest indexed places.
    pub fn localize(&self, query: &Query, top: usize) -> Localized {
        let start = Instant::now();
        let d = describe(
            &self.model,
            std::slice::from_ref(&query.cloud),
            self.points,
            1,
            &self.device,
        );
        let descriptor_ms = start.elapsed().as_secs_f64() * 1e3;
        let start = Instant::now();
        let q = d.row(0);
        let db = &self.index.descriptors;
        let mut scored: Vec<(usize, f32)> = (0..db.len())
            .map(|i| {
                let r = db.row(i);
                (
                    i,
                    q.iter().zip(r).map(|(a, b)| (a - b) * (a - b)).sum::<f32>(),
                )
            })
            .collect();
        // The evaluation's ranking: smallest distance first, ties by index.
        select_best(&mut scored, top);
        let matches = scored
            .into_iter()
            .enumerate()
            .map(|(rank, (i, d2))| Match {
                rank: rank + 1,
                distance: d2.sqrt(),
                place: self.index.header.places[i].clone(),
            })
            .collect();
        Localized {
            query: query.name.clone(),
            timestamp: query.timestamp,
            matches,
            prepare_ms: query.prepare_ms,
            descriptor_ms,
            search_ms: start.elapsed().as_secs_f64() * 1e3,
        }
    }

    /// Localises every scan of a bag's PointCloud2 topic in turn, handing each answer to
    /// `answer` (a bag is streamed: memory holds one chunk and one scan). The bag's file stem
    /// stands for the sequence name, as `ccl ingest mcap` names it.
    pub fn localize_bag(
        &self,
        bag: &Path,
        topic: Option<&str>,
        top: usize,
        mut answer: impl FnMut(Localized) -> Result<()>,
    ) -> Result<usize> {
        let mut reader = McapReader::open(bag)?;
        let all = bag_topics(&mut reader, bag)?;
        let cloud = cloud_topic(bag, &all, topic)?;
        reader.only_channels(HashSet::from([cloud.channel.id]));
        let sequence = bag.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        let mut n = 0;
        while let Some(record) = reader.next_record()? {
            let Record::Message(m) = record else { continue };
            if m.channel != cloud.channel.id {
                continue;
            }
            let start = Instant::now();
            let bad = |e: String| {
                Error::format(
                    bag,
                    format!(
                        "topic `{}`, message {}: {e}",
                        cloud.channel.topic, m.sequence
                    ),
                )
            };
            let msg = PointCloud2::decode(&m.data).map_err(|e| bad(e.to_string()))?;
            let scan = msg.points().map_err(bad)?;
            let xyz: Vec<[f32; 3]> = scan.points.iter().map(|p| [p[0], p[1], p[2]]).collect();
            let ns = msg.header.stamp_ns;
            let query = Query {
                name: format!("{}:{}@{ns}", bag.display(), cloud.channel.topic),
                timestamp: Some(ns),
                cloud: self.prepare_raw(&bag.display().to_string(), sequence, &xyz, ns)?,
                prepare_ms: 0.0,
            };
            let query = Query {
                prepare_ms: start.elapsed().as_secs_f64() * 1e3,
                ..query
            };
            answer(self.localize(&query, top))?;
            n += 1;
        }
        Ok(n)
    }
}

/// The scan files named on the command line (a folder stands for the `.bin` files in it).
pub fn scan_files(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = vec![];
    for p in paths {
        if p.is_dir() {
            let mut files: Vec<PathBuf> = std::fs::read_dir(p)
                .map_err(|e| Error::io(p, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.extension().is_some_and(|x| x == "bin"))
                .collect();
            files.sort();
            out.extend(files);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}
