//! Helpers shared by the integration tests.
#![allow(dead_code)]

pub mod tiny_bag;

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
            realism: ccl::sim::Realism::full(),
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

/// Runs `body` in a child process of this test binary, one child for every test of `group`
/// (the binary's tests that use this, `name` among them), so that they share one process's
/// compiled wgpu kernels. The child runs the group's tests one after another, reports each by a
/// line, and leaves with `_exit` once the last has returned. A process that has run wgpu on
/// Mesa's software Vulkan driver can crash while it exits, after every check has passed: the
/// driver's exit handlers race the GPU runtime, a global that is never dropped. A test that
/// uses wgpu wraps its body in this, so such a crash ends a child that has already reported,
/// not the test binary; a child that dies before a test's line fails that test. The child
/// tunes wgpu's kernels at cubecl's minimal autotune level: on a software Vulkan driver each
/// candidate kernel is compiled on the CPU, and the checks compare numbers, not speed.
pub fn isolated(group: &[&str], name: &str, body: impl FnOnce()) {
    const CHILD: &str = "CCL_ISOLATED_TEST";
    assert!(group.contains(&name), "{name} is not in its isolated group");
    if std::env::var_os(CHILD).is_some() {
        static FINISHED: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(body));
        use std::io::Write;
        let verdict = if outcome.is_ok() { "passed" } else { "failed" };
        println!("{CHILD}: {name} {verdict}");
        let _ = std::io::stdout().flush();
        let _ = std::io::stderr().flush();
        if FINISHED.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1 == group.len() {
            // SAFETY: ends the process at once, running no exit handler; nothing is left to
            // flush.
            unsafe { libc::_exit(0) }
        }
        return;
    }
    static RUN: OnceLock<(String, String, String)> = OnceLock::new();
    let (status, stdout, stderr) = RUN.get_or_init(|| {
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args(group)
            .args(["--exact", "--nocapture", "--test-threads=1"])
            .env(CHILD, "1")
            .env("CUBECL_AUTOTUNE_LEVEL", "minimal")
            .output()
            .unwrap();
        (
            out.status.to_string(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    });
    // With --nocapture the harness prints its "test … ..." before the test's own line.
    assert!(
        stdout.contains(&format!("{CHILD}: {name} passed\n")),
        "{name} failed in its child process ({status}):\n{stdout}\n{stderr}"
    );
}

/// The largest absolute difference between two equally long value lists.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
}

/// Set to leave wgpu out of the backend comparisons on a machine without a Vulkan driver.
pub const SKIP_WGPU: &str = "CCL_SKIP_WGPU";

/// Backends to compare: flex, ndarray and wgpu. A machine without a wgpu adapter fails the
/// comparison (`.ci/run` installs Mesa's software Vulkan driver), unless `CCL_SKIP_WGPU` says
/// to compare the CPU backends alone: a skip the test harness would hide is never silent.
pub fn backends() -> Vec<ccl::backend::BackendKind> {
    use ccl::backend::BackendKind;
    let mut out = vec![BackendKind::Flex, BackendKind::Ndarray];
    let skip = std::env::var_os(SKIP_WGPU).is_some();
    match BackendKind::Wgpu.device() {
        Ok(_) if !skip => out.push(BackendKind::Wgpu),
        Ok(_) => {}
        Err(e) if !skip => panic!(
            "wgpu is unavailable here ({e}); install a Vulkan driver (e.g. apt-get install \
             mesa-vulkan-drivers) or set {SKIP_WGPU}=1 to compare flex and ndarray alone"
        ),
        Err(_) => {}
    }
    out
}

/// A tiny scan set: `places` places `spacing` m apart in a line, each scanned twice 2 m apart,
/// random clouds of `points` points with heights in ±`height`.
pub fn toy_scans(
    places: usize,
    spacing: f64,
    points: usize,
    height: f32,
    seed: u64,
) -> ccl::data::environment::ScanSet {
    use ccl::data::environment::{ScanRecord, ScanSet};
    use rand::{Rng, SeedableRng};
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut set = ScanSet {
        runs: vec!["r".into()],
        ..Default::default()
    };
    for i in 0..2 * places {
        set.scans.push(ScanRecord {
            run: 0,
            timestamp: i as i64,
            seconds: i as f64,
            position: [(i / 2) as f64 * spacing, (i % 2) as f64 * 2.0],
        });
        set.clouds.push(
            (0..points)
                .map(|_| {
                    [
                        r.gen_range(-1.0..1.0),
                        r.gen_range(-1.0..1.0),
                        r.gen_range(-height..height),
                    ]
                })
                .collect(),
        );
    }
    set
}
