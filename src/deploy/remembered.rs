//! The replay memory as data of its own: the clouds and positions of every remembered pair,
//! per site, so that a deployed model can review its old sites without their datasets. A
//! [`MemoryBank`] names pairs by scan indices into each environment's training set; here each
//! site's scans are exactly its pairs' (anchor, positive, anchor, positive, …) and the bank's
//! indices point into them, so the sites become environments a continual step trains beside.

use crate::data::environment::{Environment, EvalProtocol, LoadWarnings, ScanSet};
use crate::data::matches::Session;
use crate::data::preprocess::Cloud;
use crate::data::protocol::{EnvironmentSpec, Format};
use crate::error::{Error, IoContext, Result};
use crate::fsutil::write_atomic;
use crate::learn::memory::{MemoryBank, MemoryPair};
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The bank's file in a bundle.
pub const BANK_FILE: &str = "memory.json";
/// The remembered clouds and positions in a bundle.
pub const SCANS_FILE: &str = "memory.safetensors";

/// What a site is scored and paired by: the thresholds of its protocol entry.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Site {
    pub name: String,
    /// A retrieval within this distance is correct.
    pub threshold_m: f64,
    /// Training positives lie within this distance.
    pub positive_m: f64,
    /// Training non-negatives lie within this distance.
    pub non_negative_m: f64,
}

impl Site {
    pub fn of(spec: &EnvironmentSpec) -> Site {
        Site {
            name: spec.name.clone(),
            threshold_m: spec.threshold_m,
            positive_m: spec.positive_m,
            non_negative_m: spec.non_negative_m(),
        }
    }
}

/// A memory bank with its pairs' scans: `scans[e]` are site `e`'s, two per pair.
#[derive(Clone, Debug)]
pub struct Remembered {
    pub bank: MemoryBank,
    pub scans: Vec<ScanSet>,
}

impl Remembered {
    /// The scans `bank` names, out of each environment's training set (`training[e]`), every
    /// pair's anchor and positive in turn; the bank re-indexed into them.
    pub fn gather(bank: &MemoryBank, training: &[&ScanSet]) -> Remembered {
        let mut scans = vec![ScanSet::default(); training.len()];
        let mut pairs = Vec::with_capacity(bank.pairs.len());
        for p in &bank.pairs {
            let (from, to) = (training[p.environment], &mut scans[p.environment]);
            let anchor = to.len();
            for i in [p.anchor, p.positive] {
                to.scans.push(from.scans[i].clone());
                to.clouds.push(from.clouds[i].clone());
            }
            pairs.push(MemoryPair {
                anchor,
                positive: anchor + 1,
                ..*p
            });
        }
        for s in &mut scans {
            s.runs = vec!["memory".into()];
            for r in &mut s.scans {
                r.run = 0;
            }
        }
        Remembered {
            bank: MemoryBank {
                pairs,
                ..bank.clone()
            },
            scans,
        }
    }

    /// Site `e` as an environment to train beside: its remembered scans as the training set,
    /// nothing held out.
    pub fn environment(&self, e: usize, site: &Site) -> Environment {
        let nothing = EvalProtocol::SingleSession {
            threshold_m: site.threshold_m,
            exclude_recent_s: 0.0,
            sequences: vec![],
        };
        site_environment(site, self.scans[e].clone(), ScanSet::default(), nothing)
    }

    /// Site `e`'s pairs as a retrieval test, the proxy for held-out data a deployed model no
    /// longer has: each anchor queries the site's positives, correct within `threshold_m`.
    pub fn proxy_test(&self, e: usize, site: &Site) -> Environment {
        let pairs = self.bank.pairs.iter().filter(|p| p.environment == e);
        let (queries, database) = pairs.map(|p| (p.anchor, p.positive)).unzip();
        // Two runs, as the multi-session protocol pairs them: the positives as the database
        // of one, the anchors as the queries of the other.
        let session = |run, database, queries| Session {
            run,
            group: String::new(),
            database,
            queries,
        };
        let eval = EvalProtocol::MultiSession {
            threshold_m: site.threshold_m,
            sessions: vec![session(0, database, vec![]), session(1, vec![], queries)],
        };
        site_environment(site, ScanSet::default(), self.scans[e].clone(), eval)
    }

