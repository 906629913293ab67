//! `ccl generate`: drives simulated vehicles through procedural towns and writes each
//! environment in the native format of the real dataset it stands in for, plus the
//! `protocol.toml` that every later command reads.
//!
//! | environment | town | sensor | written as |
//! |---|---|---|---|
//! | `oxford` | old town | SICK LMS-151 push-broom, 20 m submaps | PointNetVLAD (Oxford folders) |
//! | `dcc` | modern city blocks | Ouster OS1-64 | raw MulRan |
//! | `riverside` | river, bridges, embankments | Ouster OS1-64 | raw MulRan |
//! | `inhouse` | university / residential / business | Velodyne HDL-64E | PointNetVLAD (in-house folders) |
//!
//! Every environment is checked as it is generated: each test and validation set must have
//! something to score under its protocol (revisits older than the single-session window, query
//! runs with true neighbours in every database run), for every seed.

use super::preset::Preset;
use super::realism::Realism;
use super::sensor::{Lidar, SensorPose};
use super::style::TownKind;
use super::world::World;
use crate::data::pnv::{self, PnvLayout, Split, TestRegion};
use crate::data::preprocess::Cloud;
use crate::data::protocol::{BenchmarkId, Protocol};
use crate::error::{Error, Result};
use crate::fsutil::{replace_dir_atomic, write_atomic};
use indicatif::{ProgressBar, ProgressStyle};
use rand::Rng;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

/// The generator's version: bumped whenever what it writes for a seed changes, so results
/// made on an older benchmark are never mixed with new ones.
pub const GENERATOR_VERSION: u32 = 2;
pub const GENERATOR: &str = "ccl-synthetic";

/// What to generate.
#[derive(Clone, Debug)]
pub struct GenerateOptions {
    pub preset: Preset,
    pub out: PathBuf,
    pub seed: u64,
    pub points: usize,
    pub progress: bool,
    pub realism: Realism,
}

impl GenerateOptions {
    /// The benchmark these options generate.
    pub fn identity(&self) -> BenchmarkId {
        BenchmarkId {
            generator: GENERATOR.into(),
            version: GENERATOR_VERSION,
            preset: self.preset.name().into(),
            seed: self.seed,
            points: self.points,
            without: self.realism.off(),
        }
    }
}

/// What was generated, and how fast.
#[derive(Clone, Debug)]
pub struct GenerateReport {
    pub environments: Vec<(String, usize)>,
    pub rays: u64,
    pub seconds: f64,
}

impl GenerateReport {
    pub fn rays_per_second(&self) -> f64 {
        self.rays as f64 / self.seconds.max(1e-9)
    }
}

/// What every environment's generator shares: the seed, the sizes, the switches, a ray count.
pub struct Context {
    pub seed: u64,
    pub points: usize,
    pub progress: bool,
    pub realism: Realism,
    rays: AtomicU64,
}

impl Context {
    pub fn bar(&self, name: &str, len: usize) -> ProgressBar {
        if !self.progress {
            return ProgressBar::hidden();
        }
        let bar = ProgressBar::new(len as u64);
        bar.set_style(
            ProgressStyle::with_template(
                "{prefix:>10} [{bar:30}] {pos}/{len} sweeps {per_sec} ETA {eta}",
            )
            .unwrap()
            .progress_chars("=> "),
        );
        bar.set_prefix(name.to_string());
        bar
    }

    /// One sweep of `lidar` while it moves from `start` to `end`, among `extra` objects.
    pub fn sweep(
        &self,
        lidar: &Lidar,
        world: &World,
        extra: &[super::world::Object],
        start: &SensorPose,
        end: &SensorPose,
        rng: &mut impl Rng,
    ) -> Vec<[f32; 4]> {
        self.rays
            .fetch_add(lidar.rays_per_sweep() as u64, Ordering::Relaxed);
        lidar.sweep_moving(world, extra, start, end, rng)
    }
}

