//! ROS 2 recordings: a synthetic drive written as MCAP and ingested back gives the same scans
//! and poses as its MulRan-layout folder, for every compression and with or without a
//! summary; bad bags (truncated, corrupted, ambiguous, foreign) are errors, never panics.

mod common;

use common::tiny_bag::TinyBag;

use ccl::data::mulran;
use ccl::data::protocol::Protocol;
use ccl::ros::mcap::Compression;
use ccl::ros::{export_sequence, ingest, IngestOptions};
use std::path::{Path, PathBuf};

fn smoke_sequence() -> PathBuf {
    let protocol = Protocol::load(&common::smoke_protocol()).unwrap();
    let env = protocol.environment("dcc").unwrap();
    protocol
        .root(env)
        .join(&env.training_sequences.as_ref().unwrap()[0])
}

fn options(bag: &Path, out: &Path) -> IngestOptions {
    IngestOptions {
        bag: bag.to_path_buf(),
        out: out.to_path_buf(),
        ..Default::default()
    }
}

#[test]
fn generated_bags_ingest_to_the_same_scans_and_poses() {
    let seq = smoke_sequence();
    let tmp = tempfile::tempdir().unwrap();
    for compression in [Compression::Zstd, Compression::Lz4, Compression::None] {
        let bag = tmp.path().join(format!("{compression:?}.mcap"));
        let written = export_sequence(&seq, &bag, compression, 1).unwrap();
        let out = tmp.path().join(format!("site-{compression:?}"));
        let report = ingest(&IngestOptions {
            sequence: Some("drive".into()),
            ..options(&bag, &out)
        })
        .unwrap();
        assert_eq!(report.scans, written.scans);
        assert_eq!(report.outside_poses, 0);
        assert_eq!(report.poses, written.poses);
        let ingested = out.join("drive");
        let scans = mulran::list_scans(&seq).unwrap();
        assert_eq!(mulran::list_scans(&ingested).unwrap(), scans);
        for ns in &scans {
            let a = std::fs::read(mulran::scan_path(&seq, *ns)).unwrap();
            let b = std::fs::read(mulran::scan_path(&ingested, *ns)).unwrap();
            assert!(a == b, "scan {ns} differs after the round trip");
        }
        let (a, b) = (
            mulran::read_poses(&seq).unwrap(),
            mulran::read_poses(&ingested).unwrap(),
        );
        assert_eq!(a.len(), b.len());
        for (p, q) in a.iter().zip(&b) {
            assert_eq!(p.ns, q.ns);
            for k in 0..3 {
                assert!((p.translation[k] - q.translation[k]).abs() < 1e-6);
            }
            for k in 0..9 {
                assert!((p.rotation[k] - q.rotation[k]).abs() < 1e-6);
            }
        }
        // The written protocol loads, and the environment is scored like any other.
        let protocol = Protocol::load(&out.join("protocol.toml")).unwrap();
        let env = &protocol.environments[0];
        assert_eq!(
            env.training_sequences.as_deref(),
            Some(&["drive".to_string()][..])
        );
        let loaded =
            ccl::data::environment::load_all(&protocol, ccl::data::environment::LoadParts::TEST)
                .unwrap();
        let original = ccl::data::environment::load_all(
            &Protocol::load(&common::smoke_protocol()).unwrap(),
            ccl::data::environment::LoadParts::TEST,
        )
        .unwrap();
        let dcc = original.iter().find(|e| e.spec.name == "dcc").unwrap();
        assert!(!loaded[0].test.is_empty() && !dcc.test.is_empty());
    }
}

fn ingest_bytes(
    bytes: &[u8],
    dir: &Path,
    opts: impl FnOnce(&mut IngestOptions),
) -> ccl::Result<ccl::ros::IngestReport> {
    let bag = dir.join("bag.mcap");
    std::fs::write(&bag, bytes).unwrap();
    let out = dir.join("site");
    let _ = std::fs::remove_dir_all(&out);
    let mut o = options(&bag, &out);
    opts(&mut o);
    ingest(&o)
}

