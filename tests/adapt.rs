//! Deployment: a results cell's step as a bundle, and `ccl adapt` learning a new site from its
//! bags as one more continual step. On the smoke benchmark with pointnetvlad-small at one
//! epoch per step (the machinery, not a result): CCL and LifelongPR through three steps of
//! the protocol, their second steps exported, and the third environment's drives as bags.

mod common;

use ccl::data::environment::LoadParts;
use ccl::data::protocol::Protocol;
use ccl::deploy::adapt::{adapt, index_file, AdaptOptions, AdaptReport};
use ccl::deploy::bundle::{Bundle, Evidence};
use ccl::deploy::export::export_cell;
use ccl::deploy::remembered::Remembered;
use ccl::eval::learned::describe;
use ccl::experiment::runner::{read_record, run, step_files, RunOptions};
use ccl::fsutil::staging_dir as staging;
use ccl::learn::memory::MemoryBank;
use ccl::localize::PlaceIndex;
use ccl::model::checkpoint;
use ccl::model::encoder::Encoder;
use ccl::ros::export_sequence;
use ccl::ros::mcap::Compression;
use common::tiny_bag::TinyBag;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

struct Fixture {
    _tmp: tempfile::TempDir,
    root: PathBuf,
    cell: PathBuf,
    bundle: PathBuf,
    /// Riverside's training drive and its two test drives.
    bag: PathBuf,
    test_bags: Vec<PathBuf>,
    /// The first adapt, with the test drives, into `adapted`.
    adapted: PathBuf,
    report: AdaptReport,
}

const EXPERIMENT: &str = r#"
name = "adapt-test"
description = "three steps of CCL for a bundle"
backbones = ["pointnetvlad-small"]
seeds = [1]
steps = 3

[training]
epochs = 1
pairs_per_batch = 8

[training.optimizer]
kind = "adam"
learning_rate = 1e-3
weight_decay = 1e-3

[training.contrastive]
negatives = 1000
continual_negatives = 100

[training.memory]
pairs = 16
pairs_per_batch = 4

[[variant]]
name = "ccl"
objective = "contrastive"
projector = true
memory = "review"
distillation = "distribution"

[[variant]]
name = "lifelongpr"
objective = "triplet"
memory = "review"
distillation = "structure-aware"
prompt = "two-stage"
[variant.training.memory]
selection = "greedy"
forget = "greedy"
"#;

fn options(f: &Fixture, out: &Path) -> AdaptOptions {
    riverside_after(&f.bundle, &f.bag, &f.test_bags, out)
}

/// Adapting `bundle` to riverside's drives into `out`.
fn riverside_after(bundle: &Path, bag: &Path, test_bags: &[PathBuf], out: &Path) -> AdaptOptions {
    AdaptOptions {
        bundle: bundle.to_path_buf(),
        bag: bag.to_path_buf(),
        test_bags: test_bags.to_vec(),
        site: Some("riverside".into()),
        out: out.to_path_buf(),
        ..Default::default()
    }
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().to_path_buf();
        let protocol = common::smoke_protocol();
        let exp = root.join("adapt.toml");
        let text = format!(
            "protocol = {:?}\n{EXPERIMENT}",
            protocol.display().to_string()
        );
        std::fs::write(&exp, text).unwrap();
        let results = root.join("results");
        run(
            &exp,
            &RunOptions {
                preset: None,
                protocol: None,
                backend: ccl::backend::BackendKind::Flex,
                out: Some(results.clone()),
                data_root: root.join("data"),
                progress: false,
                backbones: vec![],
                seeds: vec![],
                variants: vec![],
                shard: None,
                safetensors: false,
            },
        )
        .unwrap();
        let cell = results.join("cells/ccl__pointnetvlad-small__s1");
        let bundle = root.join("bundle");
        export_cell(&cell, 2, &bundle).unwrap();
        let p = Protocol::load(&protocol).unwrap();
        let riverside = p.root(p.environment("riverside").unwrap());
        let bag_of = |seq: &str| {
            let bag = root.join(format!("{seq}.mcap"));
            export_sequence(&riverside.join(seq), &bag, Compression::Zstd, 1).unwrap();
            bag
        };
        let bag = bag_of("Riverside01");
        let test_bags = vec![bag_of("Riverside02"), bag_of("Riverside03")];
        let adapted = root.join("adapted");
        let opts = riverside_after(&bundle, &bag, &test_bags, &adapted);
        let report = adapt(&opts, &burn::tensor::Device::flex()).unwrap();
        Fixture {
            _tmp: tmp,
            root,
            cell,
            bundle,
            bag,
            test_bags,
            adapted,
            report,
        }
    })
}

