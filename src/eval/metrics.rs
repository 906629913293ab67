//! Continual-learning metrics over a recall matrix R (row i: after training step i; column j:
//! test set j; percent).

/// mR@1: the mean of the final row.
pub fn mean_recall(r: &[Vec<f64>]) -> f64 {
    let last = r.last().expect("non-empty recall matrix");
    last.iter().sum::<f64>() / last.len() as f64
}

/// Forgetting F = 1/(T−1) Σ_{j<T} ( max_{l∈[j, T−1]} R[l][j] − R[T][j] ), with 1-based steps.
///
/// This is the standard form (Chaudhry et al.). The paper prints a garbled formula and the
/// authors' tracker skips one step in the max; we take the maximum over every step from the one
/// that learnt environment j up to the step before the last. 0 for a single step.
pub fn forgetting(r: &[Vec<f64>]) -> f64 {
    let t = r.len();
    if t < 2 {
        return 0.0;
    }
    let last = &r[t - 1];
    let total: f64 = (0..t - 1)
        .map(|j| {
            let best = (j..t - 1)
                .map(|l| r[l][j])
                .fold(f64::NEG_INFINITY, f64::max);
            best - last[j]
        })
        .sum();
    total / (t - 1) as f64
}
