//! Format round trips and every kind of bad input the loaders must reject (or count) cleanly.

use ccl::data::environment::{Environment, LoadParts};
use ccl::data::mulran::{self, Pose};
use ccl::data::pnv::{self, PnvLayout, Split};
use ccl::data::protocol::Protocol;
use std::path::Path;

fn cloud(n: usize) -> Vec<[f32; 3]> {
    (0..n)
        .map(|i| [i as f32 / n as f32, -0.5, 0.25 * (i % 3) as f32])
        .collect()
}

#[test]
fn pnv_submap_and_csv_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run_a");
    let c = cloud(64);
    let folder = run.join(PnvLayout::Oxford.folder(Split::Test));
    pnv::write_submap(&folder.join("1400000000000001.bin"), &c).unwrap();
    pnv::write_locations(
        &run.join(PnvLayout::Oxford.csv(Split::Test)),
        &[(1400000000000001, 5735000.5, 620000.25)],
    )
    .unwrap();
    let entries = pnv::read_locations(dir.path(), "run_a", PnvLayout::Oxford, Split::Test).unwrap();
    assert_eq!(entries.len(), 1);
    assert_eq!(entries[0].timestamp, 1400000000000001);
    assert_eq!(
        (entries[0].northing, entries[0].easting),
        (5735000.5, 620000.25)
    );
    assert_eq!(pnv::read_submap(&entries[0].path, 64).unwrap(), c);
    assert_eq!(std::fs::metadata(&entries[0].path).unwrap().len(), 64 * 24);
}

#[test]
fn mulran_scan_and_pose_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let pts: Vec<[f32; 4]> = (0..10).map(|i| [i as f32, 1.0, -2.0, 30.0]).collect();
    let path = mulran::scan_path(dir.path(), 1566000000123456789);
    mulran::write_scan(&path, &pts).unwrap();
    let back = mulran::read_scan(&path).unwrap();
    assert_eq!(
        back.points,
        pts.iter().map(|p| [p[0], p[1], p[2]]).collect::<Vec<_>>()
    );
    assert_eq!(
        mulran::list_scans(dir.path()).unwrap(),
        vec![1566000000123456789]
    );
    let poses = vec![Pose {
        ns: 5,
        rotation: [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        translation: [353000.25, 4026000.5, 19.0],
    }];
    mulran::write_poses(&dir.path().join("global_pose.csv"), &poses).unwrap();
    assert_eq!(mulran::read_poses(dir.path()).unwrap(), poses);
}

fn err_of<T>(r: ccl::Result<T>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn wrong_size_and_non_finite_submaps_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let short = dir.path().join("short.bin");
    std::fs::write(&short, vec![0u8; 100]).unwrap();
    let e = err_of(pnv::read_submap(&short, 4096));
    assert!(
        e.contains("short.bin") && e.contains("expected 98304"),
        "{e}"
    );
    let nan = dir.path().join("nan.bin");
    let mut c = cloud(8);
    c[3][1] = f32::NAN;
    pnv::write_submap(&nan, &c).unwrap();
    let e = err_of(pnv::read_submap(&nan, 8));
    assert!(e.contains("nan.bin") && e.contains("point 3"), "{e}");
    let inf = dir.path().join("inf.bin");
    c[3][1] = f32::INFINITY;
    pnv::write_submap(&inf, &c).unwrap();
    assert!(err_of(pnv::read_submap(&inf, 8)).contains("non-finite"));
    let odd = dir.path().join("odd.bin");
    std::fs::write(&odd, vec![0u8; 17]).unwrap();
    let e = err_of(mulran::read_scan(&odd));
    assert!(e.contains("odd.bin") && e.contains("17 bytes"), "{e}");
}

#[test]
fn bad_csvs_name_the_file_and_the_cause() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("r");
    let csv = run.join(PnvLayout::Oxford.csv(Split::Training));
    std::fs::create_dir_all(run.join(PnvLayout::Oxford.folder(Split::Training))).unwrap();
    std::fs::write(&csv, "timestamp,northing\n1,2\n").unwrap();
    let e = err_of(pnv::read_locations(
        dir.path(),
        "r",
        PnvLayout::Oxford,
        Split::Training,
    ));
    assert!(
        e.contains("pointcloud_locations_20m_10overlap.csv")
            && e.contains("missing column `easting`"),
        "{e}"
    );
    std::fs::write(&csv, "time,northing,easting\n1,2,3\n").unwrap();
    let e = err_of(pnv::read_locations(
        dir.path(),
        "r",
        PnvLayout::Oxford,
        Split::Training,
    ));
    assert!(e.contains("missing column `timestamp`"), "{e}");
    std::fs::write(&csv, "timestamp,northing,easting\n12345,2,3\n").unwrap();
    let e = err_of(pnv::read_locations(
        dir.path(),
        "r",
        PnvLayout::Oxford,
        Split::Training,
    ));
    assert!(e.contains("timestamp 12345 has no cloud file"), "{e}");
    std::fs::write(&csv, "timestamp,northing,easting\nabc,2,3\n").unwrap();
    assert!(err_of(pnv::read_locations(
        dir.path(),
        "r",
        PnvLayout::Oxford,
        Split::Training
    ))
    .contains("not an integer"));
    std::fs::write(&csv, "timestamp,northing,easting\n1,nan,3\n").unwrap();
    assert!(err_of(pnv::read_locations(
        dir.path(),
        "r",
        PnvLayout::Oxford,
        Split::Training
    ))
    .contains("not finite"));
    std::fs::write(dir.path().join("global_pose.csv"), "1,2,3\n").unwrap();
    let e = err_of(mulran::read_poses(dir.path()));
    assert!(
        e.contains("global_pose.csv") && e.contains("expected 13"),
        "{e}"
    );
    // Errors name the line, blank lines included in the count.
    let good = "5,1,0,0,0,0,1,0,0,0,0,1,0";
    std::fs::write(
        dir.path().join("global_pose.csv"),
        format!("{good}\n\nx{good}\n"),
    )
    .unwrap();
    let e = err_of(mulran::read_poses(dir.path()));
    assert!(e.contains("line 3: timestamp `x5`"), "{e}");
    std::fs::write(
        dir.path().join("global_pose.csv"),
        format!("{good}\n{}\n", good.replace(",1,0,0,0,0", ",inf,0,0,0,0")),
    )
    .unwrap();
    let e = err_of(mulran::read_poses(dir.path()));
    assert!(e.contains("line 2: pose value `inf`"), "{e}");
}