#[test]
fn streaming_and_indexed_reads_agree_and_scans_outside_the_poses_are_skipped() {
    let tmp = tempfile::tempdir().unwrap();
    // Poses from 0.5 s to 1.5 s: the scans at 1.0 … 1.5 s have poses, 1.6 … 2.1 s do not.
    let base = TinyBag {
        pose_len: 1.0,
        ..Default::default()
    };
    let mut outcomes = vec![];
    for summary in [true, false] {
        for compression in [Compression::Zstd, Compression::Lz4, Compression::None] {
            let bag = TinyBag {
                summary,
                ..base.clone()
            };
            let r = ingest_bytes(&bag.bytes(compression), tmp.path(), |_| {}).unwrap();
            assert_eq!(
                (r.scans, r.outside_poses),
                (6, 6),
                "summary {summary} {compression:?}"
            );
            assert_eq!(r.poses, 21);
            let seq = tmp.path().join("site/bag");
            let first = std::fs::read(mulran::scan_path(&seq, 1_000_000_000)).unwrap();
            outcomes.push((first, std::fs::read(seq.join("global_pose.csv")).unwrap()));
        }
    }
    assert!(outcomes.windows(2).all(|w| w[0] == w[1]));

    // The same poses from a TF stream: the clouds' frame is picked among the child frames.
    let tf = TinyBag {
        tf: true,
        ..base.clone()
    };
    let r = ingest_bytes(&tf.bytes(Compression::Zstd), tmp.path(), |_| {}).unwrap();
    assert_eq!((r.frame.as_str(), r.scans, r.poses), ("lidar", 6, 21));
    let csv = std::fs::read(tmp.path().join("site/bag/global_pose.csv")).unwrap();
    assert_eq!(csv, outcomes[0].1);
    let e = ingest_bytes(&tf.bytes(Compression::Zstd), tmp.path(), |o| {
        o.streams.frame = Some("camera".into())
    })
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("no frame `camera`") && e.contains("base_link, lidar"),
        "{e}"
    );
}

