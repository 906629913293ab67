//! The smoke benchmark end to end: generation, determinism, loading, summary, Scan Context
//! evaluation with its JSON and export, bird's-eye images, and the CLI's error path.

mod common;

use ccl::data::environment::{load_all, EvalProtocol, LoadParts};
use ccl::data::protocol::Protocol;
use common::{ccl, smoke, smoke_protocol};
use std::collections::BTreeMap;
use std::path::Path;

fn hash_tree(root: &Path) -> BTreeMap<String, u64> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let bytes = std::fs::read(&p).unwrap();
                let h = bytes.iter().fold(0xcbf29ce484222325u64, |h, &b| {
                    (h ^ b as u64).wrapping_mul(0x100000001b3)
                });
                out.insert(p.strip_prefix(root).unwrap().display().to_string(), h);
            }
        }
    }
    out
}

#[test]
fn same_seed_gives_byte_identical_output() {
    let dir = tempfile::tempdir().unwrap();
    let gen = |out: &str, seed: u64| {
        ccl::sim::generate(&ccl::sim::GenerateOptions {
            preset: ccl::sim::Preset::Smoke,
            out: dir.path().join(out),
            seed,
            points: 512,
            progress: false,
            realism: ccl::sim::Realism::full(),
        })
        .unwrap()
    };
    gen("a", 3);
    gen("b", 3);
    let (a, b) = (
        hash_tree(&dir.path().join("a")),
        hash_tree(&dir.path().join("b")),
    );
    assert!(a.len() > 100);
    assert_eq!(a, b);
    // A failed generation leaves the previous output untouched.
    let bad = ccl::sim::generate(&ccl::sim::GenerateOptions {
        preset: ccl::sim::Preset::Smoke,
        out: dir.path().join("a"),
        seed: 4,
        points: 0,
        progress: false,
        realism: ccl::sim::Realism::full(),
    });
    assert!(bad.is_err());
    assert_eq!(hash_tree(&dir.path().join("a")), a);
}

#[test]
fn smoke_benchmark_loads_in_every_format() {
    let p = Protocol::load(&smoke_protocol()).unwrap();
    let names: Vec<&str> = p.environments.iter().map(|e| e.name.as_str()).collect();
    assert_eq!(names, ["oxford", "dcc", "riverside", "inhouse"]);
    let envs = load_all(&p, LoadParts::ALL).unwrap();
    for env in &envs {
        assert!(
            env.training.len() >= 10,
            "{}: {} training scans",
            env.spec.name,
            env.training.len()
        );
        assert!(env.test.len() >= 10, "{}", env.spec.name);
        for c in env.training.clouds.iter().chain(&env.test.clouds) {
            assert_eq!(c.len(), 4096);
            assert!(c
                .iter()
                .all(|q| q.iter().all(|v| v.is_finite() && v.abs() <= 1.0)));
        }
        match &env.eval {
            EvalProtocol::MultiSession { sessions, .. } => {
                assert!(sessions.iter().any(|s| !s.queries.is_empty()));
            }
            EvalProtocol::SingleSession { sequences, .. } => assert_eq!(sequences.len(), 2),
        }
    }
    // In-house: business is test-only, and runs pair only within their district.
    let inhouse = &envs[3];
    assert!(inhouse
        .training
        .runs
        .iter()
        .all(|r| !r.starts_with("business")));
    assert!(inhouse.test.runs.iter().any(|r| r.starts_with("business")));
    // Training submaps avoid the test regions.
    let oxford_spec = &p.environments[0];
    let regions = oxford_spec.test_regions.as_ref().unwrap();
    for s in &envs[0].training.scans {
        assert!(!regions
            .iter()
            .any(|r| r.contains("", s.position[0], s.position[1])));
    }
    // MulRan-style test sequences revisit places more than 90 s later.
    let r = ccl::eval::recall::single_session(
        &ccl::eval::knn::Euclidean(&ccl::eval::knn::Descriptors::new(
            1,
            vec![0.0; envs[1].test.len()],
        )),
        &envs[1].test.positions(),
        &envs[1]
            .test
            .scans
            .iter()
            .map(|s| s.seconds)
            .collect::<Vec<_>>(),
        match &envs[1].eval {
            EvalProtocol::SingleSession { sequences, .. } => sequences,
            _ => unreachable!(),
        },
        10.0,
        90.0,
    );
    assert!(r.revisits >= 10, "{} revisits", r.revisits);

    // The validation split: held-out runs and sequences, their own queries, and training
    // that avoids the validation regions.
    let held = load_all(&p, LoadParts::VALIDATION).unwrap();
    for (env, spec) in held.iter().zip(&p.environments) {
        assert!(env.validation.len() >= 5, "{}", spec.name);
        assert!(env.test.is_empty(), "a sweep never loads the test sets");
        for run in &env.validation.runs {
            assert!(!env.training.runs.contains(run) && !envs[0].test.runs.contains(run));
        }
        if let Some(regions) = &spec.validation_regions {
            assert!(!regions.is_empty());
            for (s, run) in env
                .training
                .scans
                .iter()
                .map(|s| (s, &env.training.runs[s.run]))
            {
                assert!(!regions
                    .iter()
                    .any(|r| r.contains(run, s.position[0], s.position[1])));
            }
        }
    }
}