/// A tiny MulRan sequence: one scan with structure, one of pure ground, one outside the poses.
fn write_sequence(root: &Path, name: &str) {
    let seq = root.join(name);
    let mut structure: Vec<[f32; 4]> = vec![];
    for i in 0..400 {
        let a = i as f32 * 0.05;
        structure.push([10.0 * a.cos(), 10.0 * a.sin(), -1.8, 1.0]); // ground ring
        structure.push([
            8.0 * a.cos(),
            8.0 * a.sin(),
            (i % 20) as f32 * 0.2 - 1.0,
            1.0,
        ]); // walls
    }
    structure.push([f32::NAN, 0.0, 0.0, 0.0]);
    let ground: Vec<[f32; 4]> = (0..400)
        .map(|i| [1.0 + i as f32 * 0.05, 0.5, -1.8, 1.0])
        .collect();
    mulran::write_scan(&mulran::scan_path(&seq, 1_000_000_000), &structure).unwrap();
    mulran::write_scan(&mulran::scan_path(&seq, 1_500_000_000), &ground).unwrap();
    mulran::write_scan(&mulran::scan_path(&seq, 9_000_000_000), &ground).unwrap();
    let pose = |ns: i64, x: f64| Pose {
        ns,
        rotation: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        translation: [x, 0.0, 0.0],
    };
    mulran::write_poses(
        &seq.join("global_pose.csv"),
        &[pose(0, 0.0), pose(2_000_000_000, 20.0)],
    )
    .unwrap();
}

#[test]
fn mulran_loader_counts_what_it_skips_and_caches() {
    let dir = tempfile::tempdir().unwrap();
    write_sequence(&dir.path().join("m"), "S01");
    let text = r#"
name = "t"
points = 256
[[environment]]
name = "m"
format = "mulran"
root = "m"
threshold_m = 10.0
training_sequences = ["S01"]
test_sequences = ["S01"]
# One scan survives: with no exclusion window it is its own revisit, so the test set scores.
exclude_recent_s = 0.0
"#;
    let path = dir.path().join("protocol.toml");
    std::fs::write(&path, text).unwrap();
    let p = Protocol::load(&path).unwrap();
    let env = Environment::load(&p, &p.environments[0], LoadParts::ALL).unwrap();
    assert_eq!(env.training.len(), 1);
    assert_eq!(env.training.clouds[0].len(), 256);
    assert!(env.training.clouds[0]
        .iter()
        .all(|q| q.iter().all(|v| v.abs() <= 1.0)));
    assert_eq!(env.training.scans[0].position, [10.0, 0.0]);
    // Both loads (training, test) report: 1 empty after ground removal, 1 outside the poses.
    assert_eq!(env.warnings.empty_after_preprocessing, 2);
    assert_eq!(env.warnings.outside_pose_stream, 2);
    let cache: Vec<_> = std::fs::read_dir(dir.path().join("m/.ccl-cache"))
        .unwrap()
        .collect();
    assert_eq!(cache.len(), 1);
    let again = Environment::load(&p, &p.environments[0], LoadParts::ALL).unwrap();
    assert_eq!(again.training.clouds, env.training.clouds);
}

#[test]
fn missing_data_and_bad_protocols_are_config_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("protocol.toml");
    std::fs::write(
        &path,
        "name = \"t\"\n[[environment]]\nname = \"o\"\nformat = \"pnv\"\nlayout = \"oxford\"\nroot = \"nowhere\"\nthreshold_m = 25.0\n",
    )
    .unwrap();
    let p = Protocol::load(&path).unwrap();
    let e = err_of(Environment::load(&p, &p.environments[0], LoadParts::ALL));
    assert!(
        e.contains("protocol.toml") && e.contains("does not exist"),
        "{e}"
    );
    std::fs::write(&path, "name = \"t\"\ncolour = 1\n[[environment]]\n").unwrap();
    let e = err_of(Protocol::load(&path));
    assert!(e.contains("protocol.toml") && e.contains("colour"), "{e}");
}

#[test]
fn shipped_protocols_parse() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut seen = 0;
    for dir in ["configs/protocols"] {
        for e in std::fs::read_dir(root.join(dir)).unwrap() {
            let path = e.unwrap().path();
            let p = Protocol::load(&path).unwrap_or_else(|e| panic!("{e}"));
            let expected = if path.ends_with("paper.toml") { 4 } else { 1 };
            assert_eq!(p.environments.len(), expected, "{}", path.display());
            seen += 1;
        }
    }
    assert_eq!(seen, 1);
}
