//! Point-cloud preprocessing shared by every benchmark: ground removal, cropping, voxel
//! downsampling to a fixed size, padding by resampling, and normalisation into [−1, 1].
//!
//! The synthetic Oxford-like and in-house-like writers use the same functions to build their
//! submaps as the MulRan reader uses on raw scans, so the pipelines stay one.

use rand::Rng;
use std::collections::HashMap;

/// A point cloud: x, y, z.
pub type Cloud = Vec<[f32; 3]>;

/// Why a cloud could not be prepared.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PrepareError {
    #[error("no points left after {0}")]
    Empty(&'static str),
}

/// Removes the ground: points less than `height` above the local ground level, where the
/// ground level of a `cell`-sized column is the lowest point in it and its 8 neighbours.
/// Works on gentle slopes because the estimate is local.
pub fn remove_ground(points: &[[f32; 3]], cell: f32, height: f32) -> Cloud {
    let key = |p: &[f32; 3]| ((p[0] / cell).floor() as i32, (p[1] / cell).floor() as i32);
    let mut lowest: HashMap<(i32, i32), f32> = HashMap::with_capacity(points.len() / 8);
    for p in points {
        let e = lowest.entry(key(p)).or_insert(f32::INFINITY);
        *e = e.min(p[2]);
    }
    let level = |(cx, cy): (i32, i32)| {
        let mut m = f32::INFINITY;
        for dy in -1..=1 {
            for dx in -1..=1 {
                if let Some(&z) = lowest.get(&(cx + dx, cy + dy)) {
                    m = m.min(z);
                }
            }
        }
        m
    };
    let mut cache: HashMap<(i32, i32), f32> = HashMap::with_capacity(lowest.len());
    points
        .iter()
        .filter(|p| {
            let k = key(p);
            let g = *cache.entry(k).or_insert_with(|| level(k));
            p[2] >= g + height
        })
        .copied()
        .collect()
}

/// Keeps points whose horizontal distance from the origin is within `radius`.
pub fn crop_radius(points: &[[f32; 3]], radius: f32) -> Cloud {
    let r2 = radius * radius;
    points
        .iter()
        .filter(|p| p[0] * p[0] + p[1] * p[1] <= r2)
        .copied()
        .collect()
}

/// One point per occupied voxel of edge `voxel`: the centroid of the voxel's points, in the
/// order of the voxels' keys (deterministic).
pub fn voxel_downsample(points: &[[f32; 3]], voxel: f32) -> Cloud {
    let mut keyed: Vec<((i32, i32, i32), usize)> = points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            (
                (
                    (p[0] / voxel).floor() as i32,
                    (p[1] / voxel).floor() as i32,
                    (p[2] / voxel).floor() as i32,
                ),
                i,
            )
        })
        .collect();
    keyed.sort_unstable();
    let mut out = Vec::new();
    let mut i = 0;
    while i < keyed.len() {
        let mut j = i;
        let mut sum = [0.0f64; 3];
        while j < keyed.len() && keyed[j].0 == keyed[i].0 {
            let p = points[keyed[j].1];
            sum[0] += p[0] as f64;
            sum[1] += p[1] as f64;
            sum[2] += p[2] as f64;
            j += 1;
        }
        let n = (j - i) as f64;
        out.push([
            (sum[0] / n) as f32,
            (sum[1] / n) as f32,
            (sum[2] / n) as f32,
        ]);
        i = j;
    }
    out
}

/// Number of voxels of edge `voxel` that hold a point.
fn occupied_voxels(points: &[[f32; 3]], voxel: f32, keys: &mut Vec<u64>) -> usize {
    keys.clear();
    keys.extend(points.iter().map(|p| {
        let k = |v: f32| ((v / voxel).floor() as i64 + (1 << 20)) as u64 & 0x1F_FFFF;
        k(p[0]) << 42 | k(p[1]) << 21 | k(p[2])
    }));
    keys.sort_unstable();
    keys.dedup();
    keys.len()
}

