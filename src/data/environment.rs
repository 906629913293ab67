//! An environment loaded from a protocol entry: preprocessed training and test clouds, their
//! positions, and the evaluation protocol that scores the test set.
//!
//! PNV-layout environments are read as published (submaps already preprocessed); MulRan-layout
//! environments are preprocessed from raw scans on first load and cached, so later loads only
//! read the cache.

pub use super::matches::Session;
use super::matches::{revisits, scorable_pairs};
use super::mulran;
use super::pnv::{self, Split};
use super::preprocess::{prepare_scan, Cloud, ScanPreprocessing};
use super::protocol::{EnvironmentSpec, Format, Protocol};
use crate::error::{Error, Result};
use crate::fsutil::write_atomic_with;
use crate::rng::{label, mix, stream};
use rayon::prelude::*;
use std::io::Write;
use std::path::{Path, PathBuf};

/// One scan of a set: which run (or sequence) it belongs to, when, and where.
#[derive(Clone, Debug, PartialEq)]
pub struct ScanRecord {
    pub run: usize,
    /// Timestamp as stored (µs for PNV layouts, ns for MulRan).
    pub timestamp: i64,
    pub seconds: f64,
    /// (northing, easting) for PNV layouts; (x, y) of the global pose for MulRan.
    pub position: [f64; 2],
}

/// A set of preprocessed clouds with their records.
#[derive(Clone, Debug, Default)]
pub struct ScanSet {
    pub runs: Vec<String>,
    pub scans: Vec<ScanRecord>,
    pub clouds: Vec<Cloud>,
}

impl ScanSet {
    pub fn len(&self) -> usize {
        self.scans.len()
    }

    pub fn is_empty(&self) -> bool {
        self.scans.is_empty()
    }

    pub fn positions(&self) -> Vec<[f64; 2]> {
        self.scans.iter().map(|s| s.position).collect()
    }
}

/// How a test set is scored (REFERENCE §2).
#[derive(Clone, Debug, PartialEq)]
pub enum EvalProtocol {
    /// Every ordered pair of runs (database i, queries j), i ≠ j, within a group.
    MultiSession {
        threshold_m: f64,
        sessions: Vec<Session>,
    },
    /// Each sequence against its own past, at least `exclude_recent_s` older.
    SingleSession {
        threshold_m: f64,
        exclude_recent_s: f64,
        sequences: Vec<Vec<usize>>,
    },
}

impl EvalProtocol {
    pub fn name(&self) -> &'static str {
        match self {
            EvalProtocol::MultiSession { .. } => "multi-session",
            EvalProtocol::SingleSession { .. } => "single-session",
        }
    }

    pub fn threshold_m(&self) -> f64 {
        match self {
            EvalProtocol::MultiSession { threshold_m, .. }
            | EvalProtocol::SingleSession { threshold_m, .. } => *threshold_m,
        }
    }

    /// Whether test scan `i` is used as a query.
    pub fn query_mask(&self, n: usize) -> Vec<bool> {
        let mut mask = vec![false; n];
        match self {
            EvalProtocol::MultiSession { sessions, .. } => {
                for s in sessions {
                    for &q in &s.queries {
                        mask[q] = true;
                    }
                }
            }
            EvalProtocol::SingleSession { sequences, .. } => {
                for s in sequences {
                    for &q in s {
                        mask[q] = true;
                    }
                }
            }
        }
        mask
    }
}

/// Counted, non-fatal problems met while loading.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LoadWarnings {
    /// Scans dropped because preprocessing left no points.
    pub empty_after_preprocessing: usize,
    /// Scans dropped because their timestamp lies outside the pose stream.
    pub outside_pose_stream: usize,
    /// Non-finite points dropped from raw scans.
    pub non_finite_points: usize,
}

impl LoadWarnings {
    pub fn lines(&self, env: &str) -> Vec<String> {
        let mut out = vec![];
        if self.empty_after_preprocessing > 0 {
            out.push(format!(
                "warning: {env}: skipped {} scans left empty by preprocessing",
                self.empty_after_preprocessing
            ));
        }
        if self.outside_pose_stream > 0 {
            out.push(format!(
                "warning: {env}: skipped {} scans outside the pose stream",
                self.outside_pose_stream
            ));
        }
        if self.non_finite_points > 0 {
            out.push(format!(
                "warning: {env}: dropped {} non-finite points",
                self.non_finite_points
            ));
        }
        out
    }

