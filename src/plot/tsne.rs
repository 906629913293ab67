//! Exact t-SNE (van der Maaten & Hinton, 2008) for the few hundred descriptors a figure
//! shows: Gaussian affinities calibrated to a perplexity by bisection, symmetrised, and a
//! Student-t embedding fitted by gradient descent with momentum and early exaggeration.
//! O(N²) per iteration, which is milliseconds at N ≈ 1000; Barnes–Hut pays off only beyond.

use rand::{Rng, SeedableRng};

/// Settings of an embedding.
#[derive(Clone, Copy, Debug)]
pub struct TsneOptions {
    pub perplexity: f64,
    pub iterations: usize,
    pub learning_rate: f64,
    pub seed: u64,
}

impl Default for TsneOptions {
    fn default() -> Self {
        TsneOptions {
            perplexity: 30.0,
            iterations: 750,
            learning_rate: 200.0,
            seed: 1,
        }
    }
}

fn squared_distances(x: &[Vec<f32>]) -> Vec<f64> {
    let n = x.len();
    let mut d = vec![0.0; n * n];
    for i in 0..n {
        for j in i + 1..n {
            let v: f64 = x[i]
                .iter()
                .zip(&x[j])
                .map(|(a, b)| ((a - b) as f64).powi(2))
                .sum();
            d[i * n + j] = v;
            d[j * n + i] = v;
        }
    }
    d
}

/// Joint probabilities P (symmetric, summing to 1) at the given perplexity.
fn affinities(d: &[f64], n: usize, perplexity: f64) -> Vec<f64> {
    let target = perplexity.min((n.max(2) - 1) as f64).ln();
    let mut p = vec![0.0; n * n];
    for i in 0..n {
        let row = &d[i * n..(i + 1) * n];
        let (mut lo, mut hi, mut beta) = (0.0, f64::INFINITY, 1.0);
        for _ in 0..64 {
            let mut sum = 0.0;
            let mut weighted = 0.0;
            for (j, &dij) in row.iter().enumerate() {
                if j != i {
                    let w = (-beta * dij).exp();
                    sum += w;
                    weighted += w * dij;
                }
            }
            let sum = sum.max(1e-300);
            let entropy = sum.ln() + beta * weighted / sum;
            if (entropy - target).abs() < 1e-5 {
                break;
            }
            if entropy > target {
                lo = beta;
                beta = if hi.is_finite() {
                    (beta + hi) / 2.0
                } else {
                    beta * 2.0
                };
            } else {
                hi = beta;
                beta = (beta + lo) / 2.0;
            }
        }
        let mut sum = 0.0;
        for j in 0..n {
            if j != i {
                p[i * n + j] = (-beta * row[j]).exp();
                sum += p[i * n + j];
            }
        }
        for j in 0..n {
            p[i * n + j] /= sum.max(1e-300);
        }
    }
    let mut joint = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            joint[i * n + j] = ((p[i * n + j] + p[j * n + i]) / (2.0 * n as f64)).max(1e-12);
        }
    }
    joint
}

