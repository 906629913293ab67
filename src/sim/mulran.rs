//! The MulRan-like environments (DCC, Riverside): sequences driven through one town a month
//! apart, each a loop that revisits its own places minutes later, scanned by a roof-mounted
//! Ouster OS1-64 and written as raw MulRan sequences (scans in the sensor frame, poses apart).
//!
//! Sequence 01 is for training, 02 and 03 for single-session testing, 04 for validation. A
//! route is an exploring walk, the shortest way back to its start, a repeat of the walk's first
//! 60 % in the same direction and, with the revisits mechanism on, that repeat's stretch from
//! 20 % driven back the other way, as MulRan's drives revisit streets in both directions. The
//! generator checks that every held-out sequence has revisits older than the protocol's 90 s
//! window, and lengthens the walk until it has.

use super::context::Context;
use super::date::{Calendar, Date};
use super::drive::{Drive, Traffic};
use super::preset::MulranSizes;
use super::realism::{Mechanism, Realism};
use super::roads::{RoadGraph, Route};
use super::sensor::Lidar;
use super::town::{Town, TownKind};
use crate::data::matches::revisits;
use crate::data::mulran::{self, Pose};
use crate::data::protocol::{EnvironmentSpec, Format};
use crate::error::{Error, Result};
use crate::rng::{label, stream};
use rand::Rng;
use rayon::prelude::*;
use std::path::Path;

const SPEED: f32 = 8.0;
/// One sweep of a 10 Hz sensor.
const SWEEP_S: f32 = 0.1;
/// The single-session protocol's exclusion window and revisit radius (MulRan's).
const EXCLUDE_S: f64 = 90.0;
const REVISIT_M: f64 = 10.0;
/// A held-out sequence must have at least this share of its scans as revisits.
const MIN_REVISIT_SHARE: f64 = 0.2;

/// The path of a loop route through `graph` with an exploring walk of `walk_m` metres.
pub fn loop_path(graph: &RoadGraph, walk_m: f32, opposite: bool, rng: &mut impl Rng) -> Vec<usize> {
    let start = rng.gen_range(0..graph.nodes.len());
    let walk = graph.random_walk(start, walk_m, rng);
    let back = graph.shortest_path(*walk.last().unwrap(), start);
    let repeat = (walk.len() * 3 / 5).max(2);
    let mut path = walk.clone();
    path.extend_from_slice(&back[1..]);
    path.extend_from_slice(&walk[1..repeat]);
    if opposite {
        let from = (walk.len() * 2 / 5).min(repeat - 2);
        path.extend(walk[from..repeat - 1].iter().rev());
    }
    path
}

/// The routes of an environment's sequences (01 … 04), each held-out one lengthened until it
/// has enough revisits older than the single-session window.
pub fn routes(
    seed: u64,
    env: &str,
    town: &Town,
    s: &MulranSizes,
    prefix: &str,
    realism: &Realism,
) -> Result<Vec<Route>> {
    let opposite = realism.on(Mechanism::Revisits);
    let mut routes = vec![];
    for (k, walk_m) in s.walk_m.iter().enumerate() {
        let mut rng = stream(seed, &[label(env), label("route"), k as u64]);
        let mut walk = *walk_m;
        let route = loop {
            let route =
                Route::new(
                    town.graph
                        .polyline(&loop_path(&town.graph, walk, opposite, &mut rng)),
                );
            // The training sequence needs no revisits; held-out ones must have enough.
            let (found, scans) = revisit_count(&route, s.scan_spacing_m);
            if k == 0 || found as f64 >= MIN_REVISIT_SHARE * scans as f64 {
                break route;
            }
            if walk > walk_m * 4.0 {
                return Err(Error::Invalid(format!(
                    "generating `{env}`: sequence {prefix}{:02} has only {found} of {scans} scans revisiting a place at least {EXCLUDE_S} s later (try another --seed, and report it)",
                    k + 1
                )));
            }
            walk *= 1.3;
        };
        routes.push(route);
    }
    Ok(routes)
}