#[test]
fn an_environment_with_nothing_to_score_is_an_error() {
    let text = std::fs::read_to_string(smoke_protocol()).unwrap();
    // No scan of a DCC test sequence is ten hours older than another.
    let path = smoke().join("bench/never.toml");
    std::fs::write(
        &path,
        text.replacen("exclude_recent_s = 90.0", "exclude_recent_s = 36000.0", 1),
    )
    .unwrap();
    let p = Protocol::load(&path).unwrap();
    let e = load_all(&p, LoadParts::TEST).unwrap_err().to_string();
    assert!(
        e.contains("never.toml")
            && e.contains("environment `dcc`: nothing to score in its test set"),
        "{e}"
    );
    let (code, _, stderr) = ccl(&[
        "eval",
        "--protocol",
        path.to_str().unwrap(),
        "--descriptor",
        "scancontext",
    ]);
    assert_eq!(code, 1);
    assert!(
        stderr.contains("nothing to score") && stderr.lines().count() == 1,
        "{stderr}"
    );
}

#[test]
fn every_seed_gives_a_benchmark_with_something_to_score() {
    // Generation checks every held-out set as it writes it; loading checks again.
    let dir = tempfile::tempdir().unwrap();
    for seed in [21u64, 22, 23] {
        let out = dir.path().join(format!("s{seed}"));
        ccl::sim::generate(&ccl::sim::GenerateOptions {
            preset: ccl::sim::Preset::Smoke,
            out: out.clone(),
            seed,
            points: 256,
            progress: false,
            realism: ccl::sim::Realism::full(),
        })
        .unwrap_or_else(|e| panic!("seed {seed}: {e}"));
        let p = Protocol::load(&out.join("protocol.toml")).unwrap();
        for parts in [LoadParts::TEST, LoadParts::VALIDATION] {
            load_all(&p, parts).unwrap_or_else(|e| panic!("seed {seed}: {e}"));
        }
    }
}