    /// Writes the bank and the scans into the folder `dir`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        self.bank.save(&dir.join(BANK_FILE))?;
        let path = dir.join(SCANS_FILE);
        let mut tensors: Vec<(String, Vec<u8>, Dtype, Vec<usize>)> = vec![];
        for (e, set) in self.scans.iter().enumerate() {
            let points = set.clouds.first().map_or(0, Vec::len);
            if let Some(c) = set.clouds.iter().find(|c| c.len() != points) {
                return Err(Error::Invalid(format!(
                    "remembered clouds of site {e} differ in size ({points} and {} points)",
                    c.len()
                )));
            }
            let clouds: Vec<u8> = set
                .clouds
                .iter()
                .flatten()
                .flatten()
                .flat_map(|v| v.to_le_bytes())
                .collect();
            let positions: Vec<u8> = set
                .scans
                .iter()
                .flat_map(|s| s.position)
                .flat_map(|v| v.to_le_bytes())
                .collect();
            tensors.push((
                format!("{e}.clouds"),
                clouds,
                Dtype::F32,
                vec![set.len(), points, 3],
            ));
            tensors.push((
                format!("{e}.positions"),
                positions,
                Dtype::F64,
                vec![set.len(), 2],
            ));
        }
        let views = tensors
            .iter()
            .map(|(name, bytes, dtype, shape)| {
                let view = TensorView::new(*dtype, shape.clone(), bytes)
                    .map_err(|e| Error::format(&path, e.to_string()))?;
                Ok((name.clone(), view))
            })
            .collect::<Result<Vec<_>>>()?;
        let bytes =
            safetensors::serialize(views, None).map_err(|e| Error::format(&path, e.to_string()))?;
        write_atomic(&path, &bytes)
    }

    /// Reads what [`Remembered::save`] wrote for `sites` sites.
    pub fn load(dir: &Path, sites: usize) -> Result<Remembered> {
        let bank = MemoryBank::load(&dir.join(BANK_FILE))?;
        let path = dir.join(SCANS_FILE);
        let bytes = std::fs::read(&path).at(&path)?;
        let file = SafeTensors::deserialize(&bytes)
            .map_err(|e| Error::format(&path, format!("not a safetensors file: {e}")))?;
        let bad = |m: String| Error::format(&path, m);
        let tensor = |name: String, dtype: Dtype, dims: usize| {
            let t = file
                .tensor(&name)
                .map_err(|_| bad(format!("no tensor `{name}`")))?;
            if t.dtype() != dtype || t.shape().len() != dims {
                return Err(bad(format!("`{name}` is not a {dims}-d {dtype:?} tensor")));
            }
            Ok(t)
        };
        let mut scans = Vec::with_capacity(sites);
        for e in 0..sites {
            let clouds = tensor(format!("{e}.clouds"), Dtype::F32, 3)?;
            let positions = tensor(format!("{e}.positions"), Dtype::F64, 2)?;
            let [n, points, _] = clouds.shape()[..] else {
                unreachable!("checked: three dimensions")
            };
            if positions.shape() != [n, 2] || clouds.shape()[2] != 3 {
                return Err(bad(format!("site {e}'s clouds and positions do not agree")));
            }
            let floats: Vec<f32> = clouds
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                .collect();
            let places: Vec<f64> = positions
                .data()
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
                .collect();
            let clouds: Vec<Cloud> = match points {
                0 => vec![vec![]; n],
                _ => floats
                    .chunks_exact(points * 3)
                    .map(|c| c.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect())
                    .collect(),
            };
            let records = places
                .chunks_exact(2)
                .map(|p| crate::data::environment::ScanRecord {
                    run: 0,
                    timestamp: 0,
                    seconds: 0.0,
                    position: [p[0], p[1]],
                })
                .collect();
            scans.push(ScanSet {
                runs: vec!["memory".into()],
                scans: records,
                clouds,
            });
        }
        for p in &bank.pairs {
            let held = scans.get(p.environment).map_or(0, ScanSet::len);
            if p.anchor >= held || p.positive >= held {
                return Err(Error::format(
                    dir.join(BANK_FILE),
                    format!(
                        "a pair of site {} names scans the memory does not hold",
                        p.environment
                    ),
                ));
            }
        }
        Ok(Remembered { bank, scans })
    }
}

/// An environment of `site`'s thresholds with these scans, scored by `eval` (on the test set;
/// the validation split is empty).
pub fn site_environment(
    site: &Site,
    training: ScanSet,
    test: ScanSet,
    eval: EvalProtocol,
) -> Environment {
    let mut spec = EnvironmentSpec::new(&site.name, Format::Mulran, ".");
    spec.threshold_m = site.threshold_m;
    spec.positive_m = site.positive_m;
    spec.non_negative_m = Some(site.non_negative_m);
    Environment {
        spec,
        training,
        test,
        validation: ScanSet::default(),
        validation_eval: eval.clone(),
        eval,
        warnings: LoadWarnings::default(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::environment::ScanRecord;

    fn set(clouds: usize, points: usize) -> ScanSet {
        ScanSet {
            runs: vec!["r".into()],
            scans: (0..clouds)
                .map(|i| ScanRecord {
                    run: 0,
                    timestamp: i as i64,
                    seconds: i as f64,
                    position: [i as f64 * 3.0, -(i as f64)],
                })
                .collect(),
            clouds: (0..clouds)
                .map(|i| (0..points).map(|p| [i as f32, p as f32, 0.5]).collect())
                .collect(),
        }
    }

    #[test]
    fn the_memory_round_trips_and_an_empty_one_too() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (set(5, 4), set(3, 4));
        let pair = |environment, anchor, positive| MemoryPair {
            environment,
            anchor,
            positive,
            score: None,
        };
        let bank = MemoryBank {
            capacity: 4,
            pairs: vec![pair(1, 2, 0), pair(0, 4, 3), pair(0, 1, 1)],
            seen: vec![],
        };
        let r = Remembered::gather(&bank, &[&a, &b]);
        assert_eq!(r.scans[0].len(), 4);
        assert_eq!(
            r.scans[1].clouds,
            vec![b.clouds[2].clone(), b.clouds[0].clone()]
        );
        assert_eq!(r.bank.pairs[1], pair(0, 0, 1));
        assert_eq!(r.bank.pairs[2], pair(0, 2, 3));
        r.save(dir.path()).unwrap();
        let back = Remembered::load(dir.path(), 2).unwrap();
        assert_eq!(back.bank, r.bank);
        for (x, y) in back.scans.iter().zip(&r.scans) {
            assert_eq!(x.clouds, y.clouds);
            assert_eq!(x.positions(), y.positions());
        }
        let empty = Remembered::gather(&MemoryBank::new(4), &[&a, &b]);
        empty.save(dir.path()).unwrap();
        let back = Remembered::load(dir.path(), 2).unwrap();
        assert!(back.bank.pairs.is_empty() && back.scans.iter().all(ScanSet::is_empty));
    }
}
