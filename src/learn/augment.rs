//! Training-time augmentation of the reference code (REFERENCE §3), seeded.
//!
//! Per cloud: jitter (σ 0.001, clipped at 0.002), drop a random U(0, 0.1) fraction of points,
//! translate by 0.01·N(0, 1), and with probability 0.4 remove a random block (area scale
//! 0.02–0.33, aspect ratio 0.3–3.3) of the xy bounding box. Per batch: one rotation about z
//! within ±5° and x / y flips with probability 0.25 each. Removed points are replaced by
//! copies of kept ones, so clouds keep their size and max-pooling is unaffected.

use rand::Rng;
use rand_distr::{Distribution, Normal};

#[derive(Clone, Copy, Debug)]
pub struct BatchTransform {
    cos: f32,
    sin: f32,
    flip_x: bool,
    flip_y: bool,
}

impl BatchTransform {
    pub fn sample(rng: &mut impl Rng) -> BatchTransform {
        let a = rng.gen_range(-5.0f32..5.0).to_radians();
        BatchTransform {
            cos: a.cos(),
            sin: a.sin(),
            flip_x: rng.gen::<f32>() < 0.25,
            flip_y: rng.gen::<f32>() < 0.25,
        }
    }

    pub fn apply(&self, p: [f32; 3]) -> [f32; 3] {
        let mut x = self.cos * p[0] - self.sin * p[1];
        let mut y = self.sin * p[0] + self.cos * p[1];
        if self.flip_x {
            x = -x;
        }
        if self.flip_y {
            y = -y;
        }
        [x, y, p[2]]
    }
}

/// Augments one cloud in place.
pub fn augment_cloud(cloud: &mut [[f32; 3]], rng: &mut impl Rng) {
    let n = cloud.len();
    if n == 0 {
        return;
    }
    let jitter = Normal::new(0.0f32, 0.001).unwrap();
    let unit = Normal::new(0.0f32, 1.0).unwrap();
    let shift = [
        0.01 * unit.sample(rng),
        0.01 * unit.sample(rng),
        0.01 * unit.sample(rng),
    ];
    for p in cloud.iter_mut() {
        for a in 0..3 {
            p[a] += jitter.sample(rng).clamp(-0.002, 0.002) + shift[a];
        }
    }
    let mut removed = vec![false; n];
    let drop = rng.gen_range(0.0..0.1);
    for r in removed.iter_mut() {
        *r = rng.gen::<f64>() < drop;
    }
    if rng.gen::<f32>() < 0.4 {
        let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
        for p in cloud.iter() {
            for a in 0..2 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let (w, h) = (hi[0] - lo[0], hi[1] - lo[1]);
        let area = w * h * rng.gen_range(0.02..0.33f32);
        let ratio = (rng.gen_range(0.3f32.ln()..3.3f32.ln())).exp();
        let (bw, bh) = ((area * ratio).sqrt().min(w), (area / ratio).sqrt().min(h));
        let x0 = lo[0] + rng.gen::<f32>() * (w - bw).max(0.0);
        let y0 = lo[1] + rng.gen::<f32>() * (h - bh).max(0.0);
        for (p, r) in cloud.iter().zip(removed.iter_mut()) {
            if p[0] >= x0 && p[0] <= x0 + bw && p[1] >= y0 && p[1] <= y0 + bh {
                *r = true;
            }
        }
    }
    let kept: Vec<usize> = (0..n).filter(|&i| !removed[i]).collect();
    if kept.is_empty() {
        return;
    }
    for i in 0..n {
        if removed[i] {
            cloud[i] = cloud[kept[rng.gen_range(0..kept.len())]];
        }
    }
}