/// Scans of `route` (one every `spacing` metres) that are single-session revisits, and all
/// of them.
pub fn revisit_count(route: &Route, spacing: f32) -> (usize, usize) {
    let n = (route.length() / spacing) as usize;
    let positions: Vec<[f64; 2]> = (0..n)
        .map(|i| {
            let p = route.at(i as f32 * spacing).0;
            [p[0] as f64, p[1] as f64]
        })
        .collect();
    let seconds: Vec<f64> = (0..n)
        .map(|i| (i as f32 * spacing / SPEED) as f64)
        .collect();
    let all: Vec<usize> = (0..n).collect();
    (
        revisits(&positions, &seconds, &all, REVISIT_M, EXCLUDE_S).len(),
        n,
    )
}

#[allow(clippy::too_many_arguments)]
pub fn generate(
    ctx: &Context,
    env: &str,
    kind: TownKind,
    s: &MulranSizes,
    prefix: &str,
    columns: usize,
    dir: &Path,
) -> Result<(EnvironmentSpec, usize)> {
    let realism = &ctx.realism;
    let town = Town::generate(
        kind,
        s.world_m,
        stream(ctx.seed, &[label(env)]).gen(),
        realism,
    );
    let mut lidar = Lidar::ouster_os1_64(columns);
    let mounting = realism.on(Mechanism::Mounting);
    if mounting {
        lidar = lidar.on_roof(1.2, 3.0, 0.95, 0.25);
    }
    let root = dir.join(env);
    let routes = routes(ctx.seed, env, &town, s, prefix, realism)?;
    let total: usize = routes
        .iter()
        .map(|r| (r.length() / s.scan_spacing_m) as usize)
        .sum();
    let bar = ctx.bar(env, total);
    let calendar = if realism.on(Mechanism::Dates) {
        Calendar::Month
    } else {
        Calendar::Unordered
    };
    let mut count = 0;
    let mut names = vec![];
    for (k, route) in routes.iter().enumerate() {
        let name = format!("{prefix}{:02}", k + 1);
        let mut r = stream(ctx.seed, &[label(env), label(&name)]);
        let date = Date::of(
            ctx.seed,
            &name,
            k,
            routes.len(),
            calendar,
            kind.style().parking_probability,
        );
        let epoch_ns: i64 = (1_565_000_000 + date.day as i64 * 86_400) * 1_000_000_000;
        let world = town.world_on(&date);
        let drive = Drive::new(&town, route, &mut r);
        let traffic = if realism.on(Mechanism::Traffic) {
            Traffic::new(
                &town,
                route,
                if kind == TownKind::CityBlocks {
                    40.0
                } else {
                    70.0
                },
                &mut r,
            )
        } else {
            Traffic::none()
        };
        let seq_dir = root.join(&name);
        let n = (route.length() / s.scan_spacing_m) as usize;
        let time_ns = |sv: f32| epoch_ns + (sv as f64 / SPEED as f64 * 1e9) as i64;
        let scans: Vec<i64> = (0..n)
            .into_par_iter()
            .map(|i| -> Result<i64> {
                let sv = i as f32 * s.scan_spacing_m;
                let mut rng = stream(ctx.seed, &[label(env), label(&name), i as u64]);
                let start = drive.pose(sv, lidar.mount_height);
                // The sweep lasts 0.1 s; with mounting realism the vehicle moves meanwhile.
                let end = if mounting {
                    drive.pose(sv + SPEED * SWEEP_S, lidar.mount_height)
                } else {
                    start
                };
                let cars = traffic.near(&drive, sv, sv / SPEED, 80.0);
                let pts = ctx.sweep(&lidar, &world, &cars, &start, &end, &mut rng);
                let ns = time_ns(sv) + 37_000_000;
                mulran::write_scan(&mulran::scan_path(&seq_dir, ns), &pts)?;
                bar.inc(1);
                Ok(ns)
            })
            .collect::<Result<_>>()?;
        // Poses at 10 Hz along the whole drive (the scans fall between them).
        let steps = (route.length() / SPEED * 10.0) as usize + 2;
        let poses: Vec<Pose> = (0..steps)
            .map(|j| {
                let sv = (j as f32 * SPEED / 10.0).min(route.length());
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
        if k > 0 {
            // What the loader will score: the written poses at the scans' times.
            let positions: Vec<[f64; 2]> = (0..n)
                .map(|i| {
                    let p = drive.pose(i as f32 * s.scan_spacing_m, 0.0).position;
                    [p[0] as f64, p[1] as f64]
                })
                .collect();
            let seconds: Vec<f64> = scans.iter().map(|&ns| ns as f64 * 1e-9).collect();
            let all: Vec<usize> = (0..n).collect();
            if revisits(&positions, &seconds, &all, REVISIT_M, EXCLUDE_S).is_empty() {
                return Err(Error::Invalid(format!(
                    "generating `{env}`: sequence {name} has no scan revisiting a place at least {EXCLUDE_S} s later (try another --seed, and report it)"
                )));
            }
        }
        count += scans.len();
        names.push(name);
    }
    bar.finish_and_clear();
    Ok((
        EnvironmentSpec {
            training_sequences: Some(names[..1].to_vec()),
            test_sequences: Some(names[1..3].to_vec()),
            validation_sequences: Some(names[3..].to_vec()),
            ..EnvironmentSpec::new(env, Format::Mulran, env)
        },
        count,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::preset::Preset;

    /// Pairs of scans (one every 4 m) within 10 m of each other and at least 90 s apart,
    /// split by whether they face the same way or opposite ways.
    fn revisit_headings(route: &Route) -> (usize, usize) {
        let n = (route.length() / 4.0) as usize;
        let at: Vec<([f32; 2], f32)> = (0..n).map(|i| route.at(i as f32 * 4.0)).collect();
        let (mut same, mut opposite) = (0, 0);
        for i in 0..n {
            for j in 0..i {
                let gap = (i - j) as f32 * 4.0 / SPEED;
                let (p, q) = (at[i].0, at[j].0);
                let d = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt();
                if gap >= EXCLUDE_S as f32 && d < REVISIT_M as f32 {
                    let turn = (at[i].1 - at[j].1).cos();
                    if turn < -0.9 {
                        opposite += 1;
                    } else if turn > 0.9 {
                        same += 1;
                    }
                }
            }
        }
        (same, opposite)
    }

    #[test]
    fn revisits_come_from_both_directions() {
        let s = Preset::Demo.sizes().dcc;
        // The way back to the start may retrace streets either way; the mechanism adds a
        // stretch driven back against the walk on purpose.
        let opposite: Vec<usize> = [Realism::full(), Realism::without(&[Mechanism::Revisits])]
            .iter()
            .map(|realism| {
                let town = Town::generate(TownKind::CityBlocks, s.world_m, 5, realism);
                let routes = routes(5, "dcc", &town, &s, "DCC", realism).unwrap();
                let (same, opposite) = revisit_headings(&routes[1]);
                assert!(same > 20, "{same}");
                opposite
            })
            .collect();
        assert!(opposite[0] > opposite[1] + 50, "{opposite:?}");
    }

    #[test]
    fn every_seed_has_revisits_to_score() {
        // What the single-session protocol needs, for many seeds of the demo preset's routes.
        for (env, kind, s) in [
            ("dcc", TownKind::CityBlocks, Preset::Demo.sizes().dcc),
            (
                "riverside",
                TownKind::Riverside,
                Preset::Demo.sizes().riverside,
            ),
        ] {
            for seed in 1..=12u64 {
                let realism = Realism::full();
                let town =
                    Town::generate(kind, s.world_m, stream(seed, &[label(env)]).gen(), &realism);
                let routes = routes(seed, env, &town, &s, "S", &realism).unwrap();
                for r in &routes[1..] {
                    let (found, scans) = revisit_count(r, s.scan_spacing_m);
                    assert!(
                        found as f64 >= MIN_REVISIT_SHARE * scans as f64,
                        "{env} seed {seed}: {found} of {scans}"
                    );
                }
            }
        }
    }
}
