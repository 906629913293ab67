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

use super::context::Context;
use super::preset::Preset;
use super::realism::Realism;
use super::style::TownKind;
use crate::data::protocol::{BenchmarkId, Protocol};
use crate::error::{Error, Result};
use crate::fsutil::{replace_dir_atomic, write_atomic};
use std::path::PathBuf;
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
            without: self
                .realism
                .off()
                .iter()
                .map(|m| m.name().to_string())
                .collect(),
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

/// Generates the benchmark of `opts.preset` under `opts.out` (replacing it atomically).
pub fn generate(opts: &GenerateOptions) -> Result<GenerateReport> {
    if opts.points == 0 {
        return Err(Error::Invalid("--points must be positive".into()));
    }
    let start = Instant::now();
    let sizes = opts.preset.sizes();
    let ctx = Context::new(opts.seed, opts.points, opts.progress, opts.realism.clone());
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
        rays: ctx.rays(),
        seconds: start.elapsed().as_secs_f64(),
    })
}
