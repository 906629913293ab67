//! The held-out parts of a generated environment: test and validation regions along a route,
//! and the check that every ordered pair of held-out runs has queries to score.

use super::roads::Route;
use crate::data::matches::{scorable_pairs, Session};
use crate::data::pnv::{self, TestRegion};
use crate::error::{Error, Result};

/// `n` test regions centred on points of `route` spread along it, and `validation` more
/// regions (half size `validation_half`, less if the route has no room) centred where the
/// route is farthest from them, so the two never overlap. Regions are (northing, easting) squares in the CSV frame.
pub fn route_regions(
    route: &Route,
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
    for (db, q, n) in scorable_pairs(&positions, &sessions, threshold_m) {
        if n == 0 {
            return Err(Error::Invalid(format!(
                "generating `{env}`: no {what} query of run {} has a true neighbour within {threshold_m} m in run {} (try another --seed, and report it)",
                runs[q].name, runs[db].name
            )));
        }
    }
    Ok(())
}
