//! The statistics tables and benchmarks report: mean and standard deviation over seeds (and
//! their "mean ± std" text), and the median (of timed batches, of transfer ratios).

/// Mean and sample standard deviation (0 for a single value).
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n.max(1.0);
    let var = if v.len() > 1 {
        v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (mean, var.sqrt())
}

/// The median: the middle value, or the mean of the middle two for an even count; `None`
/// for no values.
pub fn median(values: &[f64]) -> Option<f64> {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(sorted[n / 2]),
        _ => Some((sorted[n / 2 - 1] + sorted[n / 2]) / 2.0),
    }
}

/// "mean ± std" over seeds, or the one value where there is one seed (no spread to show).
pub fn mean_pm(v: &[f64]) -> String {
    let (m, sd) = mean_std(v);
    if v.len() > 1 {
        format!("{m:.1} ± {sd:.1}")
    } else {
        format!("{m:.1}")
    }
}

/// "1 seed", "3 seeds": a count of seeds as a table's caption says it.
pub fn seeds(n: usize) -> String {
    format!("{n} seed{}", if n == 1 { "" } else { "s" })
}

#[cfg(test)]
mod tests {
    use super::{mean_pm, mean_std, median};

    #[test]
    fn the_median_is_the_middle_value_or_the_mean_of_the_middle_two() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 30.0, 2.0]), Some(3.0));
        assert_eq!(median(&[0.5]), Some(0.5));
        assert_eq!(median(&[]), None);
    }

    #[test]
    fn one_seed_shows_no_spread() {
        assert_eq!(mean_pm(&[50.0]), "50.0");
        assert_eq!(mean_pm(&[1.0, 3.0]), "2.0 ± 1.4");
    }

    #[test]
    fn the_spread_is_the_sample_standard_deviation() {
        assert_eq!(mean_std(&[2.0]), (2.0, 0.0));
        let (m, s) = mean_std(&[1.0, 3.0]);
        assert_eq!(m, 2.0);
        assert!((s - 2f64.sqrt()).abs() < 1e-12);
    }
}
