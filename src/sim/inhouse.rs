//! The in-house-like environment: three districts (university, residential, business) driven
//! within a few days, scanned by a roof-mounted Velodyne HDL-64E, each scan cropped to 25 m and
//! written as a PointNetVLAD in-house submap (every 10 m for training, 25 m for testing).
//!
//! `business` is test-only, as published. With the frames mechanism on, a submap keeps the
//! world's axes (the scan is turned from the sensor's heading into the world frame about the
//! sensor), as PointNetVLAD's submaps do.

use super::context::Context;
use super::date::{Calendar, Date};
use super::drive::{Drive, Traffic};
use super::held_out::{check_multi_session, route_regions, HeldOutRun};
use super::pnv_writer::{write_pnv_split, Submap};
use super::preset::PnvSizes;
use super::realism::Mechanism;
use super::roads::Route;
use super::sensor::Lidar;
use super::town::{Town, TownKind};
use crate::data::pnv::{PnvLayout, Split};
use crate::data::preprocess::{crop_radius, prepare_pnv, remove_ground, Cloud};
use crate::data::protocol::{EnvironmentSpec, Format};
use crate::error::Result;
use crate::rng::{label, stream};
use rand::Rng;
use rayon::prelude::*;
use std::path::Path;

const ENV: &str = "inhouse";
const SPEED: f32 = 8.0;
const SWEEP_S: f32 = 0.1;

pub fn generate(
    ctx: &Context,
    s: &PnvSizes,
    columns: usize,
    dir: &Path,
) -> Result<(EnvironmentSpec, usize)> {
    let realism = &ctx.realism;
    let mounting = realism.on(Mechanism::Mounting);
    let mut lidar = Lidar::velodyne_hdl64e(columns);
    if mounting {
        lidar = lidar.on_roof(1.0, 1.6, 0.8, 0.4);
    }
    let districts = [
        ("business", TownKind::Business, [30_000.0, 0.0]),
        ("residential", TownKind::Residential, [20_000.0, 0.0]),
        ("university", TownKind::University, [10_000.0, 0.0]),
    ];
    let calendar = if realism.on(Mechanism::Dates) {
        Calendar::Days
    } else {
        Calendar::Unordered
    };
    let root = dir.join("inhouse_datasets");
    let mut regions = vec![];
    let mut validation_regions = vec![];
    let mut validation_names = vec![];
    let mut count = 0;
    let per_run = (s.route_m / 10.0) as usize + (s.route_m / 25.0) as usize;
    let bar = ctx.bar(
        ENV,
        per_run * (s.runs + s.validation_runs) * districts.len(),
    );
    let mut test_sets = vec![];
    let mut validation_sets = vec![];
    for (district, kind, origin) in districts {
        let town = Town::generate(
            kind,
            s.world_m,
            stream(ctx.seed, &[label(ENV), label(district)]).gen(),
            realism,
        );
        let mut rng = stream(ctx.seed, &[label(ENV), label(district), label("route")]);
        let start = rng.gen_range(0..town.graph.nodes.len());
        let route = Route::new(
            town.graph
                .polyline(&town.graph.random_walk(start, s.route_m, &mut rng)),
        );
        let test_only = district == "business";
        let (test_r, validation_r) = route_regions(
            &route,
            if test_only { 0 } else { s.regions },
            s.region_half_m,
            if test_only { 0 } else { 1 },
            s.validation_half_m,
            district,
            origin,
        );
        let validation_runs = if validation_r.is_empty() {
            0
        } else {
            s.validation_runs
        };
        let total_runs = s.runs + validation_runs;
        for run in 0..total_runs {
            let held_out = run >= s.runs;
            let name = format!("{district}_run{}", run + 1);
            let tag = label(&name);
            let mut r = stream(ctx.seed, &[label(ENV), tag]);
            let date = Date::of(
                ctx.seed,
                &name,
                run,
                total_runs,
                calendar,
                kind.style().parking_probability,
            );
            let epoch_us: i64 = (1_500_000_000 + date.day as i64 * 86_400) * 1_000_000;
            let world = town.world_on(&date);
            let drive = Drive::new(&town, &route, &mut r);
            let traffic = if realism.on(Mechanism::Traffic) {
                Traffic::new(&town, &route, 80.0, &mut r)
            } else {
                Traffic::none()
            };
            let splits: &[(Split, f32)] = if held_out {
                &[(Split::Test, 25.0)]
            } else {
                &[(Split::Training, 10.0), (Split::Test, 25.0)]
            };
            for &(split, stride) in splits {
                // Each traversal takes its scans from wherever it happens to start.
                let phase = r.gen_range(0.0..stride);
                let starts: Vec<f32> = (0..)
                    .map(|k| 5.0 + phase + k as f32 * stride)
                    .take_while(|&sv| sv <= route.length() - 5.0)
                    .collect();
                let submaps: Vec<Submap> = starts
                    .par_iter()
                    .filter_map(|&sv| {
                        let mut rng = stream(ctx.seed, &[label(ENV), tag, (sv * 10.0) as u64]);
                        let pose = drive.pose(sv, lidar.mount_height);
                        let end = if mounting {
                            drive.pose(sv + SPEED * SWEEP_S, lidar.mount_height)
                        } else {
                            pose
                        };
                        let cars = traffic.near(&drive, sv, sv / SPEED, 60.0);
                        let raw = ctx.sweep(&lidar, &world, &cars, &pose, &end, &mut rng);
                        bar.inc(1);
                        let pts: Cloud = if realism.on(Mechanism::Frames) {
                            raw.iter()
                                .map(|p| pose.rotate([p[0], p[1], p[2]]))
                                .collect()
                        } else {
                            raw.iter().map(|p| [p[0], p[1], p[2]]).collect()
                        };
                        let above = crop_radius(&remove_ground(&pts, 2.0, 0.25), 25.0);
                        let cloud = prepare_pnv(&above, ctx.points, &mut rng).ok()?;
                        Some((
                            epoch_us + ((sv / SPEED) as f64 * 1e6) as i64,
                            cloud,
                            pose.position,
                        ))
                    })
                    .collect();
                count += submaps.len();
                let positions = write_pnv_split(
                    &root.join(&name),
                    PnvLayout::Inhouse,
                    split,
                    submaps,
                    origin,
                )?;
                if split == Split::Test {
                    let within = if held_out { &validation_r } else { &test_r };
                    let query = positions
                        .iter()
                        .map(|p| test_only || within.iter().any(|r| r.contains(&name, p[0], p[1])))
                        .collect();
                    let set = HeldOutRun {
                        name: name.clone(),
                        positions,
                        query,
                    };
                    if held_out {
                        validation_sets.push(set);
                    } else {
                        test_sets.push(set);
                    }
                }
            }
            if held_out {
                validation_names.push(name);
            }
        }
        regions.extend(test_r);
        validation_regions.extend(validation_r);
    }
    bar.finish_and_clear();
    let threshold = 25.0;
    check_multi_session(ENV, "test", &test_sets, threshold)?;
    check_multi_session(ENV, "validation", &validation_sets, threshold)?;
    let has_validation = !validation_names.is_empty();
    Ok((
        EnvironmentSpec {
            layout: Some(PnvLayout::Inhouse),
            test_regions: Some(regions),
            test_only_groups: Some(vec!["business".into()]),
            validation_runs: has_validation.then_some(validation_names),
            validation_regions: has_validation.then_some(validation_regions),
            ..EnvironmentSpec::new(ENV, Format::Pnv, "inhouse_datasets")
        },
        count,
    ))
}