/// Voxel-downsamples to at most `n` points, choosing (by bisection on a log scale) the
/// smallest voxel size that gets there, so the result keeps as much detail as `n` allows.
pub fn downsample_to(points: &[[f32; 3]], n: usize) -> Cloud {
    if points.len() <= n {
        return points.to_vec();
    }
    let extent = bounding_extent(points);
    // Voxel counts are only counted while searching (cheap u64 keys); centroids once at the end.
    let (mut lo, mut hi) = (extent * 1e-5, extent.max(1e-3));
    let mut keys = Vec::with_capacity(points.len());
    for _ in 0..14 {
        let mid = (lo * hi).sqrt();
        if occupied_voxels(points, mid, &mut keys) <= n {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    let best = voxel_downsample(points, hi);
    debug_assert!(best.len() <= n);
    best
}

fn bounding_extent(points: &[[f32; 3]]) -> f32 {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (0..3).map(|a| hi[a] - lo[a]).fold(1e-3, f32::max)
}

/// Pads to exactly `n` points by repeating randomly chosen points (or truncates).
pub fn pad_to(mut points: Cloud, n: usize, rng: &mut impl Rng) -> Cloud {
    let have = points.len();
    points.truncate(n);
    while points.len() < n && have > 0 {
        let p = points[rng.gen_range(0..have.min(n))];
        points.push(p);
    }
    points
}

fn centroid(points: &[[f32; 3]]) -> [f32; 3] {
    let mut c = [0.0f64; 3];
    for p in points {
        for a in 0..3 {
            c[a] += p[a] as f64;
        }
    }
    let n = points.len().max(1) as f64;
    [(c[0] / n) as f32, (c[1] / n) as f32, (c[2] / n) as f32]
}

/// The PointNetVLAD benchmark recipe after ground removal: downsample to ≤ `n`, refill to `n`,
/// centre on the centroid, scale by 0.5 / mean distance to the centroid, drop points outside
/// [−1, 1]³ and refill again.
pub fn prepare_pnv(
    points: &[[f32; 3]],
    n: usize,
    rng: &mut impl Rng,
) -> Result<Cloud, PrepareError> {
    if points.is_empty() {
        return Err(PrepareError::Empty("ground removal"));
    }
    let cloud = pad_to(downsample_to(points, n), n, rng);
    let c = centroid(&cloud);
    let mean_dist = cloud
        .iter()
        .map(|p| {
            (((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)) as f64).sqrt()
        })
        .sum::<f64>()
        / n as f64;
    let scale = if mean_dist > 1e-9 {
        0.5 / mean_dist
    } else {
        1.0
    } as f32;
    let inside: Cloud = cloud
        .iter()
        .map(|p| {
            [
                (p[0] - c[0]) * scale,
                (p[1] - c[1]) * scale,
                (p[2] - c[2]) * scale,
            ]
        })
        .filter(|p| p.iter().all(|v| v.abs() <= 1.0))
        .collect();
    if inside.is_empty() {
        return Err(PrepareError::Empty("normalisation"));
    }
    Ok(pad_to(inside, n, rng))
}

/// Parameters of the MulRan preprocessing (REFERENCE §8).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanPreprocessing {
    pub min_range_m: f32,
    pub max_range_m: f32,
    pub ground_cell_m: f32,
    pub ground_height_m: f32,
    pub crop_radius_m: f32,
}

impl Default for ScanPreprocessing {
    fn default() -> Self {
        ScanPreprocessing {
            min_range_m: 0.1,
            max_range_m: 80.0,
            ground_cell_m: 2.0,
            ground_height_m: 0.25,
            crop_radius_m: 25.0,
        }
    }
}

/// The MulRan recipe on a raw scan in the sensor frame: range filter, ground removal, crop,
/// voxel downsampling to ≤ `n`, padding to `n`, centring x/y and division by the crop radius.
pub fn prepare_scan(
    points: &[[f32; 3]],
    n: usize,
    p: &ScanPreprocessing,
    rng: &mut impl Rng,
) -> Result<Cloud, PrepareError> {
    let (r0, r1) = (p.min_range_m * p.min_range_m, p.max_range_m * p.max_range_m);
    let ranged: Cloud = points
        .iter()
        .filter(|q| {
            let r = q[0] * q[0] + q[1] * q[1] + q[2] * q[2];
            r > r0 && r < r1
        })
        .copied()
        .collect();
    if ranged.is_empty() {
        return Err(PrepareError::Empty("range filtering"));
    }
    let above = remove_ground(&ranged, p.ground_cell_m, p.ground_height_m);
    let cropped = crop_radius(&above, p.crop_radius_m);
    if cropped.is_empty() {
        return Err(PrepareError::Empty("ground removal and cropping"));
    }
    let cloud = pad_to(downsample_to(&cropped, n), n, rng);
    let c = centroid(&cloud);
    let s = 1.0 / p.crop_radius_m;
    Ok(cloud
        .iter()
        .map(|q| {
            [
                ((q[0] - c[0]) * s).clamp(-1.0, 1.0),
                ((q[1] - c[1]) * s).clamp(-1.0, 1.0),
                (q[2] * s).clamp(-1.0, 1.0),
            ]
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn rng() -> rand_chacha::ChaCha8Rng {
        rand_chacha::ChaCha8Rng::seed_from_u64(7)
    }

    #[test]
    fn ground_removal_keeps_objects_on_a_slope() {
        let mut pts = vec![];
        for i in 0..100 {
            for j in 0..100 {
                let (x, y) = (i as f32 * 0.3, j as f32 * 0.3);
                pts.push([x, y, 0.05 * x]); // 5 % slope
            }
        }
        for k in 0..50 {
            pts.push([15.0, 15.0, 0.75 + 1.0 + k as f32 * 0.1]); // a pole
        }
        let kept = remove_ground(&pts, 2.0, 0.25);
        assert_eq!(kept.len(), 50);
    }

    #[test]
    fn downsample_to_never_exceeds_and_pads_exactly() {
        let mut r = rng();
        let pts: Cloud = (0..20000)
            .map(|_| {
                [
                    r.gen_range(-10.0..10.0),
                    r.gen_range(-10.0..10.0),
                    r.gen_range(0.0..5.0),
                ]
            })
            .collect();
        let d = downsample_to(&pts, 4096);
        assert!(d.len() <= 4096 && d.len() > 3000, "{}", d.len());
        let c = prepare_pnv(&pts, 4096, &mut r).unwrap();
        assert_eq!(c.len(), 4096);
        assert!(c.iter().all(|p| p.iter().all(|v| v.abs() <= 1.0)));
    }

    #[test]
    fn scan_preparation_fails_cleanly_on_ground_only() {
        let pts: Cloud = (0..1000)
            .map(|i| [i as f32 * 0.01 + 1.0, 0.0, -1.8])
            .collect();
        let e = prepare_scan(&pts, 128, &ScanPreprocessing::default(), &mut rng());
        assert!(matches!(e, Err(PrepareError::Empty(_))));
    }
}
