//! The Oxford-like environment: an old town of terraced streets, driven on dates a year apart,
//! scanned by a push-broom SICK LMS-151 whose lines are accumulated by the estimated pose into
//! 20 m submaps, written in the PointNetVLAD benchmark layout.
//!
//! With the frames mechanism on, a submap keeps the world's axes (centred on the vehicle's
//! estimated position, not rotated into its heading), as the published submaps do.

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
use crate::data::preprocess::{prepare_pnv, remove_ground};
use crate::data::protocol::{EnvironmentSpec, Format};
use crate::error::Result;
use crate::rng::{label, stream};
use rand::Rng;
use rayon::prelude::*;
use std::path::Path;

const ENV: &str = "oxford";
const SPEED: f32 = 10.0;
/// Submaps are 20 m of travel; training submaps start every 10 m, test submaps every 20 m.
const SUBMAP_M: f32 = 20.0;

pub fn generate(ctx: &Context, s: &PnvSizes, dir: &Path) -> Result<(EnvironmentSpec, usize)> {
    let kind = TownKind::OldTown;
    let realism = &ctx.realism;
    let town = Town::generate(
        kind,
        s.world_m,
        stream(ctx.seed, &[label(ENV)]).gen(),
        realism,
    );
    let mut rng = stream(ctx.seed, &[label(ENV), label("route")]);
    let start = rng.gen_range(0..town.graph.nodes.len());
    let route = Route::new(
        town.graph
            .polyline(&town.graph.random_walk(start, s.route_m, &mut rng)),
    );
    let origin = [5_735_000.0, 620_000.0];
    let (test_regions, validation_regions) = route_regions(
        &route,
        s.regions,
        s.region_half_m,
        1,
        s.validation_half_m,
        "",
        origin,
    );
    let lidar = Lidar::sick_lms151_pushbroom(15.0);
    let line_step = SPEED / 50.0; // 50 Hz
    let lines = (route.length() / line_step) as usize;
    let validation_runs = if validation_regions.is_empty() {
        0
    } else {
        s.validation_runs
    };
    let total_runs = s.runs + validation_runs;
    let bar = ctx.bar(ENV, lines * total_runs);
    let root = dir.join("oxford");
    let calendar = if realism.on(Mechanism::Dates) {
        Calendar::Year
    } else {
        Calendar::Unordered
    };
    let mut runs = vec![];
    let mut count = 0;
    let mut test_sets = vec![];
    let mut validation_sets = vec![];
    for run in 0..total_runs {
        let held_out = run >= s.runs;
        let mut r = stream(ctx.seed, &[label(ENV), label("run"), run as u64]);
        let date = Date::of(
            ctx.seed,
            ENV,
            run,
            total_runs,
            calendar,
            kind.style().parking_probability,
        );
        let (month, day) = month_day(date.day);
        let name = format!(
            "{}-{month:02}-{day:02}-{:02}-{:02}-{:02}",
            2014 + (run as u32 * 365 / total_runs.max(1) as u32 + 120) / 365,
            r.gen_range(8..19),
            r.gen_range(0..60),
            r.gen_range(0..60)
        );
        let epoch_us: i64 =
            (1_398_902_400 + run as i64 * 86_400 * 3 + r.gen_range(0..36_000)) * 1_000_000;
        let world = town.world_on(&date);
        let drive = Drive::new(&town, &route, &mut r);
        let traffic = if realism.on(Mechanism::Traffic) {
            Traffic::new(&town, &route, 90.0, &mut r)
        } else {
            Traffic::none()
        };
        // Every push-broom line in the world frame (by estimated pose), with its arc length.
        let swept: Vec<(f32, Vec<[f32; 3]>)> = (0..lines)
            .into_par_iter()
            .map(|i| {
                let sv = i as f32 * line_step;
                let mut rng = stream(ctx.seed, &[label(ENV), run as u64, i as u64]);
                let pose = drive.pose(sv, lidar.mount_height);
                let cars = traffic.near(&drive, sv, sv / SPEED, 60.0);
                let pts = ctx.sweep(&lidar, &world, &cars, &pose, &pose, &mut rng);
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
        let world_aligned = realism.on(Mechanism::Frames);
        let splits: &[(Split, f32)] = if held_out {
            &[(Split::Test, 20.0)]
        } else {
            &[(Split::Training, 10.0), (Split::Test, 20.0)]
        };
        for &(split, stride) in splits {
            // Each traversal cuts its submaps from wherever it happens to start.
            let phase = r.gen_range(0.0..stride);
            let starts: Vec<f32> = (0..)
                .map(|k| phase + k as f32 * stride)
                .take_while(|&s0| s0 + SUBMAP_M <= route.length())
                .collect();
            let submaps: Vec<Submap> = starts
                .par_iter()
                .filter_map(|&s0| {
                    let centre = drive.estimated(s0 + SUBMAP_M * 0.5, lidar.mount_height);
                    let local = |w: &[f32; 3]| submap_point(&centre, *w, world_aligned);
                    let window: Vec<[f32; 3]> = swept
                        .iter()
                        .filter(|(sv, _)| *sv >= s0 && *sv < s0 + SUBMAP_M)
                        .flat_map(|(_, p)| p.iter().map(local))
                        .collect();
                    let above = remove_ground(&window, 2.0, 0.25);
                    let mut rng = stream(
                        ctx.seed,
                        &[label(ENV), run as u64, label("submap"), (s0 * 10.0) as u64],
                    );
                    let cloud = prepare_pnv(&above, ctx.points, &mut rng).ok()?;
                    let ts = epoch_us + (((s0 + SUBMAP_M * 0.5) / SPEED) as f64 * 1e6) as i64;
                    let truth = drive.pose(s0 + SUBMAP_M * 0.5, 0.0).position;
                    Some((ts, cloud, truth))
                })
                .collect();
            count += submaps.len();
            let positions =
                write_pnv_split(&root.join(&name), PnvLayout::Oxford, split, submaps, origin)?;
            if split == Split::Test {
                let regions = if held_out {
                    &validation_regions
                } else {
                    &test_regions
                };
                let query = positions
                    .iter()
                    .map(|p| regions.iter().any(|r| r.contains(&name, p[0], p[1])))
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
        runs.push(name);
    }
    bar.finish_and_clear();
    let threshold = 25.0;
    check_multi_session(ENV, "test", &test_sets, threshold)?;
    check_multi_session(ENV, "validation", &validation_sets, threshold)?;
    let has_validation = validation_runs > 0;
    Ok((
        EnvironmentSpec {
            layout: Some(PnvLayout::Oxford),
            training_runs: Some(runs[..s.runs].to_vec()),
            test_runs: Some(runs[..s.test_runs.min(s.runs)].to_vec()),
            test_regions: Some(test_regions),
            validation_runs: has_validation.then(|| runs[s.runs..].to_vec()),
            validation_regions: has_validation.then_some(validation_regions),
            ..EnvironmentSpec::new(ENV, Format::Pnv, "oxford")
        },
        count,
    ))
}

/// A world point in a submap's frame: the world's axes centred on the vehicle's estimated
/// position (`world_aligned`, as the published submaps are), or the vehicle's own frame.
fn submap_point(centre: &super::sensor::SensorPose, w: [f32; 3], world_aligned: bool) -> [f32; 3] {
    if world_aligned {
        [
            w[0] - centre.position[0],
            w[1] - centre.position[1],
            w[2] - centre.position[2],
        ]
    } else {
        centre.to_local(w)
    }
}

/// Month (1–12) and day of the month of day `day` (0-based) of a non-leap year.
fn month_day(day: u32) -> (u32, u32) {
    const DAYS: [u32; 12] = [31, 28, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31];
    let mut d = day % 365;
    for (m, &len) in DAYS.iter().enumerate() {
        if d < len {
            return (m as u32 + 1, d + 1);
        }
        d -= len;
    }
    (12, 31)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::sensor::SensorPose;

    #[test]
    fn world_aligned_submaps_do_not_turn_with_the_vehicle() {
        let at = |yaw: f32| SensorPose {
            position: [100.0, 50.0, 2.0],
            yaw,
        };
        let w = [110.0, 53.0, 4.0];
        assert_eq!(
            submap_point(&at(0.3), w, true),
            submap_point(&at(2.8), w, true)
        );
        assert_eq!(submap_point(&at(0.3), w, true), [10.0, 3.0, 2.0]);
        let (a, b) = (
            submap_point(&at(0.3), w, false),
            submap_point(&at(2.8), w, false),
        );
        assert!(
            (a[0] - b[0]).abs() > 1.0,
            "the vehicle frame turns: {a:?} {b:?}"
        );
    }

    #[test]
    fn month_day_covers_the_year() {
        assert_eq!(super::month_day(0), (1, 1));
        assert_eq!(super::month_day(31), (2, 1));
        assert_eq!(super::month_day(364), (12, 31));
    }
}