#[test]
fn cli_eval_writes_json_and_export() {
    let out = tempfile::tempdir().unwrap();
    let json = out.path().join("sc.json");
    let export = out.path().join("export");
    let proto = smoke_protocol();
    let (code, stdout, stderr) = ccl(&[
        "eval",
        "--protocol",
        proto.to_str().unwrap(),
        "--descriptor",
        "scancontext",
        "--json",
        json.to_str().unwrap(),
        "--export",
        export.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    assert!(stdout.contains("oxford") && stdout.contains("R@1"));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let envs = v["environments"].as_array().unwrap();
    assert_eq!(envs.len(), 4);
    for e in envs {
        let r1 = e["recall_at_1"].as_f64().unwrap();
        assert!((0.0..=100.0).contains(&r1));
        match e["protocol"].as_str().unwrap() {
            "multi-session" => assert!(e["recall_at_1_percent"].as_f64().unwrap() >= r1),
            "single-session" => assert!(e["recall_at_1_percent"].is_null()),
            other => panic!("protocol {other}"),
        }
        assert!(e["threshold_m"].as_f64().unwrap() > 0.0 && e["name"].is_string());
    }
    // descriptors.npy: header then N × 1200 float32; index.csv: one row per descriptor.
    let npy = std::fs::read(export.join("descriptors.npy")).unwrap();
    assert_eq!(&npy[..8], b"\x93NUMPY\x01\x00");
    let hlen = u16::from_le_bytes([npy[8], npy[9]]) as usize;
    assert_eq!((10 + hlen) % 64, 0);
    let header = std::str::from_utf8(&npy[10..10 + hlen]).unwrap();
    let index = std::fs::read_to_string(export.join("index.csv")).unwrap();
    let lines: Vec<&str> = index.lines().collect();
    assert_eq!(
        lines[0],
        "row,environment,run,timestamp,northing,easting,query"
    );
    let n = lines.len() - 1;
    assert!(
        header.contains(&format!("'shape': ({n}, 1200)")),
        "{header}"
    );
    assert_eq!(npy.len(), 10 + hlen + n * 1200 * 4);
    assert!(lines[1..].iter().any(|l| l.ends_with(",1")));
}

#[test]
fn cli_summary_and_show() {
    let proto = smoke_protocol();
    let (code, stdout, stderr) = ccl(&["data", "summary", "--protocol", proto.to_str().unwrap()]);
    assert_eq!(code, 0, "{stderr}");
    for name in ["oxford", "dcc", "riverside", "inhouse"] {
        assert!(stdout.contains(name), "{stdout}");
    }
    let out = tempfile::tempdir().unwrap();
    let (code, _, stderr) = ccl(&[
        "data",
        "show",
        "--protocol",
        proto.to_str().unwrap(),
        "--out",
        out.path().to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    for name in ["oxford", "dcc", "riverside", "inhouse", "overview"] {
        let img = image::open(out.path().join(format!("{name}.png")))
            .unwrap()
            .to_rgb8();
        let lit = img.pixels().filter(|p| p.0.iter().any(|&c| c > 40)).count();
        assert!(lit > 1000, "{name}: {lit} lit pixels");
    }
}

#[test]
fn cli_errors_are_one_line_with_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    let text = std::fs::read_to_string(smoke_protocol())
        .unwrap()
        .replace("points = 4096", "points = 4096\npoints_per_cloud = 3");
    std::fs::write(&bad, text).unwrap();
    let (code, _, stderr) = ccl(&[
        "eval",
        "--protocol",
        bad.to_str().unwrap(),
        "--descriptor",
        "scancontext",
    ]);
    assert_eq!(code, 1);
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(
        stderr.contains("bad.toml") && stderr.contains("points_per_cloud"),
        "{stderr}"
    );
    let (code, _, stderr) = ccl(&[
        "data",
        "summary",
        "--protocol",
        dir.path().join("missing.toml").to_str().unwrap(),
    ]);
    assert_eq!(code, 1);
    assert!(stderr.contains("missing.toml"), "{stderr}");
    // A corrupt submap inside an otherwise good benchmark.
    let copy = dir.path().join("bench");
    let src = smoke().join("bench");
    copy_tree(&src.join("oxford"), &copy.join("oxford"));
    let text = std::fs::read_to_string(src.join("protocol.toml")).unwrap();
    let only_oxford = text
        .split("\n[[environment]]\nname = \"dcc\"")
        .next()
        .unwrap()
        .to_string();
    std::fs::write(copy.join("protocol.toml"), only_oxford).unwrap();
    let victim = std::fs::read_dir(copy.join("oxford"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path()
        .join("pointcloud_20m");
    let file = std::fs::read_dir(&victim)
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    std::fs::write(&file, [0u8; 10]).unwrap();
    let (code, _, stderr) = ccl(&[
        "eval",
        "--protocol",
        copy.join("protocol.toml").to_str().unwrap(),
        "--descriptor",
        "scancontext",
    ]);
    assert_eq!(code, 1);
    assert!(
        stderr.contains(file.file_name().unwrap().to_str().unwrap()) && stderr.contains("10 bytes"),
        "{stderr}"
    );
    // A bench that would time nothing.
    let (code, _, stderr) = ccl(&["bench", "--iterations", "0"]);
    assert_eq!(code, 1);
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(stderr.contains("--iterations"), "{stderr}");
}

fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let t = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_tree(&p, &t);
        } else {
            std::fs::copy(&p, &t).unwrap();
        }
    }
}
