//! The continual-learning metrics beside the textbook ones: mIR@1 and the forgetting figure of
//! the published tables (InCloud's tracker), their laws, and `ccl metrics` on matrix files.

mod common;

use ccl::eval::metrics::{
    forgetting, forgetting_tracker, mean_incremental_recall, mean_recall, Scores,
};
use proptest::prelude::*;

/// LifelongPR's Seq1 fine-tuning matrix for PointNetVLAD on the real datasets (rows: after
/// each step; the published figures: mIR@1 60.92, mR@1 58.14, tracker F 19.84).
const LIFELONGPR_FT_CSV: &str = "after_step,Oxford,DCC,Riverside,In-house
Oxford,76.31,-,-,-
DCC,51.40,57.59,,
Riverside,54.61,36.81,72.71,-
In-house,46.55,30.91,69.65,85.48
";

fn write(dir: &std::path::Path, name: &str, text: &str) -> String {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_string()
}

#[test]
fn published_matrix_gives_the_published_figures() {
    let tmp = tempfile::tempdir().unwrap();
    let path = write(tmp.path(), "lifelongpr.csv", LIFELONGPR_FT_CSV);
    let (code, stdout, stderr) = common::ccl(&["metrics", &path, "--json", "-"]);
    assert_eq!(code, 0, "{stderr}");
    let s: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    for (key, published) in [
        ("mir_at_1", 60.92),
        ("mean_recall_at_1", 58.14),
        ("forgetting_tracker", 19.84),
    ] {
        let got = s[key].as_f64().unwrap();
        assert!((got - published).abs() < 0.01, "{key}: {got}");
    }
    let (code, stdout, _) = common::ccl(&["metrics", &path]);
    assert_eq!(code, 0);
    assert!(
        stdout.contains("mIR@1 60.92") && stdout.contains("tracker F 19.8"),
        "{stdout}"
    );
}

#[test]
fn the_tracker_skips_the_step_after_learning() {
    // Oxford peaks right after the DCC step: the textbook F counts that peak, the tracker not.
    let r = vec![
        vec![70.0, 0.0, 0.0],
        vec![80.0, 60.0, 0.0],
        vec![50.0, 40.0, 90.0],
    ];
    assert!((forgetting(&r) - (30.0 + 20.0) / 2.0).abs() < 1e-12);
    assert!((forgetting_tracker(&r) - (20.0 + 20.0) / 2.0).abs() < 1e-12);
    // mIR@1: (70 + (80 + 60) / 2 + (50 + 40 + 90) / 3) / 3.
    assert!((mean_incremental_recall(&r) - (70.0 + 70.0 + 60.0) / 3.0).abs() < 1e-12);
    // Joint training's one step learnt everything: its mIR@1 is its mR@1, nothing forgotten.
    let joint = Scores::of(&[vec![40.0, 60.0]], true);
    assert_eq!((joint.mir_at_1, joint.forgetting_tracker), (50.0, 0.0));
}

fn matrix(t: usize) -> impl Strategy<Value = Vec<Vec<f64>>> {
    proptest::collection::vec(proptest::collection::vec(0.0..100.0f64, t), t)
}

