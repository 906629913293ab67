//! `experiments/smoke.toml` end to end: results, resume after an interrupted step, refusal of
//! changed or unsupported configurations, and scoring a saved checkpoint.

mod common;

use burn::tensor::Device;
use ccl::backend::BackendKind;
use ccl::experiment::runner::{run, RunOptions};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// Burn's random draws (initialisation, the prompt's dropout) come from one generator per
/// process, seeded by each run: two runs training at once in one process would draw from each
/// other's stream, so the tests that train take turns.
static TRAINING: Mutex<()> = Mutex::new(());

fn options(tmp: &Path, out: &str) -> RunOptions {
    RunOptions {
        preset: None,
        protocol: None,
        backend: BackendKind::Flex,
        out: Some(tmp.join(out)),
        data_root: tmp.join("data"),
        progress: false,
        backbones: vec![],
        seeds: vec![],
        variants: vec![],
        shard: None,
        safetensors: false,
    }
}

fn smoke_experiment() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/smoke.toml")
}

#[test]
fn smoke_experiment_runs_resumes_and_refuses_changes() {
    let _turn = TRAINING.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let opts = options(tmp.path(), "out");
    let (out, cells) = run(&smoke_experiment(), &opts).unwrap();
    let names: Vec<&str> = cells.iter().map(|c| c.variant.as_str()).collect();
    assert_eq!(names, ["a", "lifelongpr", "e", "joint"]);
    // --variant runs only the variants named (here copied from the folder just made).
    let mut only_e = options(tmp.path(), "only-e");
    only_e.variants = vec!["e".into()];
    let (_, picked) = run(&smoke_experiment(), &only_e).unwrap();
    assert_eq!(picked.len(), 1);
    assert_eq!(picked[0].variant, "e");
    assert_eq!(picked[0].recall_matrix, cells[2].recall_matrix);
    only_e.variants = vec!["f".into()];
    let e = run(&smoke_experiment(), &only_e).unwrap_err().to_string();
    assert!(
        e.contains("--variant f: not one of the experiment's variants (a, lifelongpr, e, joint)"),
        "{e}"
    );
    // LifelongPR's first step is fine-tuning's (its memory, distillation and prompt start at
    // the second): it is copied from cell a, LifelongPR's own memory is filled from it, and the
    // cell ends as it does trained alone, its greedy memory's scores included.
    let log = std::fs::read_to_string(out.join("log.txt")).unwrap();
    assert!(
        log.contains(
            "lifelongpr / pointnetvlad-small / seed 1: step 1 (oxford) has the settings of"
        ) && log.contains("a__pointnetvlad-small__s1's first step"),
        "{log}"
    );
    assert_eq!(cells[1].recall_matrix[0], cells[0].recall_matrix[0]);
    let elsewhere = tempfile::tempdir().unwrap();
    let mut alone = options(elsewhere.path(), "alone");
    alone.data_root = tmp.path().join("data");
    alone.variants = vec!["lifelongpr".into()];
    alone.safetensors = true;
    let (alone_out, trained) = run(&smoke_experiment(), &alone).unwrap();
    // Each trained step's backbone beside its checkpoint as safetensors, the same weights.
    for k in 0..4 {
        let step = alone_out.join(format!("cells/lifelongpr__pointnetvlad-small__s1/step{k}"));
        let exported = ccl::model::weights::import(
            &step.with_extension("safetensors"),
            ccl::model::weights::Format::Safetensors,
            "pointnetvlad-small",
            None,
            &Device::flex(),
        )
        .unwrap();
        let saved = ccl::model::checkpoint::load(
            &step.with_extension("bpk"),
            "pointnetvlad-small",
            &Device::flex(),
        )
        .unwrap();
        use burn::tensor::{Tensor, TensorData};
        use ccl::model::Network;
        let cloud: Vec<f32> = (0..2 * 1024 * 3)
            .map(|i| (i % 13) as f32 / 13.0 - 0.5)
            .collect();
        let describe = |m: &ccl::model::Backbone| {
            let x = Tensor::<3>::from_data(
                TensorData::new(cloud.clone(), [2, 1024, 3]),
                &Device::flex(),
            );
            m.forward(x).into_data().try_to_vec::<f32>().unwrap()
        };
        assert_eq!(describe(&exported), describe(&saved), "step {k}");
    }
    let alone_log = std::fs::read_to_string(alone_out.join("log.txt")).unwrap();
    assert!(!alone_log.contains("has the settings of"), "{alone_log}");
    assert_eq!(trained[0].recall_matrix, cells[1].recall_matrix);
    assert_eq!(trained[0].memory, cells[1].memory);
    let memory = |root: &Path, k: usize| {
        let cell = root.join("cells/lifelongpr__pointnetvlad-small__s1");
        std::fs::read(cell.join(format!("step{k}.memory.json"))).unwrap()
    };
    for k in 0..4 {
        assert_eq!(memory(&alone_out, k), memory(&out, k), "step {k}");
    }
    for c in &cells {
        assert_eq!(c.environments, ["oxford", "dcc", "riverside", "inhouse"]);
        assert_eq!(
            c.recall_matrix.len(),
            if c.variant == "joint" { 1 } else { 4 }
        );
        assert!(c
            .recall_matrix
            .iter()
            .flatten()
            .all(|r| (0.0..=100.0).contains(r)));
    }
    // The memory fills with the first environment and is shared out as more are learnt.
    let ccl = &cells[2];
    assert_eq!(
        ccl.memory,
        vec![vec![16], vec![8, 8], vec![5, 6, 5], vec![4, 4, 4, 4]]
    );
    assert_eq!(cells[3].steps, ["joint"]);
    // LifelongPR's greedy memory (scored pairs, timed on every step) and its prompt, saved
    // from the second step on.
    let incloud = out.join("cells/lifelongpr__pointnetvlad-small__s1");
    assert!(!incloud.join("step0.prompt.bpk").exists());
    assert!((1..4).all(|k| incloud.join(format!("step{k}.prompt.bpk")).is_file()));
    let bank = ccl::learn::memory::MemoryBank::load(&incloud.join("step3.memory.json")).unwrap();
    assert_eq!(bank.composition(), cells[1].memory[3]);
    assert!(bank.pairs.iter().all(|p| p.score.is_some()));
    let row: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(incloud.join("row3.json")).unwrap()).unwrap();
    assert!(row["memory_seconds"].as_f64().unwrap() > 0.0);
    assert!(cells[0].memory.iter().all(Vec::is_empty));
    let cell = &cells[0];
    for f in ["table.md", "results.json", "config.toml", "log.txt"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let dir = out.join("cells/a__pointnetvlad-small__s1");
    for k in 0..4 {
        assert!(dir.join(format!("step{k}.bpk")).is_file());
    }
    let csv = std::fs::read_to_string(dir.join("recall_matrix.csv")).unwrap();
    assert_eq!(csv.lines().count(), 5);
    // `ccl metrics` scores the cell's own matrix file as the run did (the file rounds to 0.01).
    let (code, stdout, stderr) = common::ccl(&[
        "metrics",
        dir.join("recall_matrix.csv").to_str().unwrap(),
        "--json",
        "-",
    ]);
    assert_eq!(code, 0, "{stderr}");
    let scored: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    for (key, want) in [
        ("mean_recall_at_1", cell.mean_recall_at_1),
        ("mir_at_1", cell.mir_at_1),
        ("forgetting", cell.forgetting),
        ("forgetting_tracker", cell.forgetting_tracker),
    ] {
        assert!((scored[key].as_f64().unwrap() - want).abs() < 0.01, "{key}");
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let c = &json["cells"][0];
    for key in [
        "variant",
        "backbone",
        "seed",
        "environments",
        "recall_matrix",
        "mean_recall_at_1",
        "forgetting",
    ] {
        assert!(!c[key].is_null(), "{key}");
    }
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(table.contains("| a | pointnetvlad-small |"), "{table}");
    assert!(
        table.contains("| joint | pointnetvlad-small |") && table.contains("| — |"),
        "{table}"
    );
    let ccl_dir = out.join("cells/e__pointnetvlad-small__s1");
    for k in 0..4 {
        for f in [format!("step{k}.head.bpk"), format!("step{k}.memory.json")] {
            assert!(ccl_dir.join(&f).is_file(), "{f}");
        }
    }

    // `ccl report` regenerates the table and draws every figure, the same bytes each time.
    let device = BackendKind::Flex.device().unwrap();
    let report = ccl::experiment::figures::report(&out, &device, true).unwrap();
    assert!(
        report.missing_cells.is_empty() && report.skipped.is_empty(),
        "{report:?}"
    );
    assert_eq!(
        std::fs::read_to_string(out.join("table.md")).unwrap(),
        table
    );
    let kinds = ["heatmap", "curves", "memory", "tsne"];
    let png = |k: &str| out.join(format!("figures/{k}-pointnetvlad-small.png"));
    for k in kinds {
        let img = image::open(png(k)).unwrap();
        assert!(img.width() >= 300 && img.height() >= 300, "{k}");
        assert!(std::fs::metadata(png(k)).unwrap().len() > 2_000, "{k}");
        let svg = std::fs::read_to_string(png(k).with_extension("svg")).unwrap();
        assert!(svg.starts_with("<svg") && svg.contains("<text"), "{k}");
    }
    let before: Vec<Vec<u8>> = kinds
        .iter()
        .map(|k| std::fs::read(png(k)).unwrap())
        .collect();
    ccl::experiment::figures::report(&out, &device, true).unwrap();
    let after: Vec<Vec<u8>> = kinds
        .iter()
        .map(|k| std::fs::read(png(k)).unwrap())
        .collect();
    assert!(before == after, "figures changed between two reports");
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    // One seed: the value alone, no spread.
    let step1 = format!("| {:.1} |", cells[0].recall_matrix[0][1]);
    assert!(
        md.contains("After the first step") && md.contains(&step1),
        "{md}"
    );
    // A copy without checkpoints and with a cell missing reports what it has and names the
    // rest; a results file of another format is refused.
    let partial = tmp.path().join("partial");
    std::fs::create_dir_all(&partial).unwrap();
    std::fs::copy(out.join("config.toml"), partial.join("config.toml")).unwrap();
    let mut json = json.clone();
    json["cells"].as_array_mut().unwrap().remove(1);
    // Results written before mIR@1 and the tracker F existed gain them from their matrices.
    let full = json.clone();
    for c in json["cells"].as_array_mut().unwrap() {
        let c = c.as_object_mut().unwrap();
        assert!(c["mir_at_1"].as_f64().unwrap() > 0.0);
        c.remove("mir_at_1");
        c.remove("forgetting_tracker");
    }
    std::fs::write(partial.join("results.json"), json.to_string()).unwrap();
    let r = ccl::experiment::figures::report(&partial, &device, true).unwrap();
    let rescored: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(partial.join("results.json")).unwrap())
            .unwrap();
    assert_eq!(rescored["cells"], full["cells"]);
    let cell_metrics: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(partial.join("cells/e__pointnetvlad-small__s1/metrics.json"))
            .unwrap(),
    )
    .unwrap();
    assert_eq!(
        cell_metrics["forgetting_tracker"],
        full["cells"][1]["forgetting_tracker"]
    );
    assert_eq!(
        r.missing_cells,
        ["lifelongpr / pointnetvlad-small / seed 1"]
    );
    assert!(
        r.skipped.iter().any(|s| s.contains("no checkpoint")),
        "{r:?}"
    );
    let md = std::fs::read_to_string(partial.join("report.md")).unwrap();
    assert!(md.contains("## Missing") && md.contains("lifelongpr / pointnetvlad-small / seed 1"));
    assert!(partial
        .join("figures/heatmap-pointnetvlad-small.png")
        .is_file());
    json.as_object_mut().unwrap().remove("format");
    std::fs::write(partial.join("results.json"), json.to_string()).unwrap();
    let e = ccl::experiment::figures::report(&partial, &device, true)
        .unwrap_err()
        .to_string();
    assert!(e.contains("results.json") && e.contains("format"), "{e}");

    // What steps 3 and 4 of a cell wrote (`K`: the step) is removed, as if killed after step 2.
    let kill_after_step_2 = |dir: &std::path::Path, files: &[&str]| {
        for k in 2..4 {
            for f in files {
                std::fs::remove_file(dir.join(f.replace('K', &k.to_string()))).unwrap();
            }
        }
    };
    // CCL killed mid-protocol (after step 2): resuming reloads its model, head and memory and
    // reaches the same final recall matrix as the uninterrupted run.
    kill_after_step_2(
        &ccl_dir,
        &[
            "rowK.json",
            "stepK.bpk",
            "stepK.head.bpk",
            "stepK.memory.json",
        ],
    );
    let (_, resumed) = run(&smoke_experiment(), &opts).unwrap();
    assert_eq!(resumed[2].recall_matrix, ccl.recall_matrix);
    assert_eq!(resumed[2].memory, ccl.memory);
    // The same for LifelongPR, whose prompt and scored memory are reloaded too.
    let lifelongpr_dir = out.join("cells/lifelongpr__pointnetvlad-small__s1");
    kill_after_step_2(
        &lifelongpr_dir,
        &[
            "rowK.json",
            "stepK.bpk",
            "stepK.prompt.bpk",
            "stepK.memory.json",
        ],
    );
    let (_, resumed) = run(&smoke_experiment(), &opts).unwrap();
    assert_eq!(resumed[1].recall_matrix, cells[1].recall_matrix);
    assert_eq!(resumed[1].memory, cells[1].memory);

    // Killed during the last step: its checkpoint and row are missing. Resuming recomputes it
    // from the previous checkpoint and gives the same results.
    std::fs::remove_file(dir.join("row3.json")).unwrap();
    std::fs::remove_file(dir.join("step3.bpk")).unwrap();
    let (_, resumed) = run(&smoke_experiment(), &opts).unwrap();
    assert_eq!(resumed[0].recall_matrix, cell.recall_matrix);
    // Killed after writing the checkpoint of step 3 but before its row: same again.
    std::fs::remove_file(dir.join("row2.json")).unwrap();
    std::fs::remove_file(dir.join("row3.json")).unwrap();
    let (_, resumed) = run(&smoke_experiment(), &opts).unwrap();
    assert_eq!(resumed[0].recall_matrix, cell.recall_matrix);
    // Stopped after the first cell (here by a damaged row of the second): the table written
    // so far keeps the finished cells that come after it.
    std::fs::remove_file(dir.join("row3.json")).unwrap();
    std::fs::remove_file(dir.join("step3.bpk")).unwrap();
    let damaged = lifelongpr_dir.join("row1.json");
    let row = std::fs::read(&damaged).unwrap();
    std::fs::write(&damaged, "{").unwrap();
    let e = run(&smoke_experiment(), &opts).unwrap_err().to_string();
    assert!(e.contains("row1.json"), "{e}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let reported: Vec<&str> = json["cells"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["variant"].as_str().unwrap())
        .collect();
    assert_eq!(reported, ["a", "e", "joint"]);
    std::fs::write(&damaged, row).unwrap();

    // Another experiment with a cell of identical settings (under another name) copies it.
    let other = tmp.path().join("other.toml");
    let base = std::fs::read_to_string(smoke_experiment()).unwrap();
    let first_variant = base
        .split("[[variant]]")
        .take(2)
        .collect::<Vec<_>>()
        .join("[[variant]]");
    std::fs::write(
        &other,
        first_variant
            .replace("name = \"smoke\"", "name = \"other\"")
            .replace("name = \"a\"", "name = \"fine-tuning\""),
    )
    .unwrap();
    let (_, copied) = run(&other, &options(tmp.path(), "other")).unwrap();
    assert_eq!(copied[0].recall_matrix, cell.recall_matrix);
    let log = std::fs::read_to_string(tmp.path().join("other/log.txt")).unwrap();
    assert!(log.contains("copying its finished steps"), "{log}");
    let mut only = options(tmp.path(), "other");
    only.backbones = vec!["pointnetvlad".into()];
    let e = run(&other, &only).unwrap_err().to_string();
    assert!(e.contains("--backbone pointnetvlad: not one of"), "{e}");
    let mut seed = options(tmp.path(), "other");
    seed.seeds = vec![7];
    let e = run(&other, &seed).unwrap_err().to_string();
    assert!(e.contains("--seed 7: not one of"), "{e}");

    // A finished cell is reported from its rows alone (committed results carry no
    // checkpoints), without training again.
    let other_cell = tmp
        .path()
        .join("other/cells/fine-tuning__pointnetvlad-small__s1");
    for k in 0..4 {
        std::fs::remove_file(other_cell.join(format!("step{k}.bpk"))).unwrap();
    }
    let (_, reported) = run(&other, &options(tmp.path(), "other")).unwrap();
    assert_eq!(reported[0].recall_matrix, cell.recall_matrix);
    assert!(
        !other_cell.join("step0.bpk").exists(),
        "the finished cell was trained again"
    );

    // Adding a backbone extends the folder; --backbone trains only the one asked for, and
    // the report keeps the finished cells.
    let extended = tmp.path().join("extended.toml");
    std::fs::write(
        &extended,
        std::fs::read_to_string(&other).unwrap().replace(
            "backbones = [\"pointnetvlad-small\"]",
            "backbones = [\"pointnetvlad-small\", \"pointnetvlad\"]",
        ),
    )
    .unwrap();
    let mut small = options(tmp.path(), "other");
    small.backbones = vec!["pointnetvlad-small".into()];
    let (_, extended_cells) = run(&extended, &small).unwrap();
    assert_eq!(extended_cells.len(), 1);
    assert_eq!(extended_cells[0].recall_matrix, cell.recall_matrix);

    // A changed experiment may not write into the same results.
    let changed = tmp.path().join("changed.toml");
    std::fs::write(
        &changed,
        std::fs::read_to_string(smoke_experiment())
            .unwrap()
            .replace("epochs = 2", "epochs = 3"),
    )
    .unwrap();
    let e = run(&changed, &opts).unwrap_err().to_string();
    assert!(e.contains("config.toml") && e.contains("changed"), "{e}");

    // The saved checkpoint scores the same recall as the run's last row.
    let json_out = tmp.path().join("ckpt.json");
    let protocol = tmp.path().join("data/smoke/protocol.toml");
    let (code, _, stderr) = common::ccl(&[
        "eval",
        "--protocol",
        protocol.to_str().unwrap(),
        "--checkpoint",
        dir.join("step3.bpk").to_str().unwrap(),
        "--backend",
        "flex",
        "--json",
        json_out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json_out).unwrap()).unwrap();
    for (j, e) in v["environments"].as_array().unwrap().iter().enumerate() {
        assert_eq!(e["recall_at_1"].as_f64().unwrap(), cell.recall_matrix[3][j]);
    }
}