/// A 2-D embedding of `x` (rows of equal length).
pub fn tsne(x: &[Vec<f32>], opts: &TsneOptions) -> Vec<[f64; 2]> {
    let n = x.len();
    if n < 2 {
        return vec![[0.0, 0.0]; n];
    }
    // Distances scaled to a unit mean keep the bisection well conditioned.
    let mut d = squared_distances(x);
    let mean = d.iter().sum::<f64>() / (n * (n - 1)) as f64;
    if mean > 0.0 {
        d.iter_mut().for_each(|v| *v /= mean);
    }
    let p = affinities(&d, n, opts.perplexity);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed);
    let mut y: Vec<[f64; 2]> = (0..n)
        .map(|_| [rng.gen_range(-1e-2..1e-2), rng.gen_range(-1e-2..1e-2)])
        .collect();
    let mut velocity = vec![[0.0; 2]; n];
    let mut gains = vec![[1.0; 2]; n];
    let mut q = vec![0.0; n * n];
    for it in 0..opts.iterations {
        let exaggeration = if it < 100 { 12.0 } else { 1.0 };
        let momentum = if it < 250 { 0.5 } else { 0.8 };
        let mut z = 0.0;
        for i in 0..n {
            for j in i + 1..n {
                let dy = [y[i][0] - y[j][0], y[i][1] - y[j][1]];
                let w = 1.0 / (1.0 + dy[0] * dy[0] + dy[1] * dy[1]);
                q[i * n + j] = w;
                q[j * n + i] = w;
                z += 2.0 * w;
            }
        }
        for i in 0..n {
            let mut grad = [0.0; 2];
            for j in 0..n {
                if i == j {
                    continue;
                }
                let w = q[i * n + j];
                let coeff = 4.0 * (exaggeration * p[i * n + j] - w / z) * w;
                grad[0] += coeff * (y[i][0] - y[j][0]);
                grad[1] += coeff * (y[i][1] - y[j][1]);
            }
            for k in 0..2 {
                let same = (grad[k] > 0.0) == (velocity[i][k] > 0.0);
                gains[i][k] = if same {
                    (gains[i][k] * 0.8_f64).max(0.01)
                } else {
                    gains[i][k] + 0.2
                };
                velocity[i][k] =
                    momentum * velocity[i][k] - opts.learning_rate * gains[i][k] * grad[k];
            }
        }
        for i in 0..n {
            y[i][0] += velocity[i][0];
            y[i][1] += velocity[i][1];
        }
        let c = y.iter().fold([0.0; 2], |a, p| [a[0] + p[0], a[1] + p[1]]);
        for p in y.iter_mut() {
            p[0] -= c[0] / n as f64;
            p[1] -= c[1] / n as f64;
        }
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn separated_clusters_stay_separated() {
        // Three tight clusters in 16-D, far apart.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut x = vec![];
        let mut label = vec![];
        for c in 0..3 {
            for _ in 0..40 {
                let row: Vec<f32> = (0..16)
                    .map(|d| if d == c * 5 { 10.0 } else { 0.0 } + rng.gen_range(-0.3..0.3))
                    .collect();
                x.push(row);
                label.push(c);
            }
        }
        let y = tsne(
            &x,
            &TsneOptions {
                perplexity: 10.0,
                ..Default::default()
            },
        );
        // Every point's nearest embedded neighbour is of its own cluster, and the clusters'
        // centres are far apart relative to their spread.
        for i in 0..y.len() {
            let nearest = (0..y.len())
                .filter(|&j| j != i)
                .min_by(|&a, &b| {
                    let d = |j: usize| (y[i][0] - y[j][0]).powi(2) + (y[i][1] - y[j][1]).powi(2);
                    d(a).total_cmp(&d(b))
                })
                .unwrap();
            assert_eq!(label[i], label[nearest], "point {i}");
        }
        let centre = |c: usize| {
            let pts: Vec<&[f64; 2]> = y
                .iter()
                .zip(&label)
                .filter(|(_, &l)| l == c)
                .map(|(p, _)| p)
                .collect();
            let m = pts.iter().fold([0.0; 2], |a, p| [a[0] + p[0], a[1] + p[1]]);
            let m = [m[0] / pts.len() as f64, m[1] / pts.len() as f64];
            let spread = pts
                .iter()
                .map(|p| ((p[0] - m[0]).powi(2) + (p[1] - m[1]).powi(2)).sqrt())
                .sum::<f64>()
                / pts.len() as f64;
            (m, spread)
        };
        let (a, sa) = centre(0);
        let (b, sb) = centre(1);
        let gap = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        assert!(gap > 3.0 * (sa + sb), "gap {gap}, spreads {sa} {sb}");
        // Deterministic for a seed.
        assert_eq!(
            y,
            tsne(
                &x,
                &TsneOptions {
                    perplexity: 10.0,
                    ..Default::default()
                }
            )
        );
    }
}
