//! Training tuples through the grid index agree with brute force.

use ccl::data::tuples::Tuples;
use proptest::prelude::*;

fn brute(positions: &[[f64; 2]], radius: f64, include_self: bool) -> Vec<Vec<u32>> {
    (0..positions.len())
        .map(|i| {
            (0..positions.len())
                .filter(|&j| {
                    (include_self || i != j)
                        && ((positions[i][0] - positions[j][0]).powi(2)
                            + (positions[i][1] - positions[j][1]).powi(2))
                        .sqrt()
                            <= radius
                })
                .map(|j| j as u32)
                .collect()
        })
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn tuples_equal_brute_force(
        pts in prop::collection::vec((-300.0f64..300.0, -300.0f64..300.0), 1..300),
        positive in 1.0f64..30.0,
        extra in 0.0f64..40.0,
    ) {
        let positions: Vec<[f64; 2]> = pts.iter().map(|&(x, y)| [x + 5_735_000.0, y + 620_000.0]).collect();
        let t = Tuples::build(&positions, positive, positive + extra);
        prop_assert_eq!(&t.positives, &brute(&positions, positive, false));
        prop_assert_eq!(&t.non_negatives, &brute(&positions, positive + extra, true));
        for i in 0..positions.len() {
            prop_assert!(!t.is_negative(i, i));
            for &p in &t.positives[i] {
                prop_assert!(!t.is_negative(i, p as usize));
            }
        }
    }
}
