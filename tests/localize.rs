//! `ccl index build` and `ccl localize`: held-out scans of one run, localised against an index
//! of another, are right as often as the evaluation's multi-session recall for that pair says;
//! a bag of an indexed drive finds each of its own scans; an index refuses another checkpoint.

mod common;

use ccl::data::environment::{load_all, EvalProtocol, LoadParts};
use ccl::data::pnv::{PnvLayout, Split};
use ccl::data::protocol::Protocol;
use ccl::eval::knn::Euclidean;
use ccl::eval::learned::describe;
use ccl::eval::recall::multi_session;
use ccl::model::{backbone, checkpoint};
use std::path::{Path, PathBuf};

/// A MinkLoc3D checkpoint (4096 points: no evaluation subsample, so a scan is described the
/// same way in the index and as a query).
fn checkpoint_in(dir: &Path, name: &str) -> PathBuf {
    let device = ccl::backend::BackendKind::Flex.device().unwrap();
    let model = (backbone("minkloc3d").unwrap().build)(&device);
    let path = dir.join(format!("{name}.bpk"));
    checkpoint::save(&model, "minkloc3d", &path).unwrap();
    path
}

/// `ccl index build` of one run of an environment of the smoke benchmark.
fn build_index(ckpt: &Path, environment: &str, run: &str, out: &Path) {
    let protocol = common::smoke_protocol();
    let (code, _, err) = common::ccl(&[
        "index",
        "build",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--protocol",
        protocol.to_str().unwrap(),
        "--environment",
        environment,
        "--run",
        run,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
}

fn json_lines(stdout: &str) -> Vec<serde_json::Value> {
    stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn held_out_scans_are_localised_at_the_evaluated_recall() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = checkpoint_in(tmp.path(), "a");
    let protocol_path = common::smoke_protocol();
    let protocol = Protocol::load(&protocol_path).unwrap();
    let envs = load_all(&protocol, LoadParts::TEST).unwrap();
    let env = envs.iter().find(|e| e.spec.name == "oxford").unwrap();
    let EvalProtocol::MultiSession {
        sessions,
        threshold_m,
    } = &env.eval
    else {
        panic!("oxford is multi-session")
    };

    // The evaluation's recall for database session 0, queries from session 1.
    let device = ccl::backend::BackendKind::Flex.device().unwrap();
    let model = checkpoint::load(&ckpt, "minkloc3d", &device).unwrap();
    let d = describe(&model, &env.test.clouds, 4096, 64, &device);
    let positions = env.test.positions();
    let recall = multi_session(&Euclidean(&d), &positions, sessions, *threshold_m);
    let &(_, _, expected, _) = recall
        .pairs
        .iter()
        .find(|p| p.0 == 0 && p.1 == 1)
        .expect("sessions 0 and 1 are scored");

    let (db_run, query_run) = (
        &env.test.runs[sessions[0].run],
        &env.test.runs[sessions[1].run],
    );
    let index = tmp.path().join("oxford.idx");
    build_index(&ckpt, "oxford", db_run, &index);

    // The query run's scored queries (those with a true place in the database), as files.
    let root = protocol.root(&env.spec);
    let db_positions: Vec<[f64; 2]> = sessions[0].database.iter().map(|&i| positions[i]).collect();
    let near = |p: [f64; 2], q: [f64; 2]| {
        ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt() <= *threshold_m
    };
    let scored: Vec<usize> = sessions[1]
        .queries
        .iter()
        .copied()
        .filter(|&q| db_positions.iter().any(|&p| near(p, positions[q])))
        .collect();
    assert!(
        scored.len() >= 5,
        "too few scored queries: {}",
        scored.len()
    );
    let files: Vec<String> = scored
        .iter()
        .map(|&q| {
            root.join(query_run)
                .join(PnvLayout::Oxford.folder(Split::Test))
                .join(format!("{}.bin", env.test.scans[q].timestamp))
                .display()
                .to_string()
        })
        .collect();
    let mut args = vec![
        "localize",
        "--index",
        index.to_str().unwrap(),
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--top",
        "3",
        "--json",
        "-",
    ];
    for f in &files {
        args.extend(["--scan", f.as_str()]);
    }
    let (code, out, err) = common::ccl(&args);
    assert_eq!(code, 0, "{err}");
    let answers = json_lines(&out);
    assert_eq!(answers.len(), scored.len());
    let mut hits = 0;
    for (a, &q) in answers.iter().zip(&scored) {
        let m = &a["matches"];
        assert_eq!(m.as_array().unwrap().len(), 3);
        assert_eq!(m[0]["run"], db_run.as_str());
        let p = [
            m[0]["position"][0].as_f64().unwrap(),
            m[0]["position"][1].as_f64().unwrap(),
        ];
        if near(p, positions[q]) {
            hits += 1;
        }
        assert!(m[0]["distance"].as_f64().unwrap() <= m[1]["distance"].as_f64().unwrap());
    }
    let localised = 100.0 * hits as f64 / scored.len() as f64;
    eprintln!(
        "localised {localised:.1} %, evaluated {expected:.1} %, {} queries",
        scored.len()
    );
    // The same descriptors up to batch-dependent rounding: at most one query may flip.
    assert!(
        (localised - expected).abs() <= 100.0 / scored.len() as f64 + 1e-9,
        "localize {localised:.1} % vs evaluation {expected:.1} %"
    );
}

#[test]
fn a_bag_of_an_indexed_drive_finds_its_own_scans_and_other_checkpoints_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = checkpoint_in(tmp.path(), "a");
    let protocol_path = common::smoke_protocol();
    let protocol = Protocol::load(&protocol_path).unwrap();
    let env = protocol.environment("dcc").unwrap();
    let seq = env.test_sequences.as_ref().unwrap()[0].clone();
    let bag = tmp.path().join(format!("{seq}.mcap"));
    ccl::ros::export_sequence(
        &protocol.root(env).join(&seq),
        &bag,
        ccl::ros::mcap::Compression::Lz4,
        1,
    )
    .unwrap();
    let index = tmp.path().join("dcc.idx");
    build_index(&ckpt, "dcc", &seq, &index);
    let (code, out, err) = common::ccl(&[
        "localize",
        "--index",
        index.to_str().unwrap(),
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--mcap",
        bag.to_str().unwrap(),
        "--top",
        "1",
        "--json",
        "-",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("ms per scan"), "{err}");
    let answers = json_lines(&out);
    assert!(!answers.is_empty());
    let mut own = 0;
    for a in &answers {
        let m = &a["matches"][0];
        if m["timestamp"] == a["timestamp"] {
            own += 1;
            assert!(m["distance"].as_f64().unwrap() < 1e-3, "{a}");
        }
    }
    // Scans the loader dropped (empty after preprocessing) are not in the index.
    assert!(
        own * 10 >= answers.len() * 9,
        "{own} of {} found themselves",
        answers.len()
    );

    let other = checkpoint_in(tmp.path(), "b");
    let (code, _, err) = common::ccl(&[
        "localize",
        "--index",
        index.to_str().unwrap(),
        "--checkpoint",
        other.to_str().unwrap(),
        "--mcap",
        bag.to_str().unwrap(),
    ]);
    assert_ne!(code, 0);
    assert!(
        err.contains("built with checkpoint") && err.contains("dcc.idx"),
        "{err}"
    );
    assert_eq!(err.trim().lines().count(), 1, "{err}");
}