/// Descriptors of a few smoke test clouds.
fn descriptors(model: &Encoder) -> Vec<f32> {
    let protocol = Protocol::load(&common::smoke_protocol()).unwrap();
    let spec = protocol.environment("dcc").unwrap();
    let env = ccl::data::environment::Environment::load(&protocol, spec, LoadParts::TEST).unwrap();
    describe(
        model,
        &env.test.clouds[..6],
        1024,
        6,
        &burn::tensor::Device::flex(),
    )
    .data
}

#[test]
fn a_bundle_holds_the_cells_model_memory_and_history() {
    let f = fixture();
    let b = Bundle::open(&f.bundle).unwrap();
    let m = &b.manifest;
    assert_eq!(m.backbone, "pointnetvlad-small");
    assert_eq!(m.method, "ccl");
    let names: Vec<&str> = m.sites.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["oxford", "dcc"]);
    // The same descriptors as the cell's step-2 checkpoint.
    let files = step_files(&f.cell, 1);
    let device = burn::tensor::Device::flex();
    let cell_model =
        checkpoint::load_encoder(&files.checkpoint, &files.head, &m.backbone, &device).unwrap();
    let bundled = b.encoder(true, &device).unwrap();
    assert_eq!(descriptors(&bundled), descriptors(&cell_model));
    assert!(bundled.head.is_some());
    // The memory's pairs, their clouds and positions out of the protocol's training data.
    let bank = MemoryBank::load(&files.memory).unwrap();
    let remembered = b.remembered().unwrap();
    assert_eq!(remembered.bank.composition(), bank.composition());
    let protocol = Protocol::load(&common::smoke_protocol()).unwrap();
    for (e, name) in ["oxford", "dcc"].iter().enumerate() {
        let spec = protocol.environment(name).unwrap();
        let env = ccl::data::environment::Environment::load(&protocol, spec, LoadParts::TRAINING)
            .unwrap();
        let ours = remembered.bank.pairs.iter().filter(|p| p.environment == e);
        let theirs = bank.pairs.iter().filter(|p| p.environment == e);
        for (p, q) in ours.zip(theirs) {
            for (i, j) in [(p.anchor, q.anchor), (p.positive, q.positive)] {
                assert_eq!(remembered.scans[e].clouds[i], env.training.clouds[j]);
                assert_eq!(
                    remembered.scans[e].scans[i].position,
                    env.training.scans[j].position
                );
            }
        }
    }
    // The recall rows of the cell, per site learnt so far.
    for (k, row) in m.history.iter().enumerate() {
        let record = read_record(&step_files(&f.cell, k).row).unwrap();
        assert_eq!(row.learnt, record.environment);
        assert_eq!(row.recalls.len(), k + 1);
        for (r, v) in row.recalls.iter().zip(&record.recall_at_1) {
            assert_eq!(
                r.recall_at_1, *v,
                "the bundle's history is the cell's rows as read"
            );
            assert_eq!(r.evidence, Evidence::Test);
        }
    }
}

