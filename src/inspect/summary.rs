//! `ccl data summary`: counts, tuple statistics and point statistics per environment.

use crate::data::environment::{Environment, ScanSet};
use crate::data::tuples::Tuples;
use crate::inspect::offsets::{quantile, query_offsets};
use serde::Serialize;

/// Shape statistics of preprocessed clouds, averaged over a sample.
#[derive(Clone, Debug, Default, Serialize)]
pub struct PointStats {
    /// Mean horizontal distance of points from the cloud's centre.
    pub mean_radius: f64,
    /// Standard deviation of z.
    pub z_std: f64,
    /// Fraction of a 32 × 32 bird's-eye grid over [−1, 1]² that holds a point.
    pub bev_occupancy: f64,
    /// Fraction of points repeated by padding (distinct points are fewer than the cloud size).
    pub duplicate_fraction: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct EnvironmentSummary {
    pub name: String,
    pub format: String,
    pub protocol: &'static str,
    pub runs: Vec<String>,
    pub training_scans: usize,
    pub test_scans: usize,
    pub queries: usize,
    pub mean_positives: f64,
    /// Median and 90th percentile of the distance from a scored query to the nearest scan it
    /// could be matched with (see `offsets`).
    pub query_offset_median_m: f64,
    pub query_offset_p90_m: f64,
    pub points: PointStats,
}

pub fn point_stats(set: &ScanSet, sample: usize) -> PointStats {
    let n = set.clouds.len();
    if n == 0 {
        return PointStats::default();
    }
    let step = (n / sample.max(1)).max(1);
    let mut acc = PointStats::default();
    let mut count = 0.0;
    for c in set.clouds.iter().step_by(step) {
        let len = c.len().max(1) as f64;
        let radius = c
            .iter()
            .map(|p| ((p[0] * p[0] + p[1] * p[1]) as f64).sqrt())
            .sum::<f64>()
            / len;
        let mz = c.iter().map(|p| p[2] as f64).sum::<f64>() / len;
        let z_std = (c.iter().map(|p| (p[2] as f64 - mz).powi(2)).sum::<f64>() / len).sqrt();
        let mut grid = [false; 32 * 32];
        for p in c {
            let gx = (((p[0] + 1.0) * 16.0) as usize).min(31);
            let gy = (((p[1] + 1.0) * 16.0) as usize).min(31);
            grid[gy * 32 + gx] = true;
        }
        let mut keys: Vec<[u32; 3]> = c.iter().map(|p| p.map(f32::to_bits)).collect();
        keys.sort_unstable();
        keys.dedup();
        acc.mean_radius += radius;
        acc.z_std += z_std;
        acc.bev_occupancy += grid.iter().filter(|&&b| b).count() as f64 / grid.len() as f64;
        acc.duplicate_fraction += 1.0 - keys.len() as f64 / len;
        count += 1.0;
    }
    PointStats {
        mean_radius: acc.mean_radius / count,
        z_std: acc.z_std / count,
        bev_occupancy: acc.bev_occupancy / count,
        duplicate_fraction: acc.duplicate_fraction / count,
    }
}

pub fn summarise(env: &Environment) -> EnvironmentSummary {
    let tuples = Tuples::build(
        &env.training.positions(),
        env.spec.positive_m,
        env.spec.non_negative_m(),
    );
    let queries = env
        .eval
        .query_mask(env.test.len())
        .iter()
        .filter(|&&q| q)
        .count();
    let offsets = query_offsets(&env.test, &env.eval);
    let mut runs = env.training.runs.clone();
    for r in &env.test.runs {
        if !runs.contains(r) {
            runs.push(r.clone());
        }
    }
    EnvironmentSummary {
        name: env.spec.name.clone(),
        format: format!("{:?}", env.spec.format).to_lowercase(),
        protocol: env.eval.name(),
        runs,
        training_scans: env.training.len(),
        test_scans: env.test.len(),
        queries,
        mean_positives: tuples.mean_positives(),
        query_offset_median_m: quantile(&offsets, 0.5),
        query_offset_p90_m: quantile(&offsets, 0.9),
        points: point_stats(
            if env.test.is_empty() {
                &env.training
            } else {
                &env.test
            },
            200,
        ),
    }
}

/// A plain-text table of summaries.
pub fn table(rows: &[EnvironmentSummary]) -> String {
    let mut out = format!(
        "{:<11} {:<7} {:<15} {:>5} {:>8} {:>6} {:>7} {:>8} {:>7} {:>5} {:>7} {:>6} {:>7} {:>5}\n",
        "environment",
        "format",
        "protocol",
        "runs",
        "training",
        "test",
        "queries",
        "pos/anc",
        "offset",
        "p90",
        "radius",
        "z std",
        "bev occ",
        "dup"
    );
    for r in rows {
        out += &format!(
            "{:<11} {:<7} {:<15} {:>5} {:>8} {:>6} {:>7} {:>8.1} {:>7.1} {:>5.1} {:>7.3} {:>6.3} {:>7.3} {:>5.2}\n",
            r.name,
            r.format,
            r.protocol,
            r.runs.len(),
            r.training_scans,
            r.test_scans,
            r.queries,
            r.mean_positives,
            r.query_offset_median_m,
            r.query_offset_p90_m,
            r.points.mean_radius,
            r.points.z_std,
            r.points.bev_occupancy,
            r.points.duplicate_fraction
        );
    }
    out
}