    fn add(&mut self, o: &LoadWarnings) {
        self.empty_after_preprocessing += o.empty_after_preprocessing;
        self.outside_pose_stream += o.outside_pose_stream;
        self.non_finite_points += o.non_finite_points;
    }
}

/// A loaded environment.
#[derive(Clone, Debug)]
pub struct Environment {
    pub spec: EnvironmentSpec,
    pub training: ScanSet,
    pub test: ScanSet,
    pub eval: EvalProtocol,
    /// The held-out validation split (empty when the protocol names none or it was not loaded).
    pub validation: ScanSet,
    pub validation_eval: EvalProtocol,
    pub warnings: LoadWarnings,
}

/// Which parts to load.
#[derive(Clone, Copy, Debug)]
pub struct LoadParts {
    pub training: bool,
    pub test: bool,
    pub validation: bool,
}

impl LoadParts {
    pub const ALL: LoadParts = LoadParts {
        training: true,
        test: true,
        validation: false,
    };
    pub const TEST: LoadParts = LoadParts {
        training: false,
        test: true,
        validation: false,
    };
    /// Training data alone (a bundle's memory is read from it).
    pub const TRAINING: LoadParts = LoadParts {
        training: true,
        test: false,
        validation: false,
    };
    /// Training and validation data, for a sweep that must not see the test sets.
    pub const VALIDATION: LoadParts = LoadParts {
        training: true,
        test: false,
        validation: true,
    };
}

/// Which held-out split scores a model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeldOut {
    Test,
    Validation,
}

impl Environment {
    /// The scans and evaluation protocol of `split`.
    pub fn held_out(&self, split: HeldOut) -> (&ScanSet, &EvalProtocol) {
        match split {
            HeldOut::Test => (&self.test, &self.eval),
            HeldOut::Validation => (&self.validation, &self.validation_eval),
        }
    }
}

/// Refuses a held-out set with nothing to score: a table would show 0.0 for it.
fn check_scorable(
    protocol: &Protocol,
    env: &str,
    what: &str,
    set: &ScanSet,
    eval: &EvalProtocol,
) -> Result<()> {
    let positions = set.positions();
    let reason = match eval {
        EvalProtocol::MultiSession {
            threshold_m,
            sessions,
        } => {
            let pairs = scorable_pairs(&positions, sessions, *threshold_m);
            if pairs.iter().any(|p| p.2 > 0) {
                return Ok(());
            }
            if pairs.is_empty() {
                format!(
                    "fewer than two {what} runs in any group, so no (database, query) pair of runs"
                )
            } else {
                format!(
                    "no {what} query has a true neighbour within {threshold_m} m in another run of its group"
                )
            }
        }
        EvalProtocol::SingleSession {
            threshold_m,
            exclude_recent_s,
            sequences,
        } => {
            let seconds: Vec<f64> = set.scans.iter().map(|s| s.seconds).collect();
            if sequences.iter().any(|seq| {
                !revisits(&positions, &seconds, seq, *threshold_m, *exclude_recent_s).is_empty()
            }) {
                return Ok(());
            }
            format!(
                "no {what} scan has a scan at least {exclude_recent_s} s older within {threshold_m} m (no revisit to score)"
            )
        }
    };
    Err(Error::config(
        &protocol.path,
        format!("environment `{env}`: nothing to score in its {what} set: {reason}"),
    ))
}

impl Environment {
    pub fn load(
        protocol: &Protocol,
        spec: &EnvironmentSpec,
        parts: LoadParts,
    ) -> Result<Environment> {
        let root = protocol.root(spec);
        if !root.is_dir() {
            return Err(Error::config(
                &protocol.path,
                format!(
                    "environment `{}`: data folder {} does not exist (generate it with `ccl generate` or fix `root`)",
                    spec.name,
                    root.display()
                ),
            ));
        }
        let env = match spec.format {
            Format::Pnv => load_pnv(protocol, spec, &root, parts),
            Format::Mulran => load_mulran(protocol, spec, &root, parts),
        }?;
        if parts.test {
            check_scorable(protocol, &spec.name, "test", &env.test, &env.eval)?;
        }
        if parts.validation {
            if !spec.has_validation() {
                return Err(Error::config(
                    &protocol.path,
                    format!(
                        "environment `{}`: no validation split (`validation_runs` or `validation_sequences`)",
                        spec.name
                    ),
                ));
            }
            check_scorable(
                protocol,
                &spec.name,
                "validation",
                &env.validation,
                &env.validation_eval,
            )?;
        }
        Ok(env)
    }
}