#[test]
fn adapting_to_the_next_sites_bags_is_the_protocols_next_step() {
    let f = fixture();
    // The bags hold the protocol's riverside drives, the memory its clouds: the adapted model
    // scores as the cell's third step does, on every site.
    // (Within the last digit serde_json's parser may lose reading the cell's row back.)
    let same = |a: f64, b: f64| assert!((a - b).abs() < 1e-9, "{a} against {b}");
    let row = read_record(&step_files(&f.cell, 2).row).unwrap();
    assert_eq!(f.report.after.len(), 3);
    for (r, &v) in f.report.after.iter().zip(&row.recall_at_1) {
        same(r.recall_at_1, v);
    }
    assert!(f.report.after.iter().all(|r| r.evidence == Evidence::Test));
    let before: Vec<&str> = f.report.before.iter().map(|r| r.site.as_str()).collect();
    assert_eq!(before, ["oxford", "dcc", "riverside"]);
    let previous = read_record(&step_files(&f.cell, 1).row).unwrap();
    same(f.report.before[0].recall_at_1, previous.recall_at_1[0]);
    same(f.report.before[1].recall_at_1, previous.recall_at_1[1]);

    let b = Bundle::open(&f.adapted).unwrap();
    assert_eq!(b.manifest.sites.len(), 3);
    assert_eq!(b.manifest.history.len(), 3);
    for (h, r) in b.manifest.history[2].before.iter().zip(&f.report.before) {
        assert_eq!((&h.site, h.evidence), (&r.site, r.evidence));
        same(h.recall_at_1, r.recall_at_1);
    }
    // The memory holds its budget, every site in it, as the cell's memory after step 3.
    let remembered = b.remembered().unwrap();
    let cell_bank = MemoryBank::load(&step_files(&f.cell, 2).memory).unwrap();
    assert_eq!(remembered.bank.composition(), cell_bank.composition());
    assert!(remembered.bank.pairs.len() <= remembered.bank.capacity);
    assert!(remembered.bank.composition().iter().all(|&n| n > 0));
    // The new site's index, of the adapted model.
    let index = PlaceIndex::load(&f.adapted.join(index_file("riverside"))).unwrap();
    assert_eq!(index.header.places.len(), f.report.places);
    index
        .check_checkpoint(&f.report.index, &b.checkpoint())
        .unwrap();
    // Nothing of the work is left beside it, and the deployed bundle is as it was.
    assert!(!staging(&f.adapted).exists());
    assert!(!f.root.join(".adapted.site").exists());
    Bundle::open(&f.bundle).unwrap();
}

/// LifelongPR's bundle carries its prompt, and its greedy memory policies describe the
/// remembered clouds as they described the protocol's: its adapt is the protocol's step too.
#[test]
fn a_prompted_method_with_greedy_memory_adapts_as_its_protocol_step() {
    let f = fixture();
    let cell = f.cell.with_file_name("lifelongpr__pointnetvlad-small__s1");
    let bundle = f.root.join("lifelongpr");
    export_cell(&cell, 2, &bundle).unwrap();
    assert!(bundle.join("model.prompt.bpk").is_file());
    let out = f.root.join("lifelongpr-adapted");
    let opts = riverside_after(&bundle, &f.bag, &f.test_bags, &out);
    let report = adapt(&opts, &burn::tensor::Device::flex()).unwrap();
    let row = read_record(&step_files(&cell, 2).row).unwrap();
    for (r, &v) in report.after.iter().zip(&row.recall_at_1) {
        assert!(
            (r.recall_at_1 - v).abs() < 1e-9,
            "{} {} against {v}",
            r.site,
            r.recall_at_1
        );
    }
    let adapted = Bundle::open(&out).unwrap();
    assert!(out.join("model.prompt.bpk").is_file());
    let cell_bank = MemoryBank::load(&step_files(&cell, 2).memory).unwrap();
    let bank = adapted.remembered().unwrap().bank;
    assert_eq!(bank.composition(), cell_bank.composition());
    let scores = |b: &MemoryBank| b.pairs.iter().map(|p| p.score).collect::<Vec<_>>();
    assert_eq!(scores(&bank), scores(&cell_bank), "the greedy scores");
}

#[test]
fn an_interrupted_adapt_rerun_writes_the_same_bundle() {
    let f = fixture();
    let out = f.root.join("rerun");
    // What an interrupted run leaves: a half-written bundle and a half-ingested site.
    for leftover in [staging(&out), f.root.join(".rerun.site/riverside")] {
        std::fs::create_dir_all(&leftover).unwrap();
        std::fs::write(leftover.join("model.bpk"), b"half").unwrap();
    }
    let report = adapt(&options(f, &out), &burn::tensor::Device::flex()).unwrap();
    assert_eq!(report.after, f.report.after);
    let (a, b) = (
        Bundle::open(&f.adapted).unwrap(),
        Bundle::open(&out).unwrap(),
    );
    // Checkpoints carry random parameter ids; their weights, the memory and the history
    // are the same.
    let device = burn::tensor::Device::flex();
    assert_eq!(
        descriptors(&a.encoder(false, &device).unwrap()),
        descriptors(&b.encoder(false, &device).unwrap())
    );
    for file in ["memory.json", "memory.safetensors"] {
        assert_eq!(a.manifest.files[file], b.manifest.files[file], "{file}");
    }
    assert_eq!(a.manifest.history, b.manifest.history);
    assert!(!staging(&out).exists() && !f.root.join(".rerun.site").exists());
}