#[test]
fn unsupported_variants_and_bad_keys_are_refused() {
    for (variant, expected) in [
        (
            "name = \"x\"\nmemory = \"replay\"\ndistillation = \"structure-aware\"\n[variant.training.memory]\nselection = \"clever\"",
            "selection = \"clever\" is not a selection policy (balanced, random, greedy, herding)",
        ),
        (
            "name = \"x\"\nmemory = \"replay\"\ndistillation = \"structure-aware\"\n[variant.training.memory]\nforget = \"oldest\"",
            "forget = \"oldest\" is not a forgetting policy (random, greedy)",
        ),
        (
            "name = \"x\"\n[variant.training.memory]\nselection = \"greedy\"",
            "memory = \"none\"",
        ),
        (
            "name = \"x\"\nmomentum = 0.9",
            "unknown field `momentum`",
        ),
        ("name = \"x\"\nprompt = \"three-stage\"", "unknown variant `three-stage`"),
        (
            "name = \"x\"\nprompt = \"two-stage\"\njoint = true",
            "a prompt starts at the second",
        ),
        (
            "name = \"x\"\nprompt = \"two-stage\"\n[training.prompt]\nepochs = 0",
            "training.prompt.epochs must be at least 1",
        ),
        (
            "name = \"x\"\nprompt = \"two-stage\"\n[training.prompt]\ndropout = 1.0",
            "training.prompt.dropout must be in [0, 1)",
        ),
    ] {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("policy.toml");
        let text = std::fs::read_to_string(smoke_experiment()).unwrap();
        let head = &text[..text.find("[[variant]]").unwrap()];
        std::fs::write(&path, format!("{head}[[variant]]\n{variant}\n")).unwrap();
        let e = ccl::experiment::config::Experiment::load(&path)
            .unwrap_err()
            .to_string();
        assert!(e.contains("policy.toml") && e.contains(expected), "{e}");
    }
    let tmp = tempfile::tempdir().unwrap();
    let base = std::fs::read_to_string(smoke_experiment()).unwrap();
    let cases = [
        (
            base.replace(
                "name = \"a\"",
                "name = \"b\"\ndistillation = \"distribution\"",
            ),
            "needs memory",
        ),
        (
            base.replace("negatives = 1000", "negatives = 10"),
            "training.contrastive.negatives = 10 is below the batch",
        ),
        (
            base.replace("pairs = 16", "pairs = 16\nsize = 3"),
            "unknown field `size`",
        ),
        (
            base.replace("joint = true", "joint = true\nmemory = \"review\""),
            "joint = true",
        ),
        (base.replace("epochs = 2", "epochs = 2\nepoch = 3"), "epoch"),
        (
            base.replace("pointnetvlad-small", "pointnet-huge"),
            "unknown backbone",
        ),
        (
            base.replace("kind = \"adam\"", "kind = \"adagrad\""),
            "adagrad",
        ),
        (
            base.replace(
                "distillation = \"distribution\"",
                "distillation = \"distribution\"\n[variant.training.contrastive]\nmomentum = 1.5",
            ),
            "variant `e`: training.contrastive.momentum must lie in [0, 1]",
        ),
        (
            base.replace(
                "distillation = \"distribution\"",
                "distillation = \"distribution\"\n[variant.training.contrastive]\ncontinual_negatives = 4",
            ),
            "variant `e`: training.contrastive.continual_negatives = 4 is below the batch",
        ),
        (
            base.replace("seeds = [1]", "seeds = [1]\nsteps = 2"),
            "`steps` does not apply",
        ),
    ];
    for (i, (text, needle)) in cases.iter().enumerate() {
        let path = tmp.path().join(format!("bad{i}.toml"));
        std::fs::write(&path, text).unwrap();
        let e = run(&path, &options(tmp.path(), "x"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&format!("bad{i}.toml")) && e.contains(needle),
            "{e}"
        );
    }
    let (code, _, stderr) = common::ccl(&["run", tmp.path().join("bad0.toml").to_str().unwrap()]);
    assert_eq!(code, 1);
    assert!(
        stderr.contains("variant `b`: distillation = \"distribution\" distils on the memory"),
        "{stderr}"
    );
}

