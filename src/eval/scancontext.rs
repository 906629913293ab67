//! Scan Context (Kim & Kim, IROS 2018): a non-learned global descriptor, used to calibrate the
//! benchmark's difficulty before any network exists.
//!
//! A cloud becomes a ring × sector grid holding the maximum point height per bin. Retrieval is
//! two-stage as in the original: the rotation-invariant ring key (mean of each ring) selects
//! candidates by Euclidean distance, then the column-shift distance
//! `min_shift 1 − mean_columns cos(c_q, c_d shifted)` re-ranks them.

use super::knn::{top_n_scored, Admit, Descriptors, Matcher};
use rayon::prelude::*;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScanContextConfig {
    pub rings: usize,
    pub sectors: usize,
    /// Radius of the outermost ring, in cloud units (1.0 for clouds normalised into [−1, 1]).
    pub max_radius: f32,
    /// Candidates kept from the ring-key stage (at least the N asked for).
    pub candidates: usize,
}

impl Default for ScanContextConfig {
    fn default() -> Self {
        ScanContextConfig {
            rings: 20,
            sectors: 60,
            max_radius: 1.0,
            candidates: 25,
        }
    }
}

/// Scan Contexts of a set of clouds, with their ring keys.
pub struct ScanContexts {
    pub config: ScanContextConfig,
    /// Flattened ring-major grids (rings × sectors per cloud).
    pub grids: Descriptors,
    pub ring_keys: Descriptors,
    /// Columns of each grid (sector-major, rings each), L2-normalised; zero columns stay zero.
    columns: Vec<f32>,
}

impl ScanContexts {
    pub fn new(clouds: &[Vec<[f32; 3]>], config: ScanContextConfig) -> ScanContexts {
        let (r, s) = (config.rings, config.sectors);
        let grids: Vec<Vec<f32>> = clouds.par_iter().map(|c| describe(c, &config)).collect();
        let ring_keys: Vec<f32> = grids
            .iter()
            .flat_map(|g| (0..r).map(move |i| g[i * s..(i + 1) * s].iter().sum::<f32>() / s as f32))
            .collect();
        let mut columns = Vec::with_capacity(grids.len() * r * s);
        for g in &grids {
            for j in 0..s {
                let col: Vec<f32> = (0..r).map(|i| g[i * s + j]).collect();
                let n = col.iter().map(|v| v * v).sum::<f32>().sqrt();
                columns.extend(col.iter().map(|v| if n > 0.0 { v / n } else { 0.0 }));
            }
        }
        ScanContexts {
            config,
            grids: Descriptors::new(r * s, grids.concat()),
            ring_keys: Descriptors::new(r, ring_keys),
            columns,
        }
    }

    /// Column-shift distance between clouds `a` and `b`, in [0, 1].
    pub fn distance(&self, a: usize, b: usize) -> f32 {
        let (r, s) = (self.config.rings, self.config.sectors);
        let ca = &self.columns[a * r * s..(a + 1) * r * s];
        let cb = &self.columns[b * r * s..(b + 1) * r * s];
        let mut best = f32::INFINITY;
        for shift in 0..s {
            let (mut sum, mut valid) = (0.0f32, 0usize);
            for j in 0..s {
                let x = &ca[j * r..(j + 1) * r];
                let k = (j + shift) % s;
                let y = &cb[k * r..(k + 1) * r];
                let d: f32 = x.iter().zip(y).map(|(p, q)| p * q).sum();
                if x.iter().any(|v| *v != 0.0) && y.iter().any(|v| *v != 0.0) {
                    sum += d;
                    valid += 1;
                }
            }
            let dist = if valid == 0 {
                1.0
            } else {
                1.0 - sum / valid as f32
            };
            best = best.min(dist);
        }
        best
    }
}

/// The ring × sector maximum-height grid of one cloud (heights offset by +1 so that every
/// occupied bin is positive in normalised clouds; empty bins are 0).
pub fn describe(cloud: &[[f32; 3]], c: &ScanContextConfig) -> Vec<f32> {
    let mut grid = vec![0.0f32; c.rings * c.sectors];
    for p in cloud {
        let r = (p[0] * p[0] + p[1] * p[1]).sqrt();
        if r >= c.max_radius {
            continue;
        }
        let ring = ((r / c.max_radius) * c.rings as f32) as usize;
        let angle = p[1].atan2(p[0]) + std::f32::consts::PI;
        let sector = ((angle / std::f32::consts::TAU) * c.sectors as f32) as usize % c.sectors;
        let h = (p[2] + 1.0).max(1e-3);
        let bin = &mut grid[ring.min(c.rings - 1) * c.sectors + sector];
        *bin = bin.max(h);
    }
    grid
}

impl Matcher for ScanContexts {
    fn top_n(
        &self,
        database: &[usize],
        queries: &[usize],
        n: usize,
        admit: &Admit,
    ) -> Vec<Vec<usize>> {
        let keep = self.config.candidates.max(n);
        let candidates = top_n_scored(&self.ring_keys, database, queries, keep, admit);
        queries
            .par_iter()
            .zip(candidates)
            .map(|(&q, cand)| {
                let mut scored: Vec<(usize, f32)> = cand
                    .iter()
                    .map(|&(d, _)| (d, self.distance(q, d)))
                    .collect();
                super::knn::select_best(&mut scored, n);
                scored.into_iter().map(|(d, _)| d).collect()
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_about_z_keeps_the_distance_near_zero() {
        let mut cloud = vec![];
        for i in 0..2000 {
            let a = i as f32 * 0.0137;
            let r = 0.1 + (i % 97) as f32 / 110.0;
            cloud.push([r * a.cos(), r * a.sin(), ((i * 7) % 13) as f32 / 13.0 - 0.5]);
        }
        let turn = 6.0f32.to_radians() * 10.0; // exactly 10 sectors
        let rotated: Vec<[f32; 3]> = cloud
            .iter()
            .map(|p| {
                [
                    p[0] * turn.cos() - p[1] * turn.sin(),
                    p[0] * turn.sin() + p[1] * turn.cos(),
                    p[2],
                ]
            })
            .collect();
        let other: Vec<[f32; 3]> = cloud.iter().map(|p| [p[0] * 0.5, p[1], -p[2]]).collect();
        let sc = ScanContexts::new(&[cloud, rotated, other], ScanContextConfig::default());
        assert!(sc.distance(0, 1) < 0.05, "{}", sc.distance(0, 1));
        assert!(sc.distance(0, 2) > sc.distance(0, 1) + 0.05);
    }
}