#[test]
fn ambiguous_missing_and_foreign_input_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let two = TinyBag {
        extra_cloud_topic: true,
        ..Default::default()
    }
    .bytes(Compression::Lz4);
    let e = ingest_bytes(&two, tmp.path(), |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("--cloud-topic") && e.contains("/points_front"),
        "{e}"
    );
    let r = ingest_bytes(&two, tmp.path(), |o| {
        o.streams.cloud_topic = Some("/points_front".into())
    })
    .unwrap();
    assert_eq!(r.cloud_topic, "/points_front");
    let e = ingest_bytes(&two, tmp.path(), |o| {
        o.streams.cloud_topic = Some("/odom".into())
    })
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("nav_msgs/msg/Odometry") && e.contains("not sensor_msgs"),
        "{e}"
    );
    let e = ingest_bytes(&two, tmp.path(), |o| {
        o.streams.cloud_topic = Some("/points".into());
        o.streams.pose_topic = Some("/gps".into());
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("no topic `/gps`"), "{e}");

    // Poses entirely after the scans.
    let late = TinyBag {
        pose_start: 10.0,
        ..Default::default()
    }
    .bytes(Compression::None);
    let e = ingest_bytes(&late, tmp.path(), |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("no pose in the scans' time range"), "{e}");
    assert!(
        !tmp.path().join("site/bag").exists(),
        "a failed ingest left a sequence behind"
    );
    let leftovers: Vec<_> = std::fs::read_dir(tmp.path().join("site"))
        .unwrap()
        .collect();
    assert!(leftovers.is_empty(), "staging left behind: {leftovers:?}");

    let e = ingest_bytes(b"PK\x03\x04 not a bag", tmp.path(), |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("not an MCAP file"), "{e}");

    // Through the binary: one line on stderr, non-zero exit.
    let junk = tmp.path().join("junk.mcap");
    std::fs::write(&junk, b"hello").unwrap();
    let out = tmp.path().join("out");
    let (code, _, stderr) = common::ccl(&[
        "ingest",
        "mcap",
        junk.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_ne!(code, 0);
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(
        stderr.contains("junk.mcap") && stderr.contains("not an MCAP file"),
        "{stderr}"
    );
}

#[test]
fn corrupt_chunks_are_refused_with_what_the_mcap_crate_reports() {
    let tmp = tempfile::tempdir().unwrap();
    let last = |bag: &[u8], what: &[u8]| {
        bag.windows(what.len())
            .rposition(|w| w == what)
            .expect("the bag holds it")
    };
    for summary in [true, false] {
        let bag = TinyBag {
            summary,
            ..Default::default()
        };
        // A flipped bit in a message of an uncompressed chunk: the chunk's CRC fails.
        let mut bad = bag.bytes(Compression::None);
        let at = last(&bad, b"intensity");
        bad[at] ^= 0x20;
        let e = ingest_bytes(&bad, tmp.path(), |_| {})
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("bag.mcap") && e.contains("Chunk CRC failed"),
            "{e}"
        );
        // A compression nobody registered.
        let mut bad = bag.bytes(Compression::Lz4);
        while let Some(at) = bad.windows(3).position(|w| w == b"lz4") {
            bad[at + 2] = b'9';
        }
        let e = ingest_bytes(&bad, tmp.path(), |_| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("Unsupported compression format `lz9`"), "{e}");
        assert!(
            !tmp.path().join("site/bag").exists(),
            "a failed ingest left a sequence"
        );
    }
}

/// A deterministic byte stream for the fuzz loop.
fn next(state: &mut u64) -> u64 {
    *state = state
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    *state >> 33
}

/// Corruptions per bag: 150, or `$CCL_FUZZ_ITERATIONS` for a longer run.
fn fuzz_iterations() -> usize {
    std::env::var("CCL_FUZZ_ITERATIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(150)
}

#[test]
fn truncated_and_corrupted_bags_never_panic() {
    let tmp = tempfile::tempdir().unwrap();
    let mut state = 1u64;
    for (summary, compression) in [
        (true, Compression::Zstd),
        (false, Compression::Lz4),
        (true, Compression::None),
    ] {
        let bag = TinyBag {
            scans: 6,
            points: 16,
            chunk: 1024,
            summary,
            ..Default::default()
        }
        .bytes(compression);
        // Every truncation point in steps, then random byte corruptions.
        for cut in (0..bag.len()).step_by(bag.len() / 60 + 1) {
            let r = ingest_bytes(&bag[..cut], tmp.path(), |_| {});
            assert!(
                r.is_err(),
                "a bag cut at {cut} of {} bytes was accepted",
                bag.len()
            );
        }
        for _ in 0..fuzz_iterations() {
            let mut bad = bag.clone();
            for _ in 0..1 + next(&mut state) % 4 {
                let at = (next(&mut state) as usize) % bad.len();
                bad[at] ^= 1 << (next(&mut state) % 8);
            }
            // Corruption may hit only padding or message payload bytes: either outcome is
            // fine, as long as it is a value and not a panic.
            let _ = ingest_bytes(&bad, tmp.path(), |_| {});
        }
    }
}

#[test]
fn bags_of_the_reference_python_writer_ingest() {
    // tests/fixtures/python_bags.py wrote these with the `mcap` and `mcap-ros2-support`
    // packages (zstd and lz4 from their C libraries, float64 fields, NaN points, PoseStamped).
    let tmp = tempfile::tempdir().unwrap();
    for name in ["python-zstd", "python-lz4"] {
        let bag = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("tests/fixtures/{name}.mcap"));
        let out = tmp.path().join(name);
        let r = ingest(&options(&bag, &out)).unwrap();
        assert_eq!((r.scans, r.outside_poses, r.poses), (40, 0, 80), "{name}");
        assert_eq!(
            r.non_finite_points,
            40 * 72,
            "every 7th of 500 points is NaN"
        );
        let scan = mulran::read_scan(&mulran::scan_path(
            &out.join(name),
            1_700_000_000_100_000_000,
        ))
        .unwrap();
        assert_eq!(scan.points.len(), 428);
        let x = 10.0 * 0.05f64.cos() + 0.5;
        assert!(
            (scan.points[0][0] as f64 - x).abs() < 1e-5,
            "{:?}",
            scan.points[0]
        );
        let poses = mulran::read_poses(&out.join(name)).unwrap();
        assert_eq!(poses[2].translation, [0.5, 0.0, 0.0]);
    }
}

#[test]
fn a_site_can_follow_a_protocol_as_its_next_step() {
    let tmp = tempfile::tempdir().unwrap();
    let bag = tmp.path().join("drive.mcap");
    std::fs::write(&bag, TinyBag::default().bytes(Compression::Zstd)).unwrap();
    let out = tmp.path().join("site");
    ingest(&IngestOptions {
        after: Some(common::smoke_protocol()),
        ..options(&bag, &out)
    })
    .unwrap();
    let protocol = Protocol::load(&out.join("protocol.toml")).unwrap();
    let names: Vec<&str> = protocol
        .environments
        .iter()
        .map(|e| e.name.as_str())
        .collect();
    assert_eq!(names, ["oxford", "dcc", "riverside", "inhouse", "site"]);
    // The earlier environments' roots point back at the benchmark from here.
    let smoke = Protocol::load(&common::smoke_protocol()).unwrap();
    for (e, s) in protocol.environments.iter().zip(&smoke.environments) {
        assert_eq!(
            protocol.root(e).canonicalize().unwrap(),
            smoke.root(s).canonicalize().unwrap()
        );
        assert!(e.root.is_relative(), "{}", e.root.display());
    }
    // A second drive of the site, for testing, replaces the training drive as test sequence.
    let bag2 = tmp.path().join("drive2.mcap");
    std::fs::write(&bag2, TinyBag::default().bytes(Compression::Lz4)).unwrap();
    ingest(&IngestOptions {
        test: true,
        ..options(&bag2, &out)
    })
    .unwrap();
    let protocol = Protocol::load(&out.join("protocol.toml")).unwrap();
    let site = protocol.environment("site").unwrap();
    assert_eq!(
        site.training_sequences.as_deref(),
        Some(&["drive".to_string()][..])
    );
    assert_eq!(
        site.test_sequences.as_deref(),
        Some(&["drive2".to_string()][..])
    );
    assert_eq!(protocol.environments.len(), 5);
}

#[test]
fn generate_format_mcap_writes_a_bag_per_drive() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("bench");
    let (code, stdout, err) = common::ccl(&[
        "generate",
        "--preset",
        "smoke",
        "--out",
        out.to_str().unwrap(),
        "--format",
        "mcap",
    ]);
    assert_eq!(code, 0, "{err}");
    for seq in [
        "DCC01",
        "DCC02",
        "DCC03",
        "Riverside01",
        "Riverside02",
        "Riverside03",
    ] {
        let bag = out.join("bags").join(format!("{seq}.mcap"));
        assert!(stdout.contains(&bag.display().to_string()), "{stdout}");
        let mut reader = ccl::ros::mcap::McapReader::open(&bag).unwrap();
        let summary = reader.read_summary().unwrap().expect("an indexed bag");
        let topics: Vec<&str> = summary
            .channels
            .values()
            .map(|c| c.topic.as_str())
            .collect();
        assert_eq!(topics, ["/os_cloud_node/points", "/odom"]);
        let cloud = summary
            .channels
            .values()
            .find(|c| c.topic == "/os_cloud_node/points");
        let counts = summary.message_counts.unwrap();
        let scans = mulran::list_scans(
            &out.join(if seq.starts_with("DCC") {
                "dcc"
            } else {
                "riverside"
            })
            .join(seq),
        )
        .unwrap();
        assert_eq!(counts[&cloud.unwrap().id], scans.len() as u64, "{seq}");
    }
}