/// Every experiment file under `dir` and its subfolders (protocol files excepted).
fn experiment_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() && !path.ends_with("protocols") {
            experiment_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "toml") {
            out.push(path);
        }
    }
}

#[test]
fn every_shipped_experiment_file_is_valid() {
    let mut files = vec![];
    experiment_files(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments"),
        &mut files,
    );
    let mut names = vec![];
    for path in &files {
        let e = ccl::experiment::config::Experiment::load(path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        names.push(e.name);
    }
    names.sort();
    assert!(
        [
            "ablation",
            "methods",
            "smoke",
            "calibration",
            "sweep-minkloc3d-small"
        ]
        .iter()
        .all(|n| names.iter().any(|m| m == n)),
        "{names:?}"
    );
}

#[test]
fn transfer_matrix_sweep_and_benchmark_identity_on_the_smoke_preset() {
    let _turn = TRAINING.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // The shipped transfer-matrix experiment, on the smoke preset, one backbone and seed.
    let mut opts = options(tmp.path(), "transfer");
    opts.preset = Some(ccl::sim::Preset::Smoke);
    opts.backbones = vec!["pointnetvlad-small".into()];
    opts.seeds = vec![1];
    let generalization = root.join("experiments/generalization.toml");
    let (out, cells) = run(&generalization, &opts).unwrap();
    for variant in ["original", "ours"] {
        let rows: Vec<&str> = cells
            .iter()
            .filter(|c| c.variant == variant)
            .map(|c| c.trained_on.as_deref().unwrap())
            .collect();
        assert_eq!(rows, ["none", "oxford", "dcc", "riverside", "inhouse"]);
    }
    assert!(cells.iter().all(|c| c.recall_matrix.len() == 1));
    // The untrained row does not depend on the objective: the second variant copies it.
    let untrained: Vec<&Vec<Vec<f64>>> = cells
        .iter()
        .filter(|c| c.trained_on.as_deref() == Some("none"))
        .map(|c| &c.recall_matrix)
        .collect();
    assert_eq!(untrained[0], untrained[1]);
    assert!(out
        .join("cells/original__pointnetvlad-small__s1__on-dcc/row0.json")
        .is_file());
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let benchmark = json["benchmark"].as_str().unwrap().to_string();
    assert!(
        benchmark.starts_with("ccl-synthetic v") && benchmark.contains("smoke"),
        "{benchmark}"
    );
    assert_eq!(json["cells"][0]["trained_on"], "none");
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(
        table.contains("| untrained |") && table.contains("Off-diagonal R@1"),
        "{table}"
    );
    let device = BackendKind::Flex.device().unwrap();
    ccl::experiment::figures::report(&out, &device, false).unwrap();
    assert!(out
        .join("figures/transfer-pointnetvlad-small.png")
        .is_file());

    // The benchmark ablation's comparison: a folder against itself accounts for none of its
    // own drop; with two variants in the folder, one must be named.
    use ccl::experiment::transfer_ablation::compare;
    let e = compare(&out, std::slice::from_ref(&out), None, None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("--variant") && e.contains("original, ours"),
        "{e}"
    );
    let table = compare(&out, std::slice::from_ref(&out), Some("original"), None).unwrap();
    let rows: Vec<&str> = table.lines().filter(|l| l.starts_with("| (none")).collect();
    assert_eq!(rows.len(), 2, "{table}");
    let columns: Vec<Vec<&str>> = rows.iter().map(|r| r.split(" | ").collect()).collect();
    let share = columns[0].len() - 2;
    assert_eq!(columns[0][..share], columns[1][..share], "{table}");
    assert_eq!(columns[0][share], "–");
    // "–" where the smoke matrix has no drop to share out (median ratio ≥ 1).
    assert!(["+0 %", "–"].contains(&columns[1][share]), "{table}");

    // Results of another benchmark never join this folder, and nothing in it changes.
    let mut other = json.clone();
    other["benchmark"] = serde_json::Value::String("ccl-synthetic v1 demo seed 1".into());
    let before = other.to_string();
    std::fs::write(out.join("results.json"), &before).unwrap();
    let e = run(&generalization, &opts).unwrap_err().to_string();
    assert!(
        e.contains("results.json") && e.contains("v1 demo") && e.contains(&benchmark),
        "{e}"
    );
    assert_eq!(
        std::fs::read_to_string(out.join("results.json")).unwrap(),
        before
    );

    // A sweep: every grid point, scored on the validation split only.
    let sweep = tmp.path().join("sweep.toml");
    std::fs::write(
        &sweep,
        r#"name = "sweep"
preset = "smoke"
backbones = ["pointnetvlad-small"]
[sweep]
learning_rate = [1e-3, 1e-4]
epochs = [1]
[training]
epochs = 1
pairs_per_batch = 8
[training.optimizer]
kind = "adam"
learning_rate = 1e-3
weight_decay = 1e-3
[[variant]]
name = "a"
"#,
    )
    .unwrap();
    let (sweep_out, sweep_cells) = run(&sweep, &options(tmp.path(), "sweep")).unwrap();
    let names: Vec<&str> = sweep_cells.iter().map(|c| c.variant.as_str()).collect();
    assert_eq!(names, ["a lr=1e-3,epochs=1", "a lr=1e-4,epochs=1"]);
    let fingerprint = std::fs::read_to_string(
        sweep_out.join("cells/a lr=1e-3,epochs=1__pointnetvlad-small__s1/cell.toml"),
    )
    .unwrap();
    assert!(
        fingerprint.contains("scored_on = \"validation\""),
        "{fingerprint}"
    );
    let table = std::fs::read_to_string(sweep_out.join("table.md")).unwrap();
    assert!(
        table.contains("## Sweep, pointnetvlad-small") && table.contains("chosen"),
        "{table}"
    );

    // Without a validation split a sweep is refused, naming the protocol and the keys.
    let data = tmp.path().join("data/smoke");
    let text = std::fs::read_to_string(data.join("protocol.toml")).unwrap();
    let stripped: String = text
        .lines()
        .filter(|l| !l.starts_with("validation_sequences"))
        .collect::<Vec<_>>()
        .join("\n");
    std::fs::write(data.join("plain.toml"), stripped).unwrap();
    let on_plain = tmp.path().join("sweep-plain.toml");
    std::fs::write(
        &on_plain,
        std::fs::read_to_string(&sweep).unwrap().replace(
            "preset = \"smoke\"",
            &format!("protocol = \"{}\"", data.join("plain.toml").display()),
        ),
    )
    .unwrap();
    let e = run(&on_plain, &options(tmp.path(), "plain"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("plain.toml")
            && e.contains("no validation split")
            && e.contains("validation_sequences"),
        "{e}"
    );
}

/// Two shards of the smoke experiment, run as concurrent processes into one folder, leave the
/// folder a single unsharded run leaves: the same cells with the same numbers, the same table.
#[test]
fn concurrent_shards_fill_one_folder_as_one_run_does() {
    let tmp = tempfile::tempdir().unwrap();
    let shared = tmp.path().join("shared");
    let protocol = common::smoke_protocol();
    let shard = |k: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_ccl"))
            .arg("run")
            .arg(smoke_experiment())
            .arg("--protocol")
            .arg(&protocol)
            .arg("--out")
            .arg(&shared)
            .args(["--shard", k])
            .current_dir(tmp.path())
            .output()
            .unwrap()
    };
    let (one, two) = std::thread::scope(|s| {
        let one = s.spawn(|| shard("1/2"));
        let two = s.spawn(|| shard("2/2"));
        (one.join().unwrap(), two.join().unwrap())
    });
    for out in [&one, &two] {
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    // Each shard trained a part of the four cells, and together they trained all of them.
    let log = std::fs::read_to_string(shared.join("log.txt")).unwrap();
    let held = |k: &str| {
        log.lines()
            .find_map(|l| l.strip_prefix(&format!("shard {k}: ")))
            .and_then(|l| l.split_whitespace().next())
            .and_then(|n| n.parse::<usize>().ok())
            .unwrap_or_else(|| panic!("no line for shard {k}:\n{log}"))
    };
    assert!(held("1/2") > 0 && held("2/2") > 0, "{log}");
    assert_eq!(held("1/2") + held("2/2"), 4, "{log}");

    let _turn = TRAINING.lock().unwrap_or_else(|e| e.into_inner());
    let mut single = options(tmp.path(), "single");
    single.protocol = Some(protocol.clone());
    let (single, cells) = run(&smoke_experiment(), &single).unwrap();
    let read = |dir: &Path| -> Vec<ccl::experiment::cell::CellResult> {
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("results.json")).unwrap())
                .unwrap();
        serde_json::from_value(json["cells"].clone()).unwrap()
    };
    let untimed = |mut cells: Vec<ccl::experiment::cell::CellResult>| {
        cells.iter_mut().for_each(|c| c.train_seconds = 0.0);
        cells
    };
    assert_eq!(cells.len(), 4);
    assert_eq!(untimed(read(&shared)), untimed(read(&single)));
    // The tables agree but for the training times.
    let table = |dir: &Path| {
        let text = std::fs::read_to_string(dir.join("table.md")).unwrap();
        text.lines()
            .map(|l| match l.find(", training ") {
                Some(at) => l[..at].to_string(),
                None => l.to_string(),
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(table(&shared), table(&single));
}

/// The calibration on the smoke preset: every environment gets its frozen, trained and
/// next-step rows, consistent with the cell's own recall matrix, and the table says so.
#[test]
fn a_calibration_measures_every_environment_of_a_cell() {
    let tmp = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(smoke_experiment()).unwrap();
    let (head, _) = text.split_once("[[variant]]").unwrap();
    let calibration = tmp.path().join("calibration.toml");
    let body = head.replace(
        "preset = \"smoke\"",
        "preset = \"smoke\"\ncalibration = true",
    ) + "[[variant]]\nname = \"fine-tuning\"\nobjective = \"triplet\"\n";
    std::fs::write(&calibration, &body).unwrap();
    let _turn = TRAINING.lock().unwrap_or_else(|e| e.into_inner());
    let mut opts = options(tmp.path(), "out");
    opts.protocol = Some(common::smoke_protocol());
    let (out, cells) = run(&calibration, &opts).unwrap();
    let cell = &cells[0];
    assert_eq!(cell.calibration.len(), 4);
    for (e, row) in cell.calibration.iter().enumerate() {
        assert_eq!(row.environment, cell.environments[e]);
        // The trained network is the cell's own, scored as its recall matrix scored it.
        assert_eq!(row.trained, cell.recall_matrix[e][e], "{}", row.environment);
        assert_eq!(row.after_next, cell.recall_matrix.get(e + 1).map(|r| r[e]));
        assert_eq!(row.reestimated.is_some(), e + 1 < 4);
        for v in [row.frozen, row.trained].into_iter().chain(row.reestimated) {
            assert!((0.0..=100.0).contains(&v), "{row:?}");
        }
        let split = row.trained_split;
        assert!(split.near_queries + split.far_queries > 0, "{row:?}");
    }
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(
        table.contains("## Calibration, fine-tuning / pointnetvlad-small"),
        "{table}"
    );
    assert!(
        table.contains("Learnable: trained ≥ 2 × frozen on"),
        "{table}"
    );
    // The rows live in the cell folder: a rerun keeps them without recomputing.
    let again = run(&calibration, &opts).unwrap().1;
    assert_eq!(again[0].calibration, cell.calibration);
    // A calibration measures a recipe; it is not a sweep.
    let both = tmp.path().join("both.toml");
    std::fs::write(
        &both,
        body.clone() + "\n[sweep]\nlearning_rate = [1e-3]\nepochs = [1]\n",
    )
    .unwrap();
    let e = run(&both, &opts).unwrap_err().to_string();
    assert!(
        e.contains("both.toml") && e.contains("`calibration`"),
        "{e}"
    );
}

/// The committed smoke results are found by this code as it is: run into a copy of them, the
/// smoke experiment trains nothing and leaves the same table (fingerprints, cell names and
/// resolved configurations have not drifted).
#[test]
fn the_committed_smoke_results_are_found_and_nothing_is_retrained() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let committed = root.join("results/smoke");
    let tmp = tempfile::tempdir().unwrap();
    let copy = tmp.path().join("smoke");
    copy_dir(&committed, &copy);
    let before = std::fs::read_to_string(copy.join("log.txt")).unwrap();
    let _turn = TRAINING.lock().unwrap_or_else(|e| e.into_inner());
    let mut opts = options(tmp.path(), "smoke");
    // The benchmark where the committed results were made: data/smoke of the repository.
    opts.data_root = PathBuf::from("data");
    let (_, cells) = run(&smoke_experiment(), &opts).unwrap();
    assert_eq!(cells.len(), 4);
    let log = std::fs::read_to_string(copy.join("log.txt")).unwrap();
    let added = &log[before.len()..];
    assert!(
        !added.contains("trained in"),
        "a committed cell was retrained:\n{added}"
    );
    assert_eq!(
        std::fs::read_to_string(copy.join("table.md")).unwrap(),
        std::fs::read_to_string(committed.join("table.md")).unwrap()
    );
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.path().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}
