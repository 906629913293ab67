//! The usage example (examples/continual_step.rs) builds and runs on the smoke preset: a
//! learner trained for one step scores a recall on every environment.

#[path = "../examples/continual_step.rs"]
mod continual_step;

#[test]
fn the_usage_example_trains_a_step_and_scores_every_environment() {
    let tmp = tempfile::tempdir().unwrap();
    let recalls = continual_step::run(&tmp.path().join("smoke")).unwrap();
    assert_eq!(recalls.len(), 4);
    assert!(
        recalls.iter().all(|r| (0.0..=100.0).contains(r)),
        "{recalls:?}"
    );
    assert!(recalls.iter().any(|&r| r > 0.0), "{recalls:?}");
}
