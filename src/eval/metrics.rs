//! Continual-learning metrics over a recall matrix R (row i: after training step i; column j:
//! test set j; percent). Step i learns environment i, so cells above the diagonal (an
//! environment not learnt yet) enter only mR@1, through the final row.

/// The name of joint training's one step, which learns every environment at once.
pub const JOINT: &str = "joint";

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
    mean_drop(r, |j, t| j..t - 1)
}

/// 1/(T−1) Σ_{j<T} (max_{l ∈ steps(j, T)} R[l][j] − R[T][j]); 0 for a single step.
fn mean_drop<I: Iterator<Item = usize>>(r: &[Vec<f64>], steps: impl Fn(usize, usize) -> I) -> f64 {
    let t = r.len();
    if t < 2 {
        return 0.0;
    }
    let total: f64 = (0..t - 1)
        .map(|j| {
            let best = steps(j, t)
                .map(|l| r[l][j])
                .fold(f64::NEG_INFINITY, f64::max);
            best - r[t - 1][j]
        })
        .sum();
    total / (t - 1) as f64
}

/// mIR@1, the mean incremental recall: 1/T Σ_t mean_{j≤t} R[t][j], the mean over the steps of
/// the recall on the environments learnt so far (LifelongPR's tables). Cells above the
/// diagonal are never read.
pub fn mean_incremental_recall(r: &[Vec<f64>]) -> f64 {
    let per_step: f64 = r
        .iter()
        .enumerate()
        .map(|(t, row)| row[..=t].iter().sum::<f64>() / (t + 1) as f64)
        .sum();
    per_step / r.len() as f64
}

/// Forgetting as InCloud's `IncrementalTracker` computes it, which CCL's and LifelongPR's
/// published tables report: for environment j, the best of R[j][j], R[j+2][j], R[j+3][j], …,
/// R[T][j] minus R[T][j] (the step right after learning j never enters the maximum), averaged
/// over every environment but the last. 0 for a single step. Only the environment learnt
/// just before the last step can count negative forgetting (its maximum is R[j][j] alone).
pub fn forgetting_tracker(r: &[Vec<f64>]) -> f64 {
    mean_drop(r, |j, t| std::iter::once(j).chain(j + 2..t))
}

/// The four figures of a recall matrix, under the names `results.json` and `ccl metrics`
/// give them.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Scores {
    pub mean_recall_at_1: f64,
    pub mir_at_1: f64,
    pub forgetting: f64,
    pub forgetting_tracker: f64,
}

impl Scores {
    /// Step t learnt environment t, except in joint training, whose one step learnt them all
    /// (its mIR@1 is its mR@1 and nothing can be forgotten).
    pub fn of(r: &[Vec<f64>], joint: bool) -> Scores {
        let mean_recall_at_1 = mean_recall(r);
        if joint {
            return Scores {
                mean_recall_at_1,
                mir_at_1: mean_recall_at_1,
                forgetting: 0.0,
                forgetting_tracker: 0.0,
            };
        }
        Scores {
            mean_recall_at_1,
            mir_at_1: mean_incremental_recall(r),
            forgetting: forgetting(r),
            forgetting_tracker: forgetting_tracker(r),
        }
    }
}
