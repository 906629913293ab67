//! Arbitrary bytes as a bag: `ccl ingest mcap` must return an error or a result, never panic.
//!
//! `cargo +nightly fuzz run ingest_mcap` (from the repository root; seed the corpus with the
//! bags `ccl generate --format mcap` writes for more coverage).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("fuzz.mcap");
    std::fs::write(&bag, data).unwrap();
    let _ = ccl::ros::ingest(&ccl::ros::IngestOptions {
        bag,
        out: dir.path().join("site"),
        ..Default::default()
    });
});