fn load_pnv(
    protocol: &Protocol,
    spec: &EnvironmentSpec,
    root: &Path,
    parts: LoadParts,
) -> Result<Environment> {
    let layout = spec.layout.expect("validated");
    let all_runs = pnv::list_runs(root)?;
    let test_only = spec
        .test_only_groups
        .clone()
        .unwrap_or_else(|| layout.published_test_only_groups());
    let regions = spec
        .test_regions
        .clone()
        .unwrap_or_else(|| layout.published_regions());
    let check = |runs: &Option<Vec<String>>| -> Result<Option<Vec<String>>> {
        if let Some(list) = runs {
            if let Some(missing) = list.iter().find(|r| !all_runs.contains(r)) {
                return Err(Error::config(
                    &protocol.path,
                    format!(
                        "environment `{}`: run `{missing}` not found in {}",
                        spec.name,
                        root.display()
                    ),
                ));
            }
        }
        Ok(runs.clone())
    };
    let validation_runs = check(&spec.validation_runs)?.unwrap_or_default();
    let held_out = |r: &String| validation_runs.contains(r);
    let training_runs = check(&spec.training_runs)?.unwrap_or_else(|| {
        all_runs
            .iter()
            .filter(|r| !test_only.iter().any(|g| pnv::run_group(r) == g) && !held_out(r))
            .cloned()
            .collect()
    });
    let test_runs = check(&spec.test_runs)?
        .unwrap_or_else(|| all_runs.iter().filter(|r| !held_out(r)).cloned().collect());
    let validation_regions = spec.validation_regions.clone().unwrap_or_default();
    let in_region = |run: &str, n: f64, e: f64| regions.iter().any(|r| r.contains(run, n, e));
    let in_validation_region =
        |run: &str, n: f64, e: f64| validation_regions.iter().any(|r| r.contains(run, n, e));

    let mut training = ScanSet::default();
    if parts.training {
        for run in &training_runs {
            let entries: Vec<_> = pnv::read_locations(root, run, layout, Split::Training)?
                .into_iter()
                .filter(|e| {
                    !in_region(run, e.northing, e.easting)
                        && !in_validation_region(run, e.northing, e.easting)
                })
                .collect();
            append_pnv(&mut training, run, entries, protocol.points)?;
        }
    }
    // Sessions of a held-out set: every submap of a run is in the database, those that
    // `is_query` accepts are its queries.
    let sessions = |runs: &[String], is_query: &dyn Fn(&str, f64, f64) -> bool| {
        let mut set = ScanSet::default();
        let mut sessions = vec![];
        for run in runs {
            let entries = pnv::read_locations(root, run, layout, Split::Test)?;
            let start = set.len();
            let queries = entries
                .iter()
                .enumerate()
                .filter(|(_, e)| is_query(run, e.northing, e.easting))
                .map(|(i, _)| start + i)
                .collect();
            let n = entries.len();
            append_pnv(&mut set, run, entries, protocol.points)?;
            sessions.push(Session {
                run: set.runs.len() - 1,
                group: pnv::run_group(run).to_string(),
                database: (start..start + n).collect(),
                queries,
            });
        }
        Result::Ok((
            set,
            EvalProtocol::MultiSession {
                threshold_m: spec.threshold_m,
                sessions,
            },
        ))
    };
    let (test, eval) = if parts.test {
        sessions(&test_runs, &|run, n, e| {
            test_only.iter().any(|g| pnv::run_group(run) == g) || in_region(run, n, e)
        })?
    } else {
        sessions(&[], &|_, _, _| false)?
    };
    let (validation, validation_eval) = if parts.validation {
        sessions(&validation_runs, &|run, n, e| {
            validation_regions.is_empty() || in_validation_region(run, n, e)
        })?
    } else {
        sessions(&[], &|_, _, _| false)?
    };
    Ok(Environment {
        spec: spec.clone(),
        training,
        test,
        eval,
        validation,
        validation_eval,
        warnings: LoadWarnings::default(),
    })
}