#[test]
fn without_test_data_the_memory_scores_the_sites_and_says_so() {
    let f = fixture();
    let out = f.root.join("proxy");
    let opts = AdaptOptions {
        test_bags: vec![],
        protocol: Some(f.root.join("no-such-protocol.toml")),
        ..options(f, &out)
    };
    let r = adapt(&opts, &burn::tensor::Device::flex()).unwrap();
    assert!(r.after.iter().all(|s| s.evidence == Evidence::MemoryProxy));
    let sites: Vec<&str> = r.after.iter().map(|s| s.site.as_str()).collect();
    assert_eq!(sites, ["oxford", "dcc", "riverside"]);
    // Before the step the new site has neither test data nor pairs in the memory.
    assert_eq!(r.before.len(), 2);
    // A memory proxy is what the remembered pairs give, by the multi-session protocol.
    let remembered: Remembered = Bundle::open(&f.bundle).unwrap().remembered().unwrap();
    let site = &Bundle::open(&f.bundle).unwrap().manifest.sites[0];
    let proxy = remembered.proxy_test(0, site);
    assert_eq!(
        proxy
            .eval
            .query_mask(proxy.test.len())
            .iter()
            .filter(|&&q| q)
            .count(),
        remembered.bank.composition()[0]
    );
    assert!((0.0..=100.0).contains(&r.after[0].recall_at_1));
}

#[test]
fn bad_bundles_bags_and_outputs_are_refused_in_one_line() {
    let f = fixture();
    let device = burn::tensor::Device::flex();
    let err = |opts: &AdaptOptions| adapt(opts, &device).unwrap_err().to_string();

    // A modified bundle.
    let damaged = f.root.join("damaged");
    std::fs::create_dir_all(&damaged).unwrap();
    for e in std::fs::read_dir(&f.bundle).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), damaged.join(e.file_name())).unwrap();
    }
    let memory = damaged.join("memory.json");
    let text = std::fs::read_to_string(&memory).unwrap();
    std::fs::write(
        &memory,
        text.replacen("\"capacity\": 16", "\"capacity\": 17", 1),
    )
    .unwrap();
    let out = f.root.join("refused");
    let e = err(&AdaptOptions {
        bundle: damaged.clone(),
        ..options(f, &out)
    });
    assert!(e.contains("memory.json") && e.contains("checksum"), "{e}");
    // Another backbone than asked for.
    let e = err(&AdaptOptions {
        backbone: Some("minkloc3d-small".into()),
        ..options(f, &out)
    });
    assert!(e.contains("holds a `pointnetvlad-small` model"), "{e}");
    // The bundle as its own output.
    let e = err(&options(f, &f.bundle));
    assert!(e.contains("never modified"), "{e}");
    // A bag whose poses miss the scans, and a bag of one scan.
    let late = TinyBag {
        pose_start: 10.0,
        ..Default::default()
    };
    let one_scan = TinyBag {
        scans: 1,
        ..Default::default()
    };
    for (file, bag, why) in [
        ("late.mcap", late, "no pose in the scans' time range"),
        ("short.mcap", one_scan, "shorter than one training pair"),
    ] {
        let path = f.root.join(file);
        std::fs::write(&path, bag.bytes(Compression::None)).unwrap();
        let e = err(&AdaptOptions {
            bag: path,
            test_bags: vec![],
            ..options(f, &out)
        });
        assert!(e.contains(why), "{e}");
    }
    assert!(!out.exists() && !staging(&out).exists());

    // Through the command line: one line, a non-zero exit.
    let (code, _, stderr) = common::ccl(&[
        "adapt",
        "--bundle",
        damaged.to_str().unwrap(),
        "--mcap",
        f.bag.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_ne!(code, 0);
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(stderr.contains("checksum"), "{stderr}");
    let (code, stdout, stderr) = common::ccl(&["bundle", "show", f.adapted.to_str().unwrap()]);
    assert_eq!(code, 0, "{stderr}");
    assert!(stdout.contains("after riverside: R@1 oxford"), "{stdout}");
}