/// Generates the benchmark of `opts.preset` under `opts.out` (replacing it atomically).
pub fn generate(opts: &GenerateOptions) -> Result<GenerateReport> {
    if opts.points == 0 {
        return Err(Error::Invalid("--points must be positive".into()));
    }
    let start = Instant::now();
    let sizes = opts.preset.sizes();
    let ctx = Context {
        seed: opts.seed,
        points: opts.points,
        progress: opts.progress,
        realism: opts.realism.clone(),
        rays: AtomicU64::new(0),
    };
    let mut environments = vec![];
    let mut specs = vec![];
    replace_dir_atomic(&opts.out, |dir| {
        let (spec, n) = super::oxford::generate(&ctx, &sizes.oxford, dir)?;
        environments.push((spec.name.clone(), n));
        specs.push(spec);
        for (name, kind, s, prefix) in [
            ("dcc", TownKind::CityBlocks, &sizes.dcc, "DCC"),
            (
                "riverside",
                TownKind::Riverside,
                &sizes.riverside,
                "Riverside",
            ),
        ] {
            let (spec, n) =
                super::mulran::generate(&ctx, name, kind, s, prefix, sizes.ouster_columns, dir)?;
            environments.push((spec.name.clone(), n));
            specs.push(spec);
        }
        let (spec, n) =
            super::inhouse::generate(&ctx, &sizes.inhouse, sizes.velodyne_columns, dir)?;
        environments.push((spec.name.clone(), n));
        specs.push(spec);
        let protocol = Protocol {
            name: format!("synthetic-{}", opts.preset.name()),
            points: opts.points,
            benchmark: Some(opts.identity()),
            environments: specs,
            base_dir: PathBuf::new(),
            path: PathBuf::new(),
        };
        let without: Vec<String> = opts
            .realism
            .off()
            .iter()
            .map(|m| format!(" --without {}", m.name()))
            .collect();
        let header = format!(
            "# Synthetic multi-domain LiDAR benchmark: `ccl generate --preset {} --seed {} --points {}{}`.\n\
             # Environments in the order of the paper's 4-step protocol.\n\n",
            opts.preset.name(),
            opts.seed,
            opts.points,
            without.concat()
        );
        write_atomic(
            &dir.join("protocol.toml"),
            (header + &protocol.to_toml()).as_bytes(),
        )
    })?;
    Ok(GenerateReport {
        environments,
        rays: ctx.rays.load(Ordering::Relaxed),
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// A submap or scan of a PointNetVLAD-layout run: timestamp (µs), cloud, true position.
pub type Submap = (i64, Cloud, [f32; 3]);

/// Writes one split of a PNV run: every submap as `<timestamp>.bin` and the location CSV
/// (sensor position in the world → northing = y, easting = x, offset by `origin`). Returns
/// the (northing, easting) of the submaps in order.
pub fn write_pnv_split(
    run_dir: &Path,
    layout: PnvLayout,
    split: Split,
    submaps: Vec<Submap>,
    origin: [f64; 2],
) -> Result<Vec<[f64; 2]>> {
    let folder = run_dir.join(layout.folder(split));
    let rows: Vec<(i64, f64, f64)> = submaps
        .par_iter()
        .map(|(ts, cloud, p)| -> Result<(i64, f64, f64)> {
            pnv::write_submap(&folder.join(format!("{ts}.bin")), cloud)?;
            Ok((*ts, p[1] as f64 + origin[0], p[0] as f64 + origin[1]))
        })
        .collect::<Result<_>>()?;
    pnv::write_locations(&run_dir.join(layout.csv(split)), &rows)?;
    Ok(rows.iter().map(|r| [r.1, r.2]).collect())
}

/// `n` test regions centred on points of `route` spread along it, and `validation` more
/// regions (half size `validation_half`, less if the route has no room) centred where the
/// route is farthest from them, so the two never overlap. Regions are (northing, easting) squares in the CSV frame.
pub fn route_regions(
    route: &super::roads::Route,
    n: usize,
    half: f64,
    validation: usize,
    validation_half: f64,
    group: &str,
    origin: [f64; 2],
) -> (Vec<TestRegion>, Vec<TestRegion>) {
    let region = |p: [f32; 2], half_size_m: f64| TestRegion {
        group: group.to_string(),
        northing: p[1] as f64 + origin[0],
        easting: p[0] as f64 + origin[1],
        half_size_m,
    };
    let test: Vec<TestRegion> = (0..n)
        .map(|k| {
            let f = if n == 1 {
                0.5
            } else {
                0.2 + 0.6 * k as f32 / (n - 1) as f32
            };
            region(route.at(route.length() * f).0, half)
        })
        .collect();
    let mut validation_regions: Vec<TestRegion> = vec![];
    for _ in 0..validation {
        // The route point farthest (Chebyshev) from every region so far, away from the ends.
        let samples = 400;
        let best = (samples / 10..samples * 9 / 10)
            .map(|i| route.at(route.length() * i as f32 / samples as f32).0)
            .map(|p| {
                let far = test
                    .iter()
                    .chain(&validation_regions)
                    .map(|r| {
                        let (n, e) = (p[1] as f64 + origin[0], p[0] as f64 + origin[1]);
                        (n - r.northing).abs().max((e - r.easting).abs())
                            - r.half_size_m
                            - validation_half
                    })
                    .fold(f64::INFINITY, f64::min);
                (far, p)
            })
            .max_by(|a, b| a.0.total_cmp(&b.0));
        // Kept 10 m clear of the other regions, shrunk if the route has no room for it.
        if let Some((far, p)) = best {
            let half = validation_half + (far - 10.0).min(0.0);
            if half >= 15.0 {
                validation_regions.push(region(p, half));
            }
        }
    }
    (test, validation_regions)
}

/// One run of a multi-session held-out set as written: its name, the positions of its
/// submaps and which of them are queries.
pub struct HeldOutRun {
    pub name: String,
    pub positions: Vec<[f64; 2]>,
    pub query: Vec<bool>,
}

/// Refuses a multi-session set in which some ordered pair of runs of one group has no query
/// with a true neighbour: every pair the protocol scores must have something to score.
pub fn check_multi_session(
    env: &str,
    what: &str,
    runs: &[HeldOutRun],
    threshold_m: f64,
) -> Result<()> {
    use crate::data::environment::Session;
    let mut positions = vec![];
    let mut sessions = vec![];
    for HeldOutRun {
        name,
        positions: pos,
        query,
    } in runs
    {
        let start = positions.len();
        positions.extend_from_slice(pos);
        sessions.push(Session {
            run: sessions.len(),
            group: pnv::run_group(name).to_string(),
            database: (start..positions.len()).collect(),
            queries: (start..positions.len())
                .filter(|&i| query[i - start])
                .collect(),
        });
    }
    for (db, q, n) in crate::eval::recall::scorable_pairs(&positions, &sessions, threshold_m) {
        if n == 0 {
            return Err(Error::Invalid(format!(
                "generating `{env}`: no {what} query of run {} has a true neighbour within {threshold_m} m in run {} (try another --seed, and report it)",
                runs[q].name, runs[db].name
            )));
        }
    }
    Ok(())
}
