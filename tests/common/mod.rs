//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The reference vectors: `$CCL_VECTORS`, or the copy in `tests/fixtures/`.
pub fn vectors_path() -> PathBuf {
    std::env::var_os("CCL_VECTORS")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/reference.json")
        })
}

pub fn vector_case(name: &str) -> serde_json::Value {
    let path = vectors_path();
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let all: serde_json::Value = serde_json::from_str(&text).unwrap();
    all["cases"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == name)
        .unwrap_or_else(|| panic!("no case `{name}` in {}", path.display()))
        .clone()
}

pub fn matrix(v: &serde_json::Value) -> Vec<Vec<f64>> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        })
        .collect()
}

/// One smoke benchmark per test binary (generation takes seconds).
pub fn smoke() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        ccl::sim::generate(&ccl::sim::GenerateOptions {
            preset: ccl::sim::Preset::Smoke,
            out: dir.path().join("bench"),
            seed: 7,
            points: 4096,
            progress: false,
        })
        .unwrap();
        dir
    })
    .path()
}

pub fn smoke_protocol() -> PathBuf {
    smoke().join("bench/protocol.toml")
}

/// Runs the `ccl` binary; returns (exit code, stdout, stderr).
pub fn ccl(args: &[&str]) -> (i32, String, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_ccl"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}