proptest! {
    #[test]
    fn metric_laws(r in (1usize..6).prop_flat_map(matrix)) {
        let t = r.len();
        // The tracker's maximum includes the last step for every environment but the one learnt
        // just before it, so only that one can count a gain.
        if t >= 2 {
            let gain = (r[t - 1][t - 2] - r[t - 2][t - 2]).max(0.0);
            prop_assert!(forgetting_tracker(&r) * (t - 1) as f64 >= -gain - 1e-9);
        }
        // mIR@1 is a mean of recalls on learnt environments.
        let seen: Vec<f64> = (0..t).flat_map(|i| r[i][..=i].to_vec()).collect();
        let mir = mean_incremental_recall(&r);
        prop_assert!(mir >= seen.iter().cloned().fold(f64::INFINITY, f64::min) - 1e-9);
        prop_assert!(mir <= seen.iter().cloned().fold(f64::NEG_INFINITY, f64::max) + 1e-9);
        // Cells above the diagonal enter nothing but mR@1's final row.
        let mut masked = r.clone();
        for (i, row) in masked.iter_mut().enumerate().take(t - 1) {
            for v in &mut row[i + 1..] {
                *v = f64::NAN;
            }
        }
        let (a, b) = (Scores::of(&r, false), Scores::of(&masked, false));
        prop_assert_eq!(a, b);
        prop_assert_eq!(a.mean_recall_at_1, mean_recall(&r));
    }

    #[test]
    fn recall_that_only_falls_gives_one_forgetting(r in (2usize..6).prop_flat_map(matrix)) {
        // Each column sorted to fall after its learning step: its best is the step that learnt
        // it, which both definitions take, so they agree.
        let mut r = r;
        let t = r.len();
        for j in 0..t {
            let mut col: Vec<f64> = (j..t).map(|i| r[i][j]).collect();
            col.sort_by(|a, b| b.total_cmp(a));
            for (k, v) in col.into_iter().enumerate() {
                r[j + k][j] = v;
            }
        }
        prop_assert!((forgetting(&r) - forgetting_tracker(&r)).abs() < 1e-9);
    }
}

#[test]
fn bad_matrix_files_are_refused_naming_the_file_and_the_cell() {
    let tmp = tempfile::tempdir().unwrap();
    let cases = [
        (
            "ragged.csv",
            "after_step,a,b\na,50,-\nb,40\n",
            "found record with 2 fields",
        ),
        (
            "word.csv",
            "after_step,a,b\na,fifty,-\nb,40,60\n",
            "`fifty` is not a number",
        ),
        (
            "range.csv",
            "after_step,a,b\na,50,-\nb,140,60\n",
            "outside [0, 100]",
        ),
        (
            "negative.csv",
            "after_step,a,b\na,-5,-\nb,40,60\n",
            "outside [0, 100]",
        ),
        (
            "missing.csv",
            "after_step,a,b\na,-,-\nb,40,60\n",
            "line 2, `a`: recall missing",
        ),
        (
            "final.csv",
            "after_step,a,b\na,50,-\nb,40,-\n",
            "line 3, `b`: recall missing",
        ),
        (
            "order.csv",
            "after_step,a,b\nb,50,-\na,40,60\n",
            "line 2: step `b`",
        ),
        (
            "header.csv",
            "step,a,b\na,50,-\nb,40,60\n",
            "header must be",
        ),
        (
            "repeated.csv",
            "after_step,a,a\na,50,-\na,40,60\n",
            "repeated",
        ),
        ("empty.csv", "after_step,a,b\n", "no steps"),
        (
            "joint.csv",
            "after_step,a,b\njoint,50,60\nb,40,60\n",
            "only row",
        ),
    ];
    for (name, text, expected) in cases {
        let path = write(tmp.path(), name, text);
        let (code, stdout, stderr) = common::ccl(&["metrics", &path]);
        assert_ne!(code, 0, "{name}: {stdout}");
        assert!(
            stderr.contains(name) && stderr.contains(expected) && stderr.lines().count() == 1,
            "{name}: {stderr}"
        );
    }
    let (code, _, stderr) = common::ccl(&["metrics", "/nonexistent/m.csv"]);
    assert_ne!(code, 0);
    assert!(stderr.contains("/nonexistent/m.csv"), "{stderr}");
    // Joint training's one row is a valid matrix.
    let path = write(tmp.path(), "joint-ok.csv", "after_step,a,b\njoint,50,60\n");
    let (code, stdout, stderr) = common::ccl(&["metrics", &path, "--json", "-"]);
    assert_eq!(code, 0, "{stderr}");
    let s: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(s["mir_at_1"], 55.0);
}
