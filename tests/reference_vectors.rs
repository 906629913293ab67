//! Known answers for the recall protocols and the continual-learning metrics, from the
//! reference vectors (`CCL_VECTORS` overrides the fixture).

mod common;

use ccl::data::environment::Session;
use ccl::eval::knn::{Descriptors, Euclidean};
use ccl::eval::metrics::{forgetting, mean_recall};
use ccl::eval::recall::{multi_session, single_session};
use common::{matrix, vector_case};

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-6 * b.abs().max(1.0)
}

#[test]
fn multi_session_recall_matches_reference() {
    let case = vector_case("multi_session_recall");
    let threshold = case["inputs"]["threshold_m"].as_f64().unwrap();
    let mut rows = vec![];
    let mut positions = vec![];
    let mut sessions = vec![];
    for (r, run) in case["inputs"]["runs"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
    {
        let d = matrix(&run["descriptors"]);
        let p = matrix(&run["positions"]);
        let start = rows.len();
        rows.extend(
            d.into_iter()
                .map(|v| v.into_iter().map(|x| x as f32).collect::<Vec<f32>>()),
        );
        positions.extend(p.into_iter().map(|v| [v[0], v[1]]));
        let members: Vec<usize> = (start..rows.len()).collect();
        sessions.push(Session {
            run: r,
            group: String::new(),
            database: members.clone(),
            queries: members,
        });
    }
    let desc = Descriptors::from_rows(&rows);
    let got = multi_session(&Euclidean(&desc), &positions, &sessions, threshold);
    let want = &case["expected"];
    assert!(
        close(got.recall_at_1, want["recall_at_1"].as_f64().unwrap()),
        "{got:?}"
    );
    assert!(
        close(
            got.recall_at_1_percent,
            want["recall_at_1_percent"].as_f64().unwrap()
        ),
        "{got:?}"
    );
    for (i, j, r1, r1p) in &got.pairs {
        let key = format!("{i},{j}");
        assert!(
            close(*r1, want["pairs_recall_at_1"][&key].as_f64().unwrap()),
            "pair {key}"
        );
        assert!(
            close(
                *r1p,
                want["pairs_recall_at_1_percent"][&key].as_f64().unwrap()
            ),
            "pair {key}"
        );
    }
    assert_eq!(
        got.pairs.len(),
        want["pairs_recall_at_1"].as_object().unwrap().len()
    );
}

#[test]
fn single_session_recall_matches_reference() {
    let case = vector_case("single_session_recall");
    let i = &case["inputs"];
    let rows: Vec<Vec<f32>> = matrix(&i["descriptors"])
        .into_iter()
        .map(|v| v.into_iter().map(|x| x as f32).collect())
        .collect();
    let positions: Vec<[f64; 2]> = matrix(&i["positions"])
        .into_iter()
        .map(|v| [v[0], v[1]])
        .collect();
    let seconds: Vec<f64> = i["timestamps_s"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    let desc = Descriptors::from_rows(&rows);
    let seq: Vec<usize> = (0..rows.len()).collect();
    let got = single_session(
        &Euclidean(&desc),
        &positions,
        &seconds,
        &[seq],
        i["threshold_m"].as_f64().unwrap(),
        i["exclude_recent_s"].as_f64().unwrap(),
    );
    assert_eq!(
        got.revisits as u64,
        case["expected"]["revisits"].as_u64().unwrap()
    );
    assert!(
        close(
            got.recall_at_1,
            case["expected"]["recall_at_1"].as_f64().unwrap()
        ),
        "{got:?}"
    );
}

#[test]
fn protocol_metrics_match_reference() {
    let case = vector_case("protocol_metrics");
    let r = matrix(&case["inputs"]["recall_matrix"]);
    assert!(close(
        mean_recall(&r),
        case["expected"]["mean_recall_at_1"].as_f64().unwrap()
    ));
    assert!(close(
        forgetting(&r),
        case["expected"]["forgetting"].as_f64().unwrap()
    ));
}

#[test]
fn forgetting_laws() {
    // No forgetting when nothing drops; exactly the drop when one environment drops.
    let flat = vec![vec![80.0, 10.0], vec![80.0, 90.0]];
    assert_eq!(forgetting(&flat), 0.0);
    let drop = vec![
        vec![80.0, 10.0, 5.0],
        vec![90.0, 70.0, 5.0],
        vec![60.0, 70.0, 90.0],
    ];
    assert!((forgetting(&drop) - 15.0).abs() < 1e-12); // (90−60 + 70−70) / 2
    assert_eq!(forgetting(&[vec![50.0]]), 0.0);
}