fn append_pnv(
    set: &mut ScanSet,
    run: &str,
    entries: Vec<pnv::SubmapEntry>,
    points: usize,
) -> Result<()> {
    let run_index = set.runs.len();
    set.runs.push(run.to_string());
    let clouds: Vec<Cloud> = entries
        .par_iter()
        .map(|e| pnv::read_submap(&e.path, points))
        .collect::<Result<_>>()?;
    for e in &entries {
        set.scans.push(ScanRecord {
            run: run_index,
            timestamp: e.timestamp,
            seconds: e.timestamp as f64 * 1e-6,
            position: [e.northing, e.easting],
        });
    }
    set.clouds.extend(clouds);
    Ok(())
}

fn load_mulran(
    protocol: &Protocol,
    spec: &EnvironmentSpec,
    root: &Path,
    parts: LoadParts,
) -> Result<Environment> {
    let mut warnings = LoadWarnings::default();
    let cache_dir = spec
        .cache_dir
        .as_ref()
        .map(|c| {
            if c.is_absolute() {
                c.clone()
            } else {
                protocol.base_dir.join(c)
            }
        })
        .unwrap_or_else(|| root.join(".ccl-cache"));
    let mut load = |names: &[String]| -> Result<(ScanSet, Vec<Vec<usize>>)> {
        let mut set = ScanSet::default();
        let mut sequences = vec![];
        for name in names {
            let seq_dir = root.join(name);
            let (records, clouds, w) =
                load_sequence(&seq_dir, name, spec, protocol.points, &cache_dir)?;
            warnings.add(&w);
            let start = set.len();
            let run = set.runs.len();
            set.runs.push(name.clone());
            set.scans.extend(records.into_iter().map(|mut r| {
                r.run = run;
                r
            }));
            set.clouds.extend(clouds);
            sequences.push((start..set.len()).collect());
        }
        Ok((set, sequences))
    };
    let training = if parts.training {
        load(spec.training_sequences.as_deref().unwrap_or_default())?.0
    } else {
        ScanSet::default()
    };
    let (test, sequences) = if parts.test {
        load(spec.test_sequences.as_deref().unwrap_or_default())?
    } else {
        (ScanSet::default(), vec![])
    };
    let (validation, validation_sequences) = if parts.validation {
        load(spec.validation_sequences.as_deref().unwrap_or_default())?
    } else {
        (ScanSet::default(), vec![])
    };
    let single = |sequences| EvalProtocol::SingleSession {
        threshold_m: spec.threshold_m,
        exclude_recent_s: spec.exclude_recent_s(),
        sequences,
    };
    Ok(Environment {
        spec: spec.clone(),
        training,
        test,
        eval: single(sequences),
        validation,
        validation_eval: single(validation_sequences),
        warnings,
    })
}

const CACHE_MAGIC: &[u8; 8] = b"CCLSCAN1";

