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

use super::preset::{MulranSizes, PnvSizes, Preset};
use super::rng::{label, stream};
use super::roads::Route;
use super::sensor::{Lidar, SensorPose};
use super::town::{Date, Town, TownKind};
use crate::data::mulran::{self, Pose};
use crate::data::pnv::{self, PnvLayout, Split, TestRegion};
use crate::data::preprocess::{crop_radius, prepare_pnv, remove_ground, Cloud};
use crate::data::protocol::{EnvironmentSpec, Format, Protocol};
use crate::error::{Error, Result};
use crate::fsutil::{replace_dir_atomic, write_atomic};
use indicatif::{ProgressBar, ProgressStyle};
use rand::Rng;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

/// What to generate.
#[derive(Clone, Debug)]
pub struct GenerateOptions {
    pub preset: Preset,
    pub out: PathBuf,
    pub seed: u64,
    pub points: usize,
    pub progress: bool,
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

struct Context {
    seed: u64,
    points: usize,
    progress: bool,
    rays: AtomicU64,
}

impl Context {
    fn bar(&self, name: &str, len: usize) -> ProgressBar {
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

    fn sweep(
        &self,
        lidar: &Lidar,
        town_world: &super::world::World,
        pose: &SensorPose,
        rng: &mut impl Rng,
    ) -> Vec<[f32; 4]> {
        self.rays
            .fetch_add(lidar.rays_per_sweep() as u64, Ordering::Relaxed);
        lidar.sweep(town_world, pose, rng)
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
        rays: AtomicU64::new(0),
    };
    let mut environments = vec![];
    let mut specs = vec![];
    replace_dir_atomic(&opts.out, |dir| {
        let (spec, n) = oxford(&ctx, &sizes.oxford, dir)?;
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
            let (spec, n) = mulran_env(&ctx, name, kind, s, prefix, sizes.ouster_columns, dir)?;
            environments.push((spec.name.clone(), n));
            specs.push(spec);
        }
        let (spec, n) = inhouse(&ctx, &sizes.inhouse, sizes.velodyne_columns, dir)?;
        environments.push((spec.name.clone(), n));
        specs.push(spec);
        let protocol = Protocol {
            name: format!("synthetic-{}", format!("{:?}", opts.preset).to_lowercase()),
            points: opts.points,
            environments: specs,
            base_dir: PathBuf::new(),
            path: PathBuf::new(),
        };
        let header = format!(
            "# Synthetic multi-domain LiDAR benchmark: `ccl generate --preset {} --seed {} --points {}`.\n\
             # Environments in the order of the paper's 4-step protocol.\n\n",
            format!("{:?}", opts.preset).to_lowercase(),
            opts.seed,
            opts.points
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

/// A vehicle's traversal of a route: lane offset, slow drift and a smoothly wrong pose estimate.
struct Drive<'a> {
    town: &'a Town,
    route: &'a Route,
    lane: f32,
    drift: f32,
    phase: [f32; 4],
}

impl<'a> Drive<'a> {
    fn new(town: &'a Town, route: &'a Route, rng: &mut impl Rng) -> Drive<'a> {
        let rw = town.road_half_width;
        Drive {
            town,
            route,
            lane: -rw * 0.45 + rng.gen_range(-1.0..1.0),
            drift: rng.gen_range(0.2..0.7),
            phase: [0.0; 4].map(|_| rng.gen_range(0.0..std::f32::consts::TAU)),
        }
    }

    /// True pose of a sensor `height` above the road at arc length `s`.
    fn pose(&self, s: f32, height: f32) -> SensorPose {
        let (p, heading) = self.route.at(s);
        let off = self.lane + self.drift * (s / 90.0 + self.phase[0]).sin();
        let (nx, ny) = (-heading.sin(), heading.cos());
        let (x, y) = (p[0] + nx * off, p[1] + ny * off);
        SensorPose {
            position: [x, y, self.town.road_height(x, y) + height],
            yaw: heading + 0.01 * (s / 35.0 + self.phase[1]).sin(),
        }
    }

    /// The pose the vehicle believes it has (odometry / INS error, smooth in s).
    fn estimated(&self, s: f32, height: f32) -> SensorPose {
        let mut p = self.pose(s, height);
        p.position[0] += 0.08 * (s / 23.0 + self.phase[2]).sin();
        p.position[1] += 0.08 * (s / 29.0 + self.phase[3]).cos();
        p.yaw += 0.003 * (s / 41.0 + self.phase[2]).sin();
        p
    }
}

fn date(ctx: &Context, env: &str, run: usize, kind: TownKind) -> Date {
    let mut r = stream(ctx.seed, &[label(env), label("date"), run as u64]);
    Date {
        seed: r.gen(),
        foliage: r.gen_range(0.7..1.1),
        crown_porosity: r.gen_range(0.2..0.6),
        parking: (kind.style().parking_probability * r.gen_range(0.6..1.3)).min(1.0),
        rebuilt: if run == 0 { 0.0 } else { 0.06 },
    }
}

fn start_node(town: &Town, rng: &mut impl Rng) -> usize {
    rng.gen_range(0..town.graph.nodes.len())
}

fn regions_along(
    route: &Route,
    n: usize,
    half: f64,
    group: &str,
    origin: [f64; 2],
) -> Vec<TestRegion> {
    (0..n)
        .map(|k| {
            let f = if n == 1 {
                0.5
            } else {
                0.2 + 0.6 * k as f32 / (n - 1) as f32
            };
            let (p, _) = route.at(route.length() * f);
            TestRegion {
                group: group.to_string(),
                northing: p[1] as f64 + origin[0],
                easting: p[0] as f64 + origin[1],
                half_size_m: half,
            }
        })
        .collect()
}

/// Oxford-like: push-broom sweeps accumulated by the estimated pose over 20 m of travel.
fn oxford(ctx: &Context, s: &PnvSizes, dir: &Path) -> Result<(EnvironmentSpec, usize)> {
    let env = "oxford";
    let kind = TownKind::OldTown;
    let town = Town::generate(kind, s.world_m, stream(ctx.seed, &[label(env)]).gen());
    let mut rng = stream(ctx.seed, &[label(env), label("route")]);
    let start = start_node(&town, &mut rng);
    let route = Route::new(
        town.graph
            .polyline(&town.graph.random_walk(start, s.route_m, &mut rng)),
    );
    let origin = [5_735_000.0, 620_000.0];
    let lidar = Lidar::sick_lms151_pushbroom(15.0);
    let speed = 10.0f32;
    let line_step = speed / 50.0; // 50 Hz
    let lines = (route.length() / line_step) as usize;
    let bar = ctx.bar(env, lines * s.runs);
    let root = dir.join("oxford");
    let mut runs = vec![];
    let mut count = 0;
    for run in 0..s.runs {
        let mut r = stream(ctx.seed, &[label(env), label("run"), run as u64]);
        let name = format!(
            "2014-{:02}-{:02}-{:02}-{:02}-{:02}",
            5 + run / 28,
            1 + run % 28,
            r.gen_range(8..19),
            r.gen_range(0..60),
            r.gen_range(0..60)
        );
        let epoch_us: i64 =
            (1_398_902_400 + run as i64 * 86_400 * 3 + r.gen_range(0..36_000)) * 1_000_000;
        let world = town.world_on(&date(ctx, env, run, kind));
        let drive = Drive::new(&town, &route, &mut r);
        // Every push-broom line in the world frame (by estimated pose), with its arc length.
        let swept: Vec<(f32, Vec<[f32; 3]>)> = (0..lines)
            .into_par_iter()
            .map(|i| {
                let sv = i as f32 * line_step;
                let mut rng = stream(ctx.seed, &[label(env), run as u64, i as u64]);
                let pts = ctx.sweep(
                    &lidar,
                    &world,
                    &drive.pose(sv, lidar.mount_height),
                    &mut rng,
                );
                let est = drive.estimated(sv, lidar.mount_height);
                bar.inc(1);
                (
                    sv,
                    pts.iter()
                        .map(|p| est.to_world([p[0], p[1], p[2]]))
                        .collect(),
                )
            })
            .collect();
        for (split, stride) in [(Split::Training, 10.0f32), (Split::Test, 20.0)] {
            let starts: Vec<f32> = (0..)
                .map(|k| k as f32 * stride)
                .take_while(|&s0| s0 + 20.0 <= route.length())
                .collect();
            let submaps: Vec<(i64, Cloud, [f32; 3])> = starts
                .par_iter()
                .filter_map(|&s0| {
                    let centre = drive.estimated(s0 + 10.0, lidar.mount_height);
                    let window: Vec<[f32; 3]> = swept
                        .iter()
                        .filter(|(sv, _)| *sv >= s0 && *sv < s0 + 20.0)
                        .flat_map(|(_, p)| p.iter().map(|w| centre.to_local(*w)))
                        .collect();
                    let above = remove_ground(&window, 2.0, 0.25);
                    let mut rng = stream(
                        ctx.seed,
                        &[label(env), run as u64, label("submap"), (s0 * 10.0) as u64],
                    );
                    let cloud = prepare_pnv(&above, ctx.points, &mut rng).ok()?;
                    let ts = epoch_us + (((s0 + 10.0) / speed) as f64 * 1e6) as i64;
                    let truth = drive.pose(s0 + 10.0, 0.0).position;
                    Some((ts, cloud, truth))
                })
                .collect();
            count += write_pnv_split(&root.join(&name), PnvLayout::Oxford, split, submaps, origin)?;
        }
        runs.push(name);
    }
    bar.finish_and_clear();
    let regions = regions_along(&route, s.regions, s.region_half_m, "", origin);
    Ok((
        EnvironmentSpec {
            layout: Some(PnvLayout::Oxford),
            test_runs: Some(runs[..s.test_runs.min(runs.len())].to_vec()),
            test_regions: Some(regions),
            ..EnvironmentSpec::new(env, Format::Pnv, "oxford")
        },
        count,
    ))
}

/// Writes one split of a PNV run: every submap as `<timestamp>.bin` and the location CSV
/// (sensor position in the world → northing = y, easting = x, offset by `origin`).
fn write_pnv_split(
    run_dir: &Path,
    layout: PnvLayout,
    split: Split,
    submaps: Vec<(i64, Cloud, [f32; 3])>,
    origin: [f64; 2],
) -> Result<usize> {
    let folder = run_dir.join(layout.folder(split));
    let rows: Vec<(i64, f64, f64)> = submaps
        .par_iter()
        .map(|(ts, cloud, p)| -> Result<(i64, f64, f64)> {
            pnv::write_submap(&folder.join(format!("{ts}.bin")), cloud)?;
            Ok((*ts, p[1] as f64 + origin[0], p[0] as f64 + origin[1]))
        })
        .collect::<Result<_>>()?;
    pnv::write_locations(&run_dir.join(layout.csv(split)), &rows)?;
    Ok(rows.len())
}

/// In-house-like: three districts, Velodyne scans every 10 m (training) and 25 m (test).
fn inhouse(
    ctx: &Context,
    s: &PnvSizes,
    columns: usize,
    dir: &Path,
) -> Result<(EnvironmentSpec, usize)> {
    let env = "inhouse";
    let lidar = Lidar::velodyne_hdl64e(columns);
    let districts = [
        ("business", TownKind::Business, [30_000.0, 0.0]),
        ("residential", TownKind::Residential, [20_000.0, 0.0]),
        ("university", TownKind::University, [10_000.0, 0.0]),
    ];
    let root = dir.join("inhouse_datasets");
    let mut regions = vec![];
    let mut count = 0;
    let per_run = (s.route_m / 10.0) as usize + (s.route_m / 25.0) as usize;
    let bar = ctx.bar(env, per_run * s.runs * districts.len());
    for (district, kind, origin) in districts {
        let town = Town::generate(
            kind,
            s.world_m,
            stream(ctx.seed, &[label(env), label(district)]).gen(),
        );
        let mut rng = stream(ctx.seed, &[label(env), label(district), label("route")]);
        let start = start_node(&town, &mut rng);
        let route = Route::new(
            town.graph
                .polyline(&town.graph.random_walk(start, s.route_m, &mut rng)),
        );
        if district != "business" {
            regions.extend(regions_along(
                &route,
                s.regions,
                s.region_half_m,
                district,
                origin,
            ));
        }
        for run in 0..s.runs {
            let name = format!("{district}_run{}", run + 1);
            let tag = label(&name);
            let mut r = stream(ctx.seed, &[label(env), tag]);
            let epoch_us: i64 = (1_500_000_000 + run as i64 * 86_400 * 7) * 1_000_000;
            let world = town.world_on(&date(ctx, &name, run, kind));
            let drive = Drive::new(&town, &route, &mut r);
            for (split, stride) in [(Split::Training, 10.0f32), (Split::Test, 25.0)] {
                let starts: Vec<f32> = (0..)
                    .map(|k| 5.0 + k as f32 * stride)
                    .take_while(|&sv| sv <= route.length() - 5.0)
                    .collect();
                let submaps: Vec<(i64, Cloud, [f32; 3])> = starts
                    .par_iter()
                    .filter_map(|&sv| {
                        let mut rng = stream(ctx.seed, &[label(env), tag, (sv * 10.0) as u64]);
                        let pose = drive.pose(sv, lidar.mount_height);
                        let raw = ctx.sweep(&lidar, &world, &pose, &mut rng);
                        bar.inc(1);
                        let pts: Cloud = raw.iter().map(|p| [p[0], p[1], p[2]]).collect();
                        let above = crop_radius(&remove_ground(&pts, 2.0, 0.25), 25.0);
                        let cloud = prepare_pnv(&above, ctx.points, &mut rng).ok()?;
                        Some((
                            epoch_us + ((sv / 8.0) as f64 * 1e6) as i64,
                            cloud,
                            pose.position,
                        ))
                    })
                    .collect();
                count += write_pnv_split(
                    &root.join(&name),
                    PnvLayout::Inhouse,
                    split,
                    submaps,
                    origin,
                )?;
            }
        }
    }
    bar.finish_and_clear();
    Ok((
        EnvironmentSpec {
            layout: Some(PnvLayout::Inhouse),
            test_regions: Some(regions),
            test_only_groups: Some(vec!["business".into()]),
            ..EnvironmentSpec::new(env, Format::Pnv, "inhouse_datasets")
        },
        count,
    ))
}

/// MulRan-like: three sequences through one town, each a loop route that comes back to where
/// it started and repeats part of itself, so places are revisited minutes later.
fn mulran_env(
    ctx: &Context,
    env: &str,
    kind: TownKind,
    s: &MulranSizes,
    prefix: &str,
    columns: usize,
    dir: &Path,
) -> Result<(EnvironmentSpec, usize)> {
    let town = Town::generate(kind, s.world_m, stream(ctx.seed, &[label(env)]).gen());
    let lidar = Lidar::ouster_os1_64(columns);
    let speed = 8.0f32;
    let root = dir.join(env);
    let mut routes = vec![];
    for (k, walk_m) in s.walk_m.iter().enumerate() {
        let mut rng = stream(ctx.seed, &[label(env), label("route"), k as u64]);
        let start = start_node(&town, &mut rng);
        let walk = town.graph.random_walk(start, *walk_m, &mut rng);
        let back = town.graph.shortest_path(*walk.last().unwrap(), start);
        let repeat = &walk[..(walk.len() * 3 / 5).max(2)];
        let mut path = walk.clone();
        path.extend_from_slice(&back[1..]);
        path.extend_from_slice(&repeat[1..]);
        routes.push(Route::new(town.graph.polyline(&path)));
    }
    let total: usize = routes
        .iter()
        .map(|r| (r.length() / s.scan_spacing_m) as usize)
        .sum();
    let bar = ctx.bar(env, total);
    let mut count = 0;
    let mut names = vec![];
    for (k, route) in routes.iter().enumerate() {
        let name = format!("{prefix}{:02}", k + 1);
        let mut r = stream(ctx.seed, &[label(env), label(&name)]);
        let epoch_ns: i64 = (1_565_000_000 + k as i64 * 86_400 * 20) * 1_000_000_000;
        let world = town.world_on(&date(ctx, &name, k, kind));
        let drive = Drive::new(&town, route, &mut r);
        let seq_dir = root.join(&name);
        let n = (route.length() / s.scan_spacing_m) as usize;
        let time_ns = |sv: f32| epoch_ns + (sv as f64 / speed as f64 * 1e9) as i64;
        let scans: Vec<i64> = (0..n)
            .into_par_iter()
            .map(|i| -> Result<i64> {
                let sv = i as f32 * s.scan_spacing_m;
                let mut rng = stream(ctx.seed, &[label(env), label(&name), i as u64]);
                let pts = ctx.sweep(
                    &lidar,
                    &world,
                    &drive.pose(sv, lidar.mount_height),
                    &mut rng,
                );
                let ns = time_ns(sv) + 37_000_000;
                mulran::write_scan(&mulran::scan_path(&seq_dir, ns), &pts)?;
                bar.inc(1);
                Ok(ns)
            })
            .collect::<Result<_>>()?;
        // Poses at 10 Hz along the whole drive (the scans fall between them).
        let steps = (route.length() / speed * 10.0) as usize + 2;
        let poses: Vec<Pose> = (0..steps)
            .map(|j| {
                let sv = (j as f32 * speed / 10.0).min(route.length());
                let p = drive.pose(sv, lidar.mount_height);
                let (c, si) = (p.yaw.cos() as f64, p.yaw.sin() as f64);
                Pose {
                    ns: epoch_ns + j as i64 * 100_000_000,
                    rotation: [c, -si, 0.0, si, c, 0.0, 0.0, 0.0, 1.0],
                    translation: [
                        p.position[0] as f64,
                        p.position[1] as f64,
                        p.position[2] as f64,
                    ],
                }
            })
            .collect();
        mulran::write_poses(&seq_dir.join("global_pose.csv"), &poses)?;
        count += scans.len();
        names.push(name);
    }
    bar.finish_and_clear();
    Ok((
        EnvironmentSpec {
            training_sequences: Some(names[..1].to_vec()),
            test_sequences: Some(names[1..].to_vec()),
            ..EnvironmentSpec::new(env, Format::Mulran, env)
        },
        count,
    ))
}