/// Reads one raw sequence: poses, spacing filter, then preprocessed clouds from the cache (or
/// computed and cached).
fn load_sequence(
    seq_dir: &Path,
    name: &str,
    spec: &EnvironmentSpec,
    points: usize,
    cache_dir: &Path,
) -> Result<(Vec<ScanRecord>, Vec<Cloud>, LoadWarnings)> {
    let mut warnings = LoadWarnings::default();
    let poses = mulran::read_poses(seq_dir)?;
    let stamps = mulran::list_scans(seq_dir)?;
    let spacing = spec.scan_spacing_m.unwrap_or(0.0);
    let mut kept: Vec<(i64, [f64; 2])> = vec![];
    for ns in stamps {
        let Some(t) = mulran::position_at(&poses, ns) else {
            warnings.outside_pose_stream += 1;
            continue;
        };
        let p = [t[0], t[1]];
        if spacing > 0.0 {
            if let Some(&(_, last)) = kept.last() {
                if super::spatial::distance(last, p) < spacing {
                    continue;
                }
            }
        }
        kept.push((ns, p));
    }
    if kept.is_empty() && warnings.outside_pose_stream > 0 {
        return Err(Error::format(
            seq_dir.join("global_pose.csv"),
            "no scan timestamp lies within the pose stream",
        ));
    }
    let prep = spec.preprocessing();
    let key = cache_key(&kept, points, &prep);
    let cache = cache_dir.join(format!("{name}-{key:016x}.bin"));
    let prepared: Vec<Option<Cloud>> = match read_cache(&cache, kept.len(), points) {
        Some(c) => c,
        None => {
            let computed: Vec<(Option<Cloud>, usize)> = kept
                .par_iter()
                .map(|&(ns, _)| -> Result<(Option<Cloud>, usize)> {
                    let path = mulran::scan_path(seq_dir, ns);
                    let raw = mulran::read_scan(&path)?;
                    let mut rng = stream(0, &[label(name), ns as u64]);
                    Ok((
                        prepare_scan(&raw.points, points, &prep, &mut rng).ok(),
                        raw.non_finite,
                    ))
                })
                .collect::<Result<_>>()?;
            warnings.non_finite_points += computed.iter().map(|c| c.1).sum::<usize>();
            let clouds: Vec<Option<Cloud>> = computed.into_iter().map(|c| c.0).collect();
            write_cache(&cache, &clouds)?;
            clouds
        }
    };
    let mut records = vec![];
    let mut clouds = vec![];
    for ((ns, p), c) in kept.into_iter().zip(prepared) {
        match c {
            Some(c) => {
                records.push(ScanRecord {
                    run: 0,
                    timestamp: ns,
                    seconds: ns as f64 * 1e-9,
                    position: p,
                });
                clouds.push(c);
            }
            None => warnings.empty_after_preprocessing += 1,
        }
    }
    Ok((records, clouds, warnings))
}

fn cache_key(kept: &[(i64, [f64; 2])], points: usize, prep: &ScanPreprocessing) -> u64 {
    let mut h = mix(points as u64 ^ label(&format!("{prep:?}")));
    for (ns, _) in kept {
        h = mix(h ^ *ns as u64);
    }
    h
}

fn read_cache(path: &PathBuf, n: usize, points: usize) -> Option<Vec<Option<Cloud>>> {
    let bytes = std::fs::read(path).ok()?;
    if bytes.len() < 16 || &bytes[..8] != CACHE_MAGIC {
        return None;
    }
    let count = u64::from_le_bytes(bytes[8..16].try_into().ok()?) as usize;
    if count != n {
        return None;
    }
    let mut out = Vec::with_capacity(n);
    let mut at = 16;
    for _ in 0..n {
        let flag = *bytes.get(at)?;
        at += 1;
        if flag == 0 {
            out.push(None);
            continue;
        }
        let len = points * 12;
        let chunk = bytes.get(at..at + len)?;
        at += len;
        out.push(Some(
            chunk
                .chunks_exact(12)
                .map(|c| {
                    let v = |k: usize| f32::from_le_bytes(c[k * 4..k * 4 + 4].try_into().unwrap());
                    [v(0), v(1), v(2)]
                })
                .collect(),
        ));
    }
    (at == bytes.len()).then_some(out)
}

fn write_cache(path: &Path, clouds: &[Option<Cloud>]) -> Result<()> {
    write_atomic_with(path, |w| {
        w.write_all(CACHE_MAGIC)?;
        w.write_all(&(clouds.len() as u64).to_le_bytes())?;
        for c in clouds {
            match c {
                None => w.write_all(&[0])?,
                Some(c) => {
                    w.write_all(&[1])?;
                    for p in c {
                        for v in p {
                            w.write_all(&v.to_le_bytes())?;
                        }
                    }
                }
            }
        }
        Ok(())
    })
    .or_else(|e| match &e {
        // A read-only dataset folder still loads; it is just not cached.
        Error::Io { cause, .. } if cause.kind() == std::io::ErrorKind::PermissionDenied => Ok(()),
        _ => Err(e),
    })
}

/// Loads every environment of a protocol, in order.
pub fn load_all(protocol: &Protocol, parts: LoadParts) -> Result<Vec<Environment>> {
    protocol
        .environments
        .iter()
        .map(|spec| Environment::load(protocol, spec, parts))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cache_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.bin");
        let clouds = vec![Some(vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]), None];
        write_cache(&path, &clouds).unwrap();
        assert_eq!(read_cache(&path, 2, 2), Some(clouds));
        assert_eq!(read_cache(&path, 3, 2), None);
    }
}
